# tetherlab: the live dashboard (FastAPI + viser) in one container.
#
#   docker build -t tetherlab .
#   docker run --rm -p 8000:8000 -e TETHERLAB_TOKEN="$(openssl rand -hex 16)" tetherlab
#
# The server binds 0.0.0.0 inside the container, so control requests (PATCH /api/params,
# POST /api/control) need the TETHERLAB_TOKEN given at run time; the image holds no token.
#
# BASE_IMAGE is any Debian-like image with python3 >= 3.11 and its venv module. The default is
# the official slim image; CI builds on a debootstrapped bookworm (scripts/container_check.sh).
ARG BASE_IMAGE=python:3.11-slim

# Stage 1: the runtime requirements ([project] dependencies) read from pyproject.toml. Only this
# list decides whether the dependency layer below is rebuilt, not edits elsewhere in the file
# (tool settings, markers, dev extras).
FROM ${BASE_IMAGE} AS requirements
COPY pyproject.toml /tmp/pyproject.toml
RUN python3 -c "import tomllib; f = open('/tmp/pyproject.toml', 'rb'); print('\n'.join(tomllib.load(f)['project']['dependencies']))" \
        > /tmp/requirements.txt

# Stage 2: the image.
FROM ${BASE_IMAGE}

LABEL org.opencontainers.image.title="tetherlab" \
      org.opencontainers.image.description="Tethered quad-rotor simulation, identification and adaptive control dashboard" \
      org.opencontainers.image.licenses="MIT"

ENV PYTHONUNBUFFERED=1 \
    PIP_DISABLE_PIP_VERSION_CHECK=1 \
    VIRTUAL_ENV=/opt/venv \
    PATH=/opt/venv/bin:$PATH \
    NUMBA_CACHE_DIR=/opt/tetherlab/.numba-cache \
    TETHERLAB_HOST=0.0.0.0 \
    TETHERLAB_PORT=8000

# The unprivileged user the server runs as (fixed uid/gid 10001, so volume permissions and
# Kubernetes' runAsNonRoot can rely on the number). Its home is the working directory: the one
# place it can write (e.g. `tetherlab run --out runs/x`).
RUN groupadd --system --gid 10001 --key SYS_GID_MAX=10001 tetherlab \
    && useradd --system --uid 10001 --gid tetherlab --create-home --home-dir /home/tetherlab \
        --shell /usr/sbin/nologin --key SYS_UID_MAX=10001 tetherlab

# Dependencies before the sources: this layer is rebuilt only when the dependency list changes,
# not on source edits. Versions: the newest that pyproject.toml's ranges allow at build time.
COPY --from=requirements /tmp/requirements.txt /opt/tetherlab/requirements.txt
RUN python3 -m venv /opt/venv \
    && pip install --no-cache-dir -r /opt/tetherlab/requirements.txt

# The project itself, installed editable from /opt/tetherlab: the app finds its static files at
# Path(app.__file__).parent.parent / "static", which holds only while the packages are imported
# from the source tree (a regular install would put app/ in site-packages without static/).
# The tree stays root-owned and read-only for the server; its bytecode, and numba's compiled
# PlackettRLS update, estimator rows and batch kernel (NUMBA_CACHE_DIR), are built here because
# the server's user cannot write there.
COPY pyproject.toml README.md /opt/tetherlab/
COPY sim_core/ /opt/tetherlab/sim_core/
COPY app/ /opt/tetherlab/app/
COPY static/ /opt/tetherlab/static/
RUN pip install --no-cache-dir --no-deps --editable /opt/tetherlab \
    && python -m compileall -q /opt/tetherlab/sim_core /opt/tetherlab/app \
    && python -c "import numpy as np; from sim_core import PlackettRLS; PlackettRLS(4).update(np.ones(4), 1.0)" \
    && python -c "from sim_core import Simulation, scenarios; from sim_core.params import apply_changes; from sim_core.batch import fly_metrics; [Simulation(apply_changes(scenarios.get('paper'), {'estimator': e})).run(3) for e in ('forgetting', 'window')]; fly_metrics([scenarios.get('paper')], [0], 0.1)" \
    && python -c "import pathlib, app; s = pathlib.Path(app.__file__).resolve().parent.parent / 'static'; assert (s / 'index.html').is_file(), s" \
    && tetherlab --help > /dev/null

WORKDIR /home/tetherlab
USER 10001:10001

EXPOSE 8000

# Slim images have no curl: ask /api/health with the standard library. TETHERLAB_PORT names the
# port the server listens on (keep it in step with --port when overriding the command).
HEALTHCHECK --interval=30s --timeout=5s --start-period=20s --retries=3 \
    CMD ["python", "-c", "import os, urllib.request; urllib.request.urlopen('http://127.0.0.1:%s/api/health' % os.environ.get('TETHERLAB_PORT', '8000'), timeout=4)"]

CMD ["tetherlab", "serve", "--host", "0.0.0.0", "--port", "8000"]
