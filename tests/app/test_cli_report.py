"""Behaviour of ``tetherlab run | bench | serve`` and of the offline HTML report."""

from __future__ import annotations

import csv
import json
import math
import re
import subprocess
import sys
import types
from pathlib import Path

import numpy as np
import plotly.offline
import pytest

from app.cli import main
from app.figures import FIGURES
from app.report import decimate, write_report
from sim_core import scenarios
from sim_core.params import CHANNELS
from sim_core.summary import summarize
from sim_core.telemetry import FAULT_BITS, field_names

SUMMARY_CHANNEL_KEYS = {"rms_error", "final_identified", "final_model", "median_M_rel_error",
                        "final_M", "final_M_ideal"}
PAPER_FIGURES = set(range(3, 18))


def _read_csv(path: Path) -> tuple[list[str], np.ndarray]:
    with path.open(newline="") as fh:
        rows = list(csv.reader(fh))
    return rows[0], np.array([[float(v) for v in row] for row in rows[1:]])


def _run(tmp_path: Path, name: str, *extra: str) -> Path:
    out = tmp_path / name
    assert main(["run", "--out", str(out), *extra]) == 0
    return out


@pytest.fixture(scope="module")
def paper_run(tmp_path_factory: pytest.TempPathFactory) -> Path:
    # Without the twin that a lesson's scenario flies by default: the plain summary.
    return _run(tmp_path_factory.mktemp("cli"), "paper", "--scenario", "paper",
                "--duration", "10", "--no-twin")


@pytest.fixture(scope="module")
def twin_run(tmp_path_factory: pytest.TempPathFactory) -> Path:
    return _run(tmp_path_factory.mktemp("cli"), "twin", "--scenario", "paper",
                "--duration", "6", "--twin")


def test_run_writes_csv_with_schema_header_and_one_row_per_step(paper_run: Path) -> None:
    header, data = _read_csv(paper_run / "telemetry.csv")
    assert tuple(header) == field_names(scenarios.get("paper").twin)
    assert data.shape == (500, len(header))
    t = data[:, header.index("t_s")]
    assert np.allclose(np.diff(t), 0.02)


def test_summary_json_matches_the_csv(paper_run: Path) -> None:
    header, data = _read_csv(paper_run / "telemetry.csv")
    record = json.loads((paper_run / "summary.json").read_text())
    assert {"final_mass_kg", "duration_s", "fault_counts", "params", "seed",
            "scenario"} <= set(record)
    assert record["scenario"] == "paper"
    assert record["seed"] == 0
    for ch in CHANNELS:
        assert set(record[ch]) == SUMMARY_CHANNEL_KEYS
    assert "fixed" not in record
    # repr precision in the CSV: the last mass reads back exactly
    assert record["final_mass_kg"] == data[-1, header.index("mass_kg")]
    assert record["duration_s"] == pytest.approx(10.0)
    fault = data[:, header.index("fault")].astype(int)
    assert record["fault_counts"] == {
        name: int(np.count_nonzero(fault & bit)) for name, bit in FAULT_BITS.items()
    }
    assert record["params"]["plant"] == scenarios.get("paper").plant


def test_report_is_self_contained_with_all_figure_captions(paper_run: Path) -> None:
    text = (paper_run / "report.html").read_text(encoding="utf-8")
    js = plotly.offline.get_plotlyjs()
    assert js in text, "plotly.js must be inlined"
    assert text.count(js) == 1
    # plotly.js itself mentions CDN URLs as defaults of features the report does not use (maps,
    # topojson); everything else in the page must reference nothing outside it.
    rest = text.replace(js, "")
    assert "cdn." not in rest
    assert 'src="http' not in rest and "src='http" not in rest
    assert "http" not in rest
    assert not re.search(r"<script[^>]*\ssrc\s*=", text)
    assert "<link" not in rest
    captions = re.findall(r"<figcaption>(.*?)</figcaption>", text)
    shown: set[int] = set()
    for caption in captions:
        if m := re.match(r"Figs?\. (\d+)(?:-(\d+))?\. ", caption):
            shown |= set(range(int(m[1]), int(m[2] or m[1]) + 1))
    assert shown == PAPER_FIGURES, captions
    # One figure per definition, anchored by its id: the same figures as the live page's charts.
    assert len(captions) == len(FIGURES)
    for fig in FIGURES:
        assert f"id='{fig.id}-figure'" in text, fig.id
    assert text.count("Plotly.newPlot") == len(FIGURES)


