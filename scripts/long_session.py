"""One-hour live sessions of the paper preset, every estimator, both model structures.

Prints, per estimator and channel: the smallest eigenvalue of P over the hour, the range and
median of (b1 + b2) / (2 b1_model) over the last 10 minutes, and the median |M/M* - 1| during the
climb (5-65 s) and over the last 10 minutes, for arx4 (the flight) and known-a (its twin, on the
same noise). A benchmark-like command: it prints figures, it asserts nothing.

    python scripts/long_session.py [--minutes 60] [--estimators rls,forgetting,...]
"""

from __future__ import annotations

import argparse
import time

import numpy as np

from sim_core import Simulation, scenarios
from sim_core.params import CHANNELS, ESTIMATORS, apply_changes


def session(estimator: str, minutes: float, seed: int = 0) -> tuple[dict[str, np.ndarray], dict]:
    config = apply_changes(scenarios.get("paper"), {
        "estimator": estimator, "twin": True, "twin_control": "adaptive",
        "twin_estimator": estimator, "twin_model_structure": "known-a",
        "twin_forgetting": scenarios.get("paper").estimator.forgetting})
    sim = Simulation(config, seed=seed)
    n = round(minutes * 60.0 / config.sample_time_s)
    rows = np.empty((n, len(sim.field_names)))
    min_eig = {"": np.inf, "twin_": np.inf}
    for k in range(n):
        rows[k] = sim.step_row()
        if k % 250 == 0:
            for prefix, flight in (("", sim.flight), ("twin_", sim.twin)):
                min_eig[prefix] = min(min_eig[prefix], float(np.linalg.eigvalsh(flight.P).min()))
    return {name: rows[:, i] for i, name in enumerate(sim.field_names)}, min_eig


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--minutes", type=float, default=60.0)
    parser.add_argument("--estimators", default=",".join(ESTIMATORS))
    args = parser.parse_args()
    for estimator in args.estimators.split(","):
        t0 = time.perf_counter()
        c, min_eig = session(estimator, args.minutes)
        wall = time.perf_counter() - t0
        t = c["t_s"]
        last = t >= t[-1] - 600.0
        climb = (t > 5.0) & (t < 65.0)
        print(f"{estimator} ({args.minutes:g} min, {wall:.0f} s wall, finite "
              f"{bool(np.isfinite(np.column_stack(list(c.values()))).all())})")
        for prefix, structure in (("", "arx4"), ("twin_", "known-a")):
            print(f"  {structure}: min eig(P) {min_eig[prefix]:.3g}")
            for ch in CHANNELS:
                b = (c[f"{prefix}b1_{ch}"] + c[f"{prefix}b2_{ch}"]) / (2 * c[f"{prefix}b1_model_{ch}"])
                rel = np.abs(c[f"{prefix}M_{ch}"] / c[f"{prefix}M_ideal_{ch}"] - 1.0)
                band = c[f"{prefix}band_hit_{ch}"][last].mean()
                print(f"    {ch:5s} b-sum ratio last 10 min {b[last].min():.2f}..{b[last].max():.2f}"
                      f" (median {np.median(b[last]):.2f}); |M/M*-1| climb "
                      f"{np.median(rel[climb]):.3f}, last 10 min {np.median(rel[last]):.3f};"
                      f" band {band:.0%}")


if __name__ == "__main__":
    main()
