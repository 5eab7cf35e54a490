# One command to serve, one to test; each sets up what it needs on a fresh machine.
VENV ?= .venv
PY := $(VENV)/bin/python
STAMP := $(VENV)/.installed

.PHONY: serve test lint run bench load-bench redraw-bench image container-check clean mutation

$(STAMP): pyproject.toml
	test -x $(PY) || python3 -m venv $(VENV)
	$(PY) -m pip install -q --upgrade pip
	$(PY) -m pip install -q -e '.[dev]'
	@# Compile the engine now (numba's cache), so the first `make serve` starts at once.
	$(PY) -c "from app.server import prepare_engine; prepare_engine()"
	touch $(STAMP)

serve: $(STAMP)
	$(VENV)/bin/tetherlab serve --host $${HOST:-127.0.0.1} --port $${PORT:-8000}

test: $(STAMP)
	bash scripts/ensure_chromium.sh
	$(VENV)/bin/ruff check .
	TETHERLAB_CONTAINER_TEST=1 $(PY) -m pytest -q

lint: $(STAMP)
	$(VENV)/bin/ruff check .

run: $(STAMP)
	$(VENV)/bin/tetherlab run --scenario paper --out runs/paper

bench: $(STAMP)
	$(VENV)/bin/tetherlab bench

load-bench: $(STAMP)
	$(PY) scripts/load_bench.py

redraw-bench: $(STAMP)
	bash scripts/ensure_chromium.sh
	$(PY) scripts/redraw_bench.py

container-check: $(STAMP)
	bash scripts/container_check.sh

# Mutation testing (mutmut, [tool.mutmut] in pyproject.toml) of sim_core/ and the access and
# validation modules against the fast tests; prints killed / survived / timeouts / equivalent.
# MUTANTS='sim_core.controller.*' limits the run; MUTATION_JOBS sets the parallelism (default 2);
# MUTATION_SAMPLE=150 judges that many random not-yet-checked mutants and projects the score.
mutation: $(STAMP)
	set -f; $(PY) scripts/mutation_score.py --run $(if $(MUTATION_SAMPLE),--sample $(MUTATION_SAMPLE)) $(MUTANTS)

clean:
	rm -rf $(VENV) runs test-artifacts .pytest_cache .ruff_cache