def test_twin_run_records_the_fixed_gain_flight(twin_run: Path) -> None:
    header, data = _read_csv(twin_run / "telemetry.csv")
    assert tuple(header) == field_names(True)
    assert data.shape[0] == 300
    record = json.loads((twin_run / "summary.json").read_text())
    assert set(record["fixed"]) >= set(CHANNELS)
    assert set(record["fixed"]["roll"]) == SUMMARY_CHANNEL_KEYS
    assert record["params"]["twin"] is True
    assert "fixed gain" in (twin_run / "report.html").read_text(encoding="utf-8")


def test_unset_options_keep_the_scenario_and_set_ones_apply(tmp_path: Path) -> None:
    base = scenarios.get("nonlinear-climb")
    out = _run(tmp_path, "a", "--scenario", "nonlinear-climb", "--duration", "0.5")
    params = json.loads((out / "summary.json").read_text())["params"]
    assert params["plant"] == base.plant
    assert params["tether_density_kg_per_m"] == base.tether.density_kg_per_m
    assert params["adaptive"] is base.estimator.adaptive

    out = _run(tmp_path, "b", "--scenario", "nonlinear-climb", "--duration", "0.5",
               "--plant", "linear", "--density", "0.3", "--wind-speed", "2", "--wind-dir-deg",
               "90", "--turbulence", "light", "--noise-deg", "0.1", "--forgetting", "0.995",
               "--fixed-gain", "--seed", "7")
    record = json.loads((out / "summary.json").read_text())
    params = record["params"]
    assert params["plant"] == "linear"
    assert params["tether_density_kg_per_m"] == 0.3
    assert params["wind_speed_mps"] == 2.0
    assert params["wind_dir_rad"] == pytest.approx(math.pi / 2)
    assert params["turbulence"] == "light"
    assert params["noise_deg"] == 0.1
    assert params["forgetting"] == 0.995
    assert params["adaptive"] is False
    assert record["seed"] == 7


@pytest.mark.parametrize(
    ("args", "option"),
    [
        (["--turbulence", "hurricane"], "--turbulence"),
        (["--density", "-1"], "--density"),
        (["--density", "nan"], "--density"),
        (["--forgetting", "1.5"], "--forgetting"),
        (["--plant", "quantum"], "--plant"),
        (["--duration", "0"], "--duration"),
        (["--scenario", "mars"], "--scenario"),
        (["--density", "6"], "--density"),  # above the declared 5 kg/m
        (["--tether-density-kg-per-m", "-1"], "--tether-density-kg-per-m"),
        (["--estimator", "magic"], "--estimator"),
        (["--window-length", "2.5"], "--window-length"),
        (["--dither-alt-m", "inf"], "--dither-alt-m"),
    ],
)
def test_bad_arguments_exit_2_naming_the_option(
    tmp_path: Path, capsys: pytest.CaptureFixture[str], args: list[str], option: str
) -> None:
    out = tmp_path / "never"
    with pytest.raises(SystemExit) as info:
        main(["run", "--out", str(out), "--duration", "1", *args])
    assert info.value.code == 2
    err = capsys.readouterr().err
    assert option in err
    assert "Traceback" not in err
    assert not out.exists()


