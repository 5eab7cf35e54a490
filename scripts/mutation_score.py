"""Run mutmut (optional) and print the mutation score, equivalent mutants excluded.

Usage::

    python scripts/mutation_score.py --run [PATTERN ...]   # mutmut run, then the score
    python scripts/mutation_score.py                       # the score of the last run

PATTERNs are mutmut name globs (e.g. ``'sim_core.controller.*'``); without them every mutant in
``[tool.mutmut]`` scope is run (results of unchanged functions are reused from ``build/mutants``).
The equivalent mutants are listed in ``tests/mutation_equivalents.txt``, one per line::

    sim_core.wind.x_gust_1cos__mutmut_3    # reason it cannot change behaviour

A listed mutant that no longer survives (killed, or renamed after a code change) is reported as
stale and not subtracted. The score is (killed + timeouts) / (checked - equivalents).
"""

from __future__ import annotations

import argparse
import os
import re
import subprocess
import sys
import time
from collections import Counter
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
EQUIVALENTS = ROOT / "tests" / "mutation_equivalents.txt"
MUTMUT = Path(sys.executable).with_name("mutmut")
LINE = re.compile(r"^\s*(\S+): (.+?)\s*$")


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


def score(statuses: dict[str, str], equivalents: dict[str, str]) -> dict[str, object]:
    counts = Counter(statuses.values())
    equivalent = sorted(n for n, s in statuses.items() if s == "survived" and n in equivalents)
    stale = sorted(n for n in equivalents if statuses.get(n) != "survived")
    killed = counts["killed"] + counts["caught by type check"]
    timeouts = counts["timeout"]
    survived = counts["survived"] - len(equivalent)
    checked = killed + timeouts + survived
    return {
        "killed": killed, "survived": survived, "timeouts": timeouts,
        "equivalent": len(equivalent), "no tests": counts["no tests"],
        "suspicious": counts["suspicious"], "segfault": counts["segfault"],
        "not checked": counts["not checked"], "stale equivalents": stale,
        "score": (killed + timeouts) / checked if checked else float("nan"),
    }


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--run", action="store_true", help="run mutmut first")
    parser.add_argument("--max-children", type=int,
                        default=int(os.environ.get("MUTATION_JOBS", "2")))
    parser.add_argument("--list-survivors", action="store_true")
    parser.add_argument("patterns", nargs="*")
    args = parser.parse_args(argv)
    elapsed = None
    if args.run:
        start = time.monotonic()
        cmd = [str(MUTMUT), "run", "--max-children", str(args.max_children), *args.patterns]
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
    print("mutation score (sim_core/, app/routes/deps.py, app/settings.py, app/schemas.py)")
    for key in ("killed", "survived", "timeouts", "equivalent", "no tests", "suspicious",
                "segfault", "not checked"):
        print(f"  {key:<12} {s[key]}")
    print(f"  score        {100 * s['score']:.1f} %  (killed + timeouts) / (checked - equivalent)")
    if elapsed is not None:
        print(f"  run time     {elapsed / 60:.1f} min")
    if s["stale equivalents"]:
        print("  stale entries in tests/mutation_equivalents.txt (no longer surviving):")
        for name in s["stale equivalents"]:
            print(f"    {name}")
    listed = sorted(n for n, st in statuses.items() if st == "survived" and n in equivalents)
    if listed:
        print("  equivalent mutants:")
        for name in listed:
            print(f"    {name}  # {equivalents[name]}")
    if args.list_survivors:
        print("  survivors:")
        for name in sorted(n for n, st in statuses.items()
                           if st == "survived" and n not in equivalents):
            print(f"    {name}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
