"""``tetherlab sweep``: the files it writes, and its refusals (status 2, naming the option)."""

from __future__ import annotations

import json
import re
import subprocess
import sys
from pathlib import Path

import numpy as np
import plotly.offline
import pytest

from app.cli import main
from sim_core.batch import metric_names
from sim_core.sweep import read_parquet

SENTINEL = "424242"
ARGS = ["sweep", "--scenario", "paper", "--duration", "6",
        "--grid", "tether_density_kg_per_m=0.2,2", "--grid", "wind_speed_mps=0:8:3",
        "--set", "omega_max_radps=3500", "--seeds", "2"]


@pytest.fixture(scope="module")
def sweep_dir(tmp_path_factory: pytest.TempPathFactory) -> Path:
    out = tmp_path_factory.mktemp("sweep")
    # The console script, as a user runs it.
    exe = Path(sys.executable).with_name("tetherlab")
    done = subprocess.run([str(exe), *ARGS, "--out", str(out), "--keep-traces", "1"],
                          capture_output=True, text=True, timeout=300)
    assert done.returncode == 0, done.stderr
    assert "flew 12 flights of 6 s" in done.stdout
    assert done.stderr == ""  # not a terminal: no progress bar
    return out


def test_results_parquet_has_a_row_per_combination_seed_and_control(sweep_dir: Path) -> None:
    table = read_parquet(sweep_dir / "results.parquet")
    assert list(table) == ["tether_density_kg_per_m", "wind_speed_mps", "seed", "control",
                           *metric_names()]
    assert len(table["seed"]) == 2 * 3 * 2 * 2
    rows = set(zip(table["tether_density_kg_per_m"], table["wind_speed_mps"], table["seed"],
                   table["control"], strict=True))
    assert rows == {(d, w, s, c) for d in (0.2, 2.0) for w in (0.0, 4.0, 8.0) for s in (0, 1)
                    for c in ("adaptive", "fixed")}
    assert table["diverged"].dtype == bool
    assert table["fault_frames"].dtype == np.int64
    assert np.isfinite(table["rms_error_roll"]).all()
    # the heavy tether is carried: the final mass grows with the density
    heavy = table["final_mass_kg"][table["tether_density_kg_per_m"] == 2.0]
    light = table["final_mass_kg"][table["tether_density_kg_per_m"] == 0.2]
    assert heavy.min() > light.max()


def test_sweep_json_holds_spec_versions_wall_time_and_rate(sweep_dir: Path) -> None:
    record = json.loads((sweep_dir / "sweep.json").read_text())
    assert {"spec", "versions", "wall_time_s", "flight_s_per_s", "flights", "rows", "chunks",
            "executor", "command"} <= set(record)
    assert record["spec"]["grids"] == {"tether_density_kg_per_m": [0.2, 2.0],
                                       "wind_speed_mps": [0.0, 4.0, 8.0]}
    assert record["spec"]["sets"] == {"omega_max_radps": 3500.0}
    assert record["spec"]["seeds"] == 2 and record["spec"]["duration_s"] == 6.0
    assert set(record["versions"]) >= {"tetherlab", "numpy", "numba", "dask"}
    assert record["versions"]["numpy"] == np.__version__
    assert record["flight_s_per_s"] == pytest.approx(12 * 6.0 / record["wall_time_s"])
    traces = np.load(sweep_dir / "traces.npz")
    assert traces["traces"].shape[:2] == (1, 2) and traces["signals"][0] == "t_s"


def test_report_opens_offline_with_the_maps(sweep_dir: Path) -> None:
    text = (sweep_dir / "report.html").read_text(encoding="utf-8")
    js = plotly.offline.get_plotlyjs()
    assert text.count(js) == 1
    rest = text.replace(js, "")
    assert "http" not in rest and "cdn." not in rest and "<link" not in rest
    assert not re.search(r"<script[^>]*\ssrc\s*=", text)
    for what in ("adaptive RMS error", "fixed-gain RMS error", "fixed / adaptive RMS",
                 "fixed gain diverged", "Spread over seeds"):
        assert what in rest
    assert "Robustness map over tether_density_kg_per_m and wind_speed_mps" in rest
    assert "The first 1 flight(s) kept (--keep-traces)" in rest


@pytest.mark.parametrize(("extra", "message"), [
    (["--grid", "tether_densty=1"], "--grid tether_densty: unknown parameter name"),
    (["--grid", f"wind_speed_mps={SENTINEL}"], "--grid wind_speed_mps: must be between 0 and 30"),
    (["--set", f"turbulence=x{SENTINEL}"], "--set turbulence: must be one of"),
    (["--set", f"omega_max_radps=1e{SENTINEL}"], "--set omega_max_radps: must be finite"),
    (["--seeds", f"x{SENTINEL}"], "--seeds: must be an integer"),
    (["--duration", f"-{SENTINEL}"], "--duration: must be > 0"),
    (["--scenario", f"x{SENTINEL}"], "--scenario: must be one of"),
    (["--scheduler", f"nowhere{SENTINEL}"], "--scheduler: must be an address"),
])
def test_bad_names_and_values_exit_2_naming_them(tmp_path: Path, capsys: pytest.CaptureFixture,
                                                 extra: list[str], message: str) -> None:
    with pytest.raises(SystemExit) as info:
        main(["sweep", "--duration", "6", "--out", str(tmp_path / "out"), *extra])
    assert info.value.code == 2
    err = capsys.readouterr().err
    assert err.startswith(f"tetherlab: error: {message}")
    assert SENTINEL not in err
    assert not (tmp_path / "out").exists()
