"""``tetherlab bench --batch``: every figure is printed, with its unit, from real batch runs."""

from __future__ import annotations

import re
from collections.abc import Callable

import pytest

from app import bench_batch
from app.cli import main


def test_the_batch_bench_prints_throughput_for_every_scenario_and_each_n() -> None:
    lines: list[str] = []
    figures = bench_batch.run(lines.append, plan=((1, 0.5), (3, 0.5)), rss=False)
    text = "\n".join(lines)
    for name, _ in bench_batch.cases():
        for n in (1, 3):
            assert re.search(rf"{re.escape(name)}, N = {n}, 0.5 s: [\d,]+ flight-s per wall s",
                             text)
    assert re.search(r"single flight: [\d,]+x real time", text)
    assert len(figures["throughput"]) == 2 * len(bench_batch.cases()) == 6
    assert all(f["flight_s_per_s"] > 0 for f in figures["throughput"])


def test_peak_rss_is_measured_in_a_fresh_process() -> None:
    r = bench_batch.peak_rss_mib(members=20, duration_s=0.5)
    assert r["peak_mib"] >= r["before_mib"] > 10.0
    assert r["wall_s"] > 0 and r["cpu_s"] > 0


def test_the_cli_flag_runs_the_batch_bench(monkeypatch: pytest.MonkeyPatch,
                                           capsys: pytest.CaptureFixture[str]) -> None:
    seen: list[bool] = []
    real_run = bench_batch.run

    def small(emit: Callable[[str], None], plan: object = None, rss: bool = True) -> dict:
        seen.append(rss)  # the command asks for every figure; the test flies a small plan
        return real_run(emit, plan=((2, 0.2),), rss=False)

    monkeypatch.setattr(bench_batch, "run", small)
    assert main(["bench", "--batch"]) == 0
    assert seen == [True]
    assert "flight-s per wall s" in capsys.readouterr().out
