"""Measure every lesson's claims over seeds 0-9 and print, per claim, the spread against the one
its text quotes.

    .venv/bin/python scripts/measure_lessons.py [LESSON ...] [--markdown]

A claim is fine when every seed holds it and the measured spread, rounded as the text quotes
it, is the quoted one. tests/sim_core/test_lessons.py checks the same.
"""

from __future__ import annotations

import argparse
import sys
import time

from sim_core import lessons


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("names", nargs="*", metavar="LESSON",
                        help=f"default: all ({', '.join(lessons.NAMES)})")
    parser.add_argument("--markdown", action="store_true", help="print a Markdown table")
    args = parser.parse_args(argv)
    bad = 0
    if args.markdown:
        print("| lesson | claim | threshold | measured (seeds 0-9) | quoted | holds |")
        print("|---|---|---|---|---|---|")
    for name in args.names or lessons.NAMES:
        lesson = lessons.get(name)
        t0 = time.perf_counter()
        values = lessons.measure(lesson)
        if not args.markdown:
            print(f"== {name} ({lesson.duration_s:g} s x {len(lessons.SEEDS)} seeds, "
                  f"{time.perf_counter() - t0:.1f} s)")
        for c, row in zip(lesson.claims, values, strict=True):
            measured = lessons.format_spread(row.min(), row.max(), c.digits, c.unit)
            quoted = lessons.format_spread(*c.spread, c.digits, c.unit)
            holds = all(c.holds(v) for v in row)
            ok = holds and measured == quoted
            bad += not ok
            if args.markdown:
                print(f"| {name} | {c.metric} {dict(c.args)} | {c.op} {c.value:g} | "
                      f"{row.min():.6g} - {row.max():.6g} | {quoted} | {holds} |")
            else:
                print(f"  {'ok ' if ok else 'BAD'} {c.metric:16s} {c.op} {c.value:<8g} "
                      f"measured {row.min():.6g} .. {row.max():.6g}  quoted {quoted}"
                      f"{'' if measured == quoted else f'  (measured rounds to {measured})'}")
    return 1 if bad else 0


if __name__ == "__main__":
    sys.exit(main())
