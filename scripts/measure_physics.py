"""Print the figures of the cable tether, the wind on the attitude and the nonlinear identification.

Each figure is measured on the engine as a user flies it (``Simulation``, or ``fly_metrics`` for
the batch):

- calm hover on the cable: the tension at the quad against rho g h;
- wind on nonlinear-climb with the cable: 8 m/s with moderate turbulence against calm, the roll
  tracking error and the cable tension;
- one simulated hour of nonlinear-climb: how often the band sets M, and M/M* on every channel in
  the last 10 minutes;
- the heavy tether (3 kg/m, omega_max 5000 rad/s) over an hour: whether the flight holds;
- the cable's cost: the live step with its twin and the batch at N = 1000, against the straight
  tether.

Run: ``.venv/bin/python scripts/measure_physics.py [--seeds 3] [--hour 3600]``.
"""

from __future__ import annotations

import argparse
import time

import numpy as np

from sim_core import Simulation, scenarios
from sim_core.batch import fly_metrics
from sim_core.params import CHANNELS, apply_changes


def _frames(config, seed: int, steps: int, every: int = 1) -> tuple[tuple[str, ...], np.ndarray]:
    sim = Simulation(config, seed=seed)
    rows = [row for k in range(steps) if (row := sim.step_row()) and k % every == 0]
    return sim.field_names, np.array(rows)


def _col(names: tuple[str, ...], frames: np.ndarray, name: str) -> np.ndarray:
    return frames[:, names.index(name)]


def cable_in_wind(seeds: int) -> None:
    base = apply_changes(scenarios.get("nonlinear-climb"), {"tether_model": "cable",
                                                            "twin": False})
    figures = {}
    for label, change in (("calm hover (no attitude references)", {"roll_amp_rad": 0.0,
                                                                    "pitch_amp_rad": 0.0}),
                          ("calm", {}),
                          ("8 m/s, moderate", {"wind_speed_mps": 8.0, "turbulence": "moderate"})):
        rms, tension, ratio = [], [], []
        for seed in range(seeds):
            names, f = _frames(apply_changes(base, change), seed, 4000)
            t = _col(names, f, "t_s")
            hold = t > 70.0  # hovering at 10 m
            err = _col(names, f, "roll") - _col(names, f, "roll_ref")
            rms.append(float(np.sqrt(np.mean(err[t > 5.0] ** 2))))
            pull = float(np.mean(_col(names, f, "tether_force_N")[hold]))
            tension.append(pull)
            rho, g = base.tether.density_kg_per_m, base.quad.g_mps2
            ratio.append(pull / (rho * g * float(np.mean(_col(names, f, "z_m")[hold]))))
        figures[label] = (np.mean(rms), np.mean(tension))
        print(f"cable, {label}: roll RMS error {min(rms):.4f}-{max(rms):.4f} rad, tension at the "
              f"quad {min(tension):.1f}-{max(tension):.1f} N, tension / (rho g h) "
              f"{min(ratio):.3f}-{max(ratio):.3f} (seeds 0-{seeds - 1})")
    (calm_rms, calm_t), (wind_rms, wind_t) = figures["calm"], figures["8 m/s, moderate"]
    print(f"the wind raises the roll RMS error by {100 * (wind_rms / calm_rms - 1):.0f} % and the "
          f"tension by {100 * (wind_t / calm_t - 1):.0f} %")


def hour(config, label: str, seeds: int, duration_s: float) -> None:
    steps = round(duration_s / config.sample_time_s)
    for seed in range(seeds):
        names, f = _frames(config, seed, steps, every=10)
        t = _col(names, f, "t_s")
        last = t > duration_s - 600.0
        lost = bool((_col(names, f, "fault").astype(int) & 8).any())
        parts = []
        for ch in CHANNELS:
            r = _col(names, f, f"M_{ch}")[last] / _col(names, f, f"M_ideal_{ch}")[last]
            inside = 100 * np.mean((r >= 0.9) & (r <= 1.1))
            band = 100 * np.mean(_col(names, f, f"band_hit_{ch}"))
            parts.append(f"{ch} M/M* median {np.median(r):.3f}, {inside:.0f} % of frames in "
                         f"0.9-1.1, band {band:.2f} %")
        print(f"{label}, seed {seed}: attitude lost {lost}; " + "; ".join(parts))


def cost() -> None:
    for label, change in (("straight", {}), ("cable", {"tether_model": "cable"})):
        config = apply_changes(scenarios.get("nonlinear-climb"), {"twin": True, **change})
        sim = Simulation(config, seed=0)
        sim.run(50)
        best = np.inf
        for _ in range(3):
            t0 = time.perf_counter()
            for _ in range(2000):
                sim.step_row()
            best = min(best, (time.perf_counter() - t0) / 2000)
        fly_metrics([config], [0], 0.1)  # compiled before the clock starts
        n, duration = 1000, 10.0
        c0 = time.process_time()
        fly_metrics([config] * n, list(range(n)), duration)
        cpu = time.process_time() - c0
        print(f"{label}: live step with its twin {best * 1e6:.1f} us ({0.02 / best:,.0f}x real "
              f"time); batch N = {n}: {n * duration / cpu:,.0f} flight-s per CPU s")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seeds", type=int, default=3, help="seeds 0..N-1 (default 3)")
    ap.add_argument("--hour", type=float, default=3600.0, help="the long flights' length, s")
    args = ap.parse_args()
    cable_in_wind(args.seeds)
    climb = apply_changes(scenarios.get("nonlinear-climb"), {"twin": False})
    hour(climb, "nonlinear-climb, one hour", args.seeds, args.hour)
    heavy = apply_changes(climb, {"tether_density_kg_per_m": 3.0, "omega_max_radps": 5000.0})
    hour(heavy, "3 kg/m, omega_max 5000", args.seeds, args.hour)
    cost()


if __name__ == "__main__":
    main()
