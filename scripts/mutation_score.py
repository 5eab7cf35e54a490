"""Run mutmut (optional) and print the mutation score, equivalent mutants excluded.

Usage::

    python scripts/mutation_score.py --run [PATTERN ...]   # mutmut run, then the score
    python scripts/mutation_score.py                       # the score of the last run
    python scripts/mutation_score.py --run --sample 150    # judge a random sample of the rest

With ``--sample N`` the run judges N mutants drawn at random (``--seed``, one
:class:`numpy.random.Generator`) from those not yet checked, and the score is printed twice: over
the mutants judged so far, and projected over the whole scope with the sample's kill rate standing
for the mutants still unchecked (with its 95 % interval). A mutant of the engine runs every
engine test that calls its function (about 16 s of scenarios under mutmut's trampolines), so a
whole run of ``sim_core.simulation`` alone is hours on 2 cores; sampling mutants (Wong & Mathur,
1995) bounds the cost and keeps the estimate unbiased.

PATTERNs are mutmut name globs (e.g. ``'sim_core.controller.*'``); without them every mutant in
``[tool.mutmut]`` scope is run (results of unchanged functions are reused from ``build/mutants``).
The equivalent mutants are listed in ``tests/mutation_equivalents.txt``, one per line::

    sim_core.wind.x_gust_1cos__mutmut_3    # reason it cannot change behaviour

A listed mutant that no longer survives (killed, or renamed after a code change) is reported as
stale and not subtracted.

"No tests" mutants are of two kinds. Functions that run only while a module is imported (the
declaration tables: :data:`IMPORT_TIME`) cannot be judged by mutmut at all: it maps mutants to
tests by the calls made *during* a test, and at import the original code always runs. They are
excluded, counted and listed with the reason. Any other "no tests" mutant is code no fast test
reaches: it counts as not killed.

The score is (killed + timeouts) / (killed + timeouts + survived + other no-tests), equivalents
and import-time declarations excluded.
"""

from __future__ import annotations

import argparse
import math
import os
import re
import resource
import subprocess
import sys
import time
from collections import Counter
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
EQUIVALENTS = ROOT / "tests" / "mutation_equivalents.txt"
#: The mutants of the last ``--sample`` draw (the projection is computed from their results).
SAMPLE = ROOT / "build" / "mutation-sample.txt"
MUTMUT = Path(sys.executable).with_name("mutmut")
LINE = re.compile(r"^\s*(\S+): (.+?)\s*$")
SCOPE = ("sim_core/ (but the compiled functions, batch, sweep), app/routes/deps.py, "
         "app/settings.py, app/schemas.py, app/models.py, app/control.py")

#: Functions called only at import, by mutmut function name -> where and what checks the result.
IMPORT_TIME: dict[str, str] = {
    "sim_core.telemetry.x__flight_fields":
        "builds FLIGHT_FIELDS at import; names and units are read by every frame test",
    "sim_core.params.x_param":
        "the dataclass field declarations, evaluated when the class body runs; the served-spec "
        "and range-edge tests check every declared range, choice, unit and default",
    "sim_core.params.x__build_spec":
        "builds SPEC at import from those declarations; checked by the same tests",
    "app.models.x__annotation": "builds the generated models at import; test_api_models and "
                                "the range-edge tests check them against the validator",
    "app.models.x__description": "as app.models._annotation",
    "app.models.x__field": "as app.models._annotation",
    "app.models.x__alias_field": "as app.models._annotation",
    "app.models.x__speed_field": "as app.models._annotation",
    "app.models.x__fields": "as app.models._annotation",
    "app.schemas.x_error_responses":
        "the routes' OpenAPI `responses`, built when the route decorators run; checked by the "
        "served-OpenAPI test",
}


def read_equivalents(path: Path = EQUIVALENTS) -> dict[str, str]:
    """Mutant name -> reason, from the checked-in list (``#`` starts the reason)."""
    out: dict[str, str] = {}
    if not path.exists():
        return out
    for raw in path.read_text(encoding="utf-8").splitlines():
        line = raw.strip()
        if not line or line.startswith("#"):
            continue
        name, _, reason = line.partition("#")
        out[name.strip()] = reason.strip()
    return out


def results() -> dict[str, str]:
    """Mutant name -> status, from ``mutmut results --all true``."""
    proc = subprocess.run([str(MUTMUT), "results", "--all", "true"], cwd=ROOT, check=True,
                          capture_output=True, text=True)
    out = {}
    for line in proc.stdout.splitlines():
        m = LINE.match(line)
        if m:
            out[m.group(1)] = m.group(2)
    return out


def _function(mutant: str) -> str:
    return mutant.partition("__mutmut_")[0]


