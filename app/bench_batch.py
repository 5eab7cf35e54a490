"""``tetherlab bench --batch``: the batch engine's throughput and memory, one core.

Figures: flight-seconds per wall second at N = 1, 100, 1000, 10000 members for the paper preset
(linear plant) and ``nonlinear-climb`` with moderate turbulence, on the straight tether and on
the cable; the single flight's real-time factor; the peak resident memory of a 10,000-member,
80 s batch (run in a fresh process, so that nothing else counts). A member is an adaptive flight
and its fixed-gain twin, flown together on identical disturbances: its flight-seconds include
the twin's cost (the second figure counts the twin as a flight of its own). CPU seconds are
printed beside wall seconds: on a shared machine the wall clock also measures the neighbours.
"""

from __future__ import annotations

import json
import subprocess
import sys
import time
from collections.abc import Callable, Sequence

from sim_core import scenarios
from sim_core.batch import fly_metrics
from sim_core.params import SimConfig, apply_changes

#: Members and simulated seconds per timed batch: large N fly shorter, to keep the bench short.
PLAN: tuple[tuple[int, float], ...] = ((1, 80.0), (100, 80.0), (1000, 20.0), (10000, 10.0))
RSS_MEMBERS, RSS_DURATION_S = 10_000, 80.0


def cases() -> list[tuple[str, SimConfig]]:
    """The scenarios of the bench."""
    return [
        ("paper (linear, twin included)", scenarios.get("paper")),
        ("nonlinear-climb (moderate turbulence, twin included)",
         apply_changes(scenarios.get("nonlinear-climb"), {"turbulence": "moderate"})),
        ("nonlinear-climb on the cable (moderate turbulence, twin included)",
         apply_changes(scenarios.get("nonlinear-climb"), {"turbulence": "moderate",
                                                          "tether_model": "cable"})),
    ]


def time_batch(config: SimConfig, n: int, duration_s: float, repeats: int = 1) -> tuple[float,
                                                                                        float]:
    """Best wall and CPU seconds of ``fly_metrics`` over ``n`` members (seeds 0..n-1)."""
    configs, seeds = [config] * n, list(range(n))
    best_wall = best_cpu = float("inf")
    for _ in range(repeats):
        w0, c0 = time.perf_counter(), time.process_time()
        fly_metrics(configs, seeds, duration_s)
        best_wall = min(best_wall, time.perf_counter() - w0)
        best_cpu = min(best_cpu, time.process_time() - c0)
    return best_wall, best_cpu


def peak_rss_mib(members: int = RSS_MEMBERS, duration_s: float = RSS_DURATION_S) -> dict:
    """Peak RSS (MiB) and times of a paper batch of ``members`` flown in a fresh process."""
    code = (
        "import json, resource, time\n"
        "from sim_core import scenarios\n"
        "from sim_core.batch import fly_metrics\n"
        "c = scenarios.get('paper')\n"
        "fly_metrics([c], [0], 0.1)\n"  # load the kernel before the clock starts
        "base = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss\n"
        "w, p = time.perf_counter(), time.process_time()\n"
        f"fly_metrics([c] * {members}, list(range({members})), {duration_s})\n"
        "print(json.dumps({'peak_mib': resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024,"
        " 'before_mib': base / 1024, 'wall_s': time.perf_counter() - w,"
        " 'cpu_s': time.process_time() - p}))\n"
    )
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True,
                         check=True)
    return json.loads(out.stdout.strip().splitlines()[-1])


def run(emit: Callable[[str], None] = print, plan: Sequence[tuple[int, float]] = PLAN,
        rss: bool = True) -> dict:
    """Measure and print every figure; returns them for scripts."""
    figures: dict = {"throughput": []}
    w0 = time.perf_counter()
    fly_metrics([scenarios.get("paper")], [0], 0.1)  # compile or load the kernel first
    emit(f"batch engine ready in {time.perf_counter() - w0:.1f} s (compiled once, then cached)")
    for name, config in cases():
        for n, duration in plan:
            wall, cpu = time_batch(config, n, duration, repeats=3 if n == 1 else 1)
            per_wall, per_cpu = n * duration / wall, n * duration / cpu
            figures["throughput"].append({"case": name, "N": n, "duration_s": duration,
                                          "flight_s_per_s": per_wall,
                                          "flight_s_per_cpu_s": per_cpu})
            emit(f"{name}, N = {n}, {duration:g} s: {per_wall:,.0f} flight-s per wall s "
                 f"({per_cpu:,.0f} per CPU s; {2 * per_wall:,.0f} counting the twin as a "
                 f"flight; wall {wall:.2f} s)")
            if n == 1:
                emit(f"  single flight: {per_wall:,.0f}x real time, with its twin")
    if rss:
        r = peak_rss_mib()
        figures["rss"] = r
        emit(f"{RSS_MEMBERS:,} members ({2 * RSS_MEMBERS:,} flights), {RSS_DURATION_S:g} s, paper: "
             f"peak RSS {r['peak_mib']:,.0f} MiB ({r['before_mib']:,.0f} MiB before the batch), "
             f"{RSS_MEMBERS * RSS_DURATION_S / r['wall_s']:,.0f} flight-s per wall s")
    return figures


if __name__ == "__main__":
    run()