def test_value_errors_are_one_line(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    with pytest.raises(SystemExit):
        main(["run", "--out", str(tmp_path / "x"), "--density", "-1"])
    err = capsys.readouterr().err.strip()
    assert err.count("\n") == 0
    assert err.startswith("tetherlab: error: --tether-density-kg-per-m / --density:")


def test_bench_reports_each_figure_with_units(capsys: pytest.CaptureFixture[str]) -> None:
    assert main(["bench", "--seconds", "0.2", "--repeats", "1", "--calls", "20"]) == 0
    lines = capsys.readouterr().out.strip().splitlines()
    assert len(lines) == 4 + 6
    for line, name in zip(lines[4:], ("rls", "forgetting", "efra", "kalman", "window", "nlms"),
                          strict=True):
        assert line.startswith(f"estimator {name}: ") and "us per update of 4 channels" in line
    assert lines[0].startswith("paper (linear) 0.2 s:") and "x real time" in lines[0]
    assert lines[1].startswith("paper (linear, with the fixed twin) 0.2 s:")
    assert lines[2].startswith("nonlinear-climb (") and "moderate turbulence" in lines[2]
    assert "x real time" in lines[2] and "ms" in lines[2]
    assert "us per call" in lines[3]


def test_serve_without_server_module_exits_1(
    monkeypatch: pytest.MonkeyPatch, capsys: pytest.CaptureFixture[str]
) -> None:
    monkeypatch.setitem(sys.modules, "app.server", None)  # makes the import fail
    with pytest.raises(SystemExit) as info:
        main(["serve"])
    assert info.value.code == 1
    assert "web server" in capsys.readouterr().err


def test_serve_passes_host_and_port(monkeypatch: pytest.MonkeyPatch) -> None:
    calls: list[tuple[str, int]] = []
    fake = types.ModuleType("app.server")
    fake.serve = lambda host, port: calls.append((host, port))  # type: ignore[attr-defined]
    monkeypatch.setitem(sys.modules, "app.server", fake)
    assert main(["serve", "--host", "0.0.0.0", "--port", "8123"]) == 0
    assert calls == [("0.0.0.0", 8123)]


def test_cli_module_is_runnable() -> None:
    proc = subprocess.run([sys.executable, "-m", "app.cli", "run", "--help"],
                          capture_output=True, text=True, check=False,
                          cwd=Path(__file__).resolve().parents[2])
    assert proc.returncode == 0
    assert "--scenario" in proc.stdout and "--twin" in proc.stdout


def test_cli_module_does_not_import_the_web_stack() -> None:
    code = "import sys, app.cli; print('fastapi' in sys.modules or 'uvicorn' in sys.modules)"
    proc = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True,
                          check=True, cwd=Path(__file__).resolve().parents[2])
    assert proc.stdout.strip() == "False"


# ------------------------------------------------------------------------------------------------
# report on synthetic telemetry
# ------------------------------------------------------------------------------------------------


def _synthetic(n: int, twin: bool = False) -> dict[str, np.ndarray]:
    rng = np.random.default_rng(1)
    cols = {name: rng.normal(size=n) for name in field_names(twin)}
    cols["t_s"] = 0.02 * np.arange(n)
    cols["fault"] = np.zeros(n)
    if twin:
        cols["twin_fault"] = np.zeros(n)
    return cols


def test_decimate_keeps_at_most_the_limit_on_a_uniform_time_base() -> None:
    cols = _synthetic(10001)
    small = decimate(cols, 4000)
    t = small["t_s"]
    assert len(t) <= 4000
    assert t[0] == 0.0
    assert np.allclose(np.diff(t), np.diff(t)[0])
    assert all(len(v) == len(t) for v in small.values())
    np.testing.assert_allclose(small["roll"], cols["roll"][:: 10001 // len(t) + 1], rtol=1e-6)
    assert len(decimate(_synthetic(300), 4000)["t_s"]) == 300


def test_report_of_a_long_run_stays_small(tmp_path: Path) -> None:
    from sim_core import SimConfig

    short, long = _synthetic(4000, twin=True), _synthetic(40000, twin=True)
    sizes = []
    for i, cols in enumerate((short, long)):
        path = tmp_path / f"r{i}.html"
        write_report(cols, summarize(cols, SimConfig()), path, title="<b>t</b> & co",
                     config_description={"note": "<script>alert(1)</script>"})
        text = path.read_text(encoding="utf-8")
        assert "<script>alert(1)</script>" not in text  # escaped, not injected
        assert "&lt;b&gt;t&lt;/b&gt; &amp; co" in text
        sizes.append(path.stat().st_size)
    # ten times the frames, (nearly) the same file: traces are decimated to <= 4000 points
    assert sizes[1] <= sizes[0] * 1.05
