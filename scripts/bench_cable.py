"""Print the cost of one cable step (us) for 10, 20 and 40 nodes.

A quad hovers 10 m up and 3 m off the anchor in a 5 m/s wind, with its translation integrated
as the engine does (the cable's mean force held over the 0.02 s step) and the attachment dynamic.
The figures are the best and the median over blocks of steps, after the compile and a settling
flight.

Run: ``.venv/bin/python scripts/bench_cable.py``
"""

from __future__ import annotations

import time

import numpy as np

from sim_core._jit import jit
from sim_core.cable import cable_init, cable_params_row, cable_step, cable_work

T_S, MASS_KG, G = 0.02, 2.0, 9.81


@jit
def _hover(pos, vel, n_nodes, cp, x, v, wind, n_steps, n_sub, paid, work, acc):
    """``n_steps`` steps of a point-mass quad holding its place on the cable (PD, feed-forward of
    the last cable force); returns the paid-out length and the substeps taken."""
    fx = fy = fz = 0.0
    subs = 0
    for _ in range(n_steps):
        acc[0] = -4.0 * (x[0] - 3.0) - 4.0 * v[0] - fx / MASS_KG
        acc[1] = -4.0 * x[1] - 4.0 * v[1] - fy / MASS_KG
        acc[2] = -4.0 * (x[2] + 10.0) - 4.0 * v[2] - fz / MASS_KG
        fx, fy, fz, _, paid, n = cable_step(pos, vel, n_nodes, cp, x, v, wind, T_S, n_sub, paid,
                                            MASS_KG, acc, work)
        subs += n
        for a, f in ((0, fx), (1, fy), (2, fz)):
            total = acc[a] + f / MASS_KG
            x[a] += T_S * v[a] + 0.5 * T_S * T_S * total
            v[a] += T_S * total
    return paid, subs


def bench(n_nodes: int, n_sub: int = 2, n_steps: int = 5000,
          blocks: int = 7) -> tuple[float, float, float]:
    """Best and median us per step over the blocks, and the mean substeps per step, hovering in
    a 5 m/s wind (the best is the figure least disturbed by other work on the machine)."""
    cp = cable_params_row()
    pos, vel = np.zeros((n_nodes + 1, 3)), np.zeros((n_nodes + 1, 3))
    work, acc = cable_work(n_nodes), np.zeros(3)
    x, v, wind = np.array([3.0, 0.0, -10.0]), np.zeros(3), np.array([5.0, 0.0, 0.0])
    paid = cable_init(pos, vel, n_nodes, cp, x)
    paid, _ = _hover(pos, vel, n_nodes, cp, x, v, wind, 2500, n_sub, paid, work, acc)
    times, subs = [], 0
    for _ in range(blocks):
        t0 = time.perf_counter()
        paid, s = _hover(pos, vel, n_nodes, cp, x, v, wind, n_steps, n_sub, paid, work, acc)
        times.append((time.perf_counter() - t0) / n_steps * 1e6)
        subs += s
    return float(np.min(times)), float(np.median(times)), subs / (blocks * n_steps)


def main() -> None:
    for n_nodes in (10, 20, 40):
        best, median, subs = bench(n_nodes)
        print(f"{n_nodes:3d} nodes: {best:6.2f} us per 0.02 s step (median {median:.2f}; "
              f"{subs:.1f} substeps)")


if __name__ == "__main__":
    main()