def score(statuses: dict[str, str], equivalents: dict[str, str]) -> dict[str, object]:
    """The figures of one run: counts by status, and the score (see the module docstring)."""
    counts = Counter(statuses.values())
    equivalent = sorted(n for n, s in statuses.items() if s == "survived" and n in equivalents)
    # Stale: renamed away, or checked and not surviving (one not yet checked is not stale).
    stale = sorted(n for n in equivalents if statuses.get(n) not in ("survived", "not checked"))
    import_time = sorted(n for n, s in statuses.items()
                         if s == "no tests" and _function(n) in IMPORT_TIME)
    killed = counts["killed"] + counts["caught by type check"]
    # SIGKILL (-9, which mutmut files under "segfault") is what ends a mutant past its CPU limit.
    timeouts = counts["timeout"] + counts["segfault"]
    survived = counts["survived"] - len(equivalent)
    no_tests_other = counts["no tests"] - len(import_time)
    checked = killed + timeouts + survived + no_tests_other + counts["suspicious"]
    return {
        "killed": killed, "survived": survived, "timeouts": timeouts,
        "sigkill": counts["segfault"],
        "equivalent": len(equivalent), "no tests": no_tests_other,
        "import-time": len(import_time), "suspicious": counts["suspicious"],
        "not checked": counts["not checked"], "stale equivalents": stale,
        "import-time by function": Counter(_function(n) for n in import_time),
        "score": (killed + timeouts) / checked if checked else float("nan"),
    }


def _generate_mutants() -> dict[str, str]:
    """The mutants of a tree that has none yet (a fresh clone), all not checked.

    mutmut makes its mutants as the first step of a run and has no command that only makes
    them: a run filtered by a name that matches nothing makes them, then stops (it asserts that
    the filter matched), before running a test. Without this, a sample drawn on a fresh clone
    is empty and the run judges the whole scope, hours on 2 cores.
    """
    subprocess.run([str(MUTMUT), "run", "--max-children", "1", "no-such-mutant"], cwd=ROOT,
                   capture_output=True)
    return results()


def draw_sample(statuses: dict[str, str], n: int, seed: int) -> list[str]:
    """``n`` mutants drawn without replacement from the not-checked ones, in a stable order."""
    import numpy as np

    pool = sorted(m for m, st in statuses.items() if st == "not checked")
    rng = np.random.default_rng(seed)
    picked = rng.choice(len(pool), size=min(n, len(pool)), replace=False) if pool else []
    return sorted(pool[i] for i in picked)


def print_projection(statuses: dict[str, str], s: dict[str, object], sampled: list[str],
                     equivalents: dict[str, str]) -> None:
    """The sample's kill rate, and the score projected over the mutants still unchecked."""
    judged = [m for m in sampled if statuses.get(m) not in (None, "not checked")]
    if not judged:
        return
    killed = sum(statuses[m] in ("killed", "caught by type check", "timeout", "segfault")
                 for m in judged)
    excluded = sum(statuses[m] == "survived" and m in equivalents for m in judged)
    # Import-time declarations are excluded from the sample as from the score: mutmut cannot
    # judge them (see IMPORT_TIME).
    import_time = sum(statuses[m] == "no tests" and _function(m) in IMPORT_TIME for m in judged)
    excluded += import_time
    n = len(judged) - excluded
    rate = killed / n if n else float("nan")
    half = 1.96 * math.sqrt(rate * (1 - rate) / n) if n else float("nan")
    remaining = int(s["not checked"])  # type: ignore[call-overload]
    checked = (int(s["killed"]) + int(s["timeouts"]) + int(s["survived"])  # type: ignore
               + int(s["no tests"]) + int(s["suspicious"]))  # type: ignore[call-overload]
    done = int(s["killed"]) + int(s["timeouts"])  # type: ignore[call-overload]

    def projected(r: float) -> float:
        return (done + r * remaining) / (checked + remaining)

    print(f"  sample       {len(judged)} of {len(sampled)} drawn judged: {killed} killed, "
          f"{n - killed} not, {excluded - import_time} equivalent, {import_time} import-time; "
          f"kill rate {100 * rate:.1f} % "
          f"+- {100 * half:.1f} (95 %)")
    print(f"  projected    {100 * projected(rate):.1f} % over the whole scope "
          f"({100 * projected(max(0.0, rate - half)):.1f}-{100 * projected(min(1.0, rate + half)):.1f}"
          f" %), the sample's rate standing for the {remaining} mutants still unchecked")


def _git_head() -> str:
    proc = subprocess.run(["git", "rev-parse", "--short", "HEAD"], cwd=ROOT, capture_output=True,
                          text=True)
    dirty = subprocess.run(["git", "status", "--porcelain", "--", "sim_core", "app"], cwd=ROOT,
                           capture_output=True, text=True).stdout.strip()
    return proc.stdout.strip() + (" (with uncommitted changes under sim_core/ or app/)"
                                  if dirty else "")


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--run", action="store_true", help="run mutmut first")
    parser.add_argument("--max-children", type=int,
                        default=int(os.environ.get("MUTATION_JOBS", "2")))
    parser.add_argument("--list-survivors", action="store_true")
    parser.add_argument("--sample", type=int, default=0,
                        help="with --run: judge this many random not-yet-checked mutants")
    parser.add_argument("--seed", type=int, default=20261221, help="seed of --sample")
    parser.add_argument("patterns", nargs="*")
    args = parser.parse_args(argv)
    # With --run: the code the copies are made from. Without: the tree now (the last run may
    # have been of an earlier commit).
    head = _git_head() if args.run else _git_head() + ", now (the run may predate it)"
    elapsed = None
    sampled: list[str] = []
    if args.run and args.sample:
        statuses = results()
        if not statuses:
            statuses = _generate_mutants()
            if not statuses:
                print("mutmut made no mutants to sample from", file=sys.stderr)
                return 1
        sampled = draw_sample(statuses, args.sample, args.seed)
        SAMPLE.parent.mkdir(parents=True, exist_ok=True)
        SAMPLE.write_text("".join(f"{m}\n" for m in sampled), encoding="utf-8")
        print(f"sample: {len(sampled)} not-checked mutants (seed {args.seed}), listed in "
              f"{SAMPLE.relative_to(ROOT)}", flush=True)
    elif SAMPLE.exists():
        sampled = SAMPLE.read_text(encoding="utf-8").split()
    if args.run:
        start = time.monotonic()
        # With --sample, PATTERNs are run in full besides it (e.g. survivors to judge again).
        cmd = [str(MUTMUT), "run", "--max-children", str(args.max_children), *args.patterns,
               *sampled]
        print("$", " ".join(cmd), flush=True)
        proc = subprocess.run(cmd, cwd=ROOT)
        elapsed = time.monotonic() - start
        if proc.returncode != 0:
            print(f"mutmut run failed (exit {proc.returncode})", file=sys.stderr)
            return proc.returncode
    statuses = results()
    if args.patterns:
        import fnmatch

        statuses = {n: s for n, s in statuses.items()
                    if any(fnmatch.fnmatch(n, p) for p in args.patterns)}
    equivalents = read_equivalents()
    s = score(statuses, equivalents)
    print()
    print(f"mutation score of {SCOPE}")
    print(f"  code         {head}")
    print(f"  mutants      {len(statuses)}")
    labels = {"killed": "killed", "timeouts": "timeouts", "survived": "survived",
              "no tests": "no tests (reached by no fast test: counted as not killed)",
              "suspicious": "suspicious (counted as not killed)",
              "equivalent": "equivalent (excluded, listed below with the reason)",
              "import-time": "import-time declarations (excluded, listed below)",
              "not checked": "not checked"}
    labels["timeouts"] = f"timeouts ({s['sigkill']} of them ended by SIGKILL past the CPU limit)"
    for key, label in labels.items():
        print(f"  {s[key]:>6}  {label}")
    print(f"  score        {100 * s['score']:.1f} %  (killed + timeouts) / (killed + timeouts + "
          "survived + no tests + suspicious)")
    if sampled and not args.patterns:
        print_projection(statuses, s, sampled, equivalents)
    if elapsed is not None:
        used = resource.getrusage(resource.RUSAGE_CHILDREN)
        cpu_min = (used.ru_utime + used.ru_stime) / 60
        print(f"  run time     {elapsed / 60:.1f} min (mutmut run --max-children "
              f"{args.max_children}), {cpu_min:.1f} CPU-min: {cpu_min / 2:.1f} min on 2 free cores")
    if s["stale equivalents"]:
        print("  stale entries in tests/mutation_equivalents.txt (no longer surviving):")
        for name in s["stale equivalents"]:
            print(f"    {name}")
    if s["import-time by function"]:
        print("  import-time declarations (mutmut runs the original at import; see IMPORT_TIME):")
        for function, n in sorted(s["import-time by function"].items()):
            print(f"    {n:4d}  {function}: {IMPORT_TIME[function]}")
    listed = sorted(n for n, st in statuses.items() if st == "survived" and n in equivalents)
    if listed:
        print("  equivalent mutants:")
        for name in listed:
            print(f"    {name}  # {equivalents[name]}")
    if args.list_survivors:
        print("  survivors and untested mutants:")
        for name in sorted(n for n, st in statuses.items()
                           if (st == "survived" and n not in equivalents)
                           or (st == "no tests" and _function(n) not in IMPORT_TIME)
                           or st == "suspicious"):
            print(f"    {name}: {statuses[name]}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
