"""Behaviour of sim_core.summary on synthetic telemetry with closed-form answers."""

from __future__ import annotations

import json
import math

import numpy as np
import pytest
from quiet_columns import quiet_columns

from sim_core import Simulation, scenarios
from sim_core.params import CHANNELS, SimConfig
from sim_core.summary import fault_counts, rms, summarize
from sim_core.telemetry import FAULT_BITS

DT = 0.02
N = 1000  # 20 s at 50 Hz; t_s = 0.02 ... 20.0 (time advances before a frame is recorded)


def _columns(twin: bool = False, n: int = N) -> dict[str, np.ndarray]:
    """Every schema column, filled with a quiet, perfectly tracking flight."""
    return quiet_columns(twin, n)


def test_rms_of_a_sinusoid_after_the_transient() -> None:
    cols = _columns()
    t = cols["t_s"]
    amp = 0.3
    cols["roll_ref"] = np.sin(2 * t)
    # Error: 15 whole periods of a 1 s sinusoid after t = 5 s, and a huge error before it.
    cols["roll"] = cols["roll_ref"] + np.where(t > 5.0, amp * np.sin(2 * math.pi * t), 100.0)
    cols["alt"] = cols["alt_ref"] + np.where(t > 5.0, -0.25, 7.0)
    s = summarize(cols, SimConfig())
    assert s["roll"]["rms_error"] == pytest.approx(amp / math.sqrt(2), rel=1e-12)
    assert s["alt"]["rms_error"] == pytest.approx(0.25, rel=1e-12)
    assert s["pitch"]["rms_error"] == 0.0


def test_transient_window_can_be_changed() -> None:
    cols = _columns()
    t = cols["t_s"]
    cols["yaw"] = np.where(t > 10.0, 0.0, 2.0)
    # An error of 2 during 5-10 s, a third of the 5-20 s window.
    assert summarize(cols, SimConfig())["yaw"]["rms_error"] == pytest.approx(2.0 / math.sqrt(3))
    assert summarize(cols, SimConfig(), transient_s=10.0)["yaw"]["rms_error"] == 0.0


def test_final_values_and_linearised_model() -> None:
    cols = _columns()
    cols["a1_pitch"][-1] = -1.98
    cols["a2_pitch"][-1] = 0.97
    cols["b1_pitch"][-1] = 1.5e-3
    cols["b2_pitch"][-1] = 1.7e-3
    cols["b1_model_pitch"] = np.linspace(1e-3, 2e-3, N)
    cols["M_pitch"][-1] = 0.25
    cols["M_ideal_pitch"][-1] = 0.2
    s = summarize(cols, SimConfig())["pitch"]
    assert s["final_identified"] == {"a1": -1.98, "a2": 0.97, "b1": 1.5e-3, "b2": 1.7e-3}
    assert s["final_model"] == {"a1": -2.0, "a2": 1.0, "b1": 2e-3, "b2": 2e-3}
    assert s["final_M"] == 0.25
    assert s["final_M_ideal"] == 0.2


def test_median_relative_gain_error() -> None:
    cols = _columns(n=5)
    cols["M_ideal_alt"] = np.array([2.0, 4.0, 1.0, 0.5, 10.0])
    rel = np.array([0.1, -0.3, 0.2, 0.05, -0.4])
    cols["M_alt"] = cols["M_ideal_alt"] * (1 + rel)
    assert summarize(cols, SimConfig())["alt"]["median_M_rel_error"] == pytest.approx(0.2)


def test_median_gain_error_ignores_undefined_ratios() -> None:
    cols = _columns(n=4)
    cols["M_ideal_roll"] = np.array([0.0, np.nan, 1.0, 1.0])
    cols["M_roll"] = np.array([1.0, 1.0, 1.5, 1.1])
    assert summarize(cols, SimConfig())["roll"]["median_M_rel_error"] == pytest.approx(0.3)


def test_top_level_mass_and_duration() -> None:
    cols = _columns()
    s = summarize(cols, SimConfig())
    assert s["final_mass_kg"] == pytest.approx(4.0)
    assert s["duration_s"] == pytest.approx(N * DT)


def test_fault_counts_count_each_bit() -> None:
    cols = _columns(n=16)
    n_bits = len(FAULT_BITS)
    cols = _columns(n=2**n_bits)
    # Every bit pattern once: each bit is set in half of them.
    cols["fault"] = np.arange(2**n_bits, dtype=float)
    expected = {name: 2 ** (n_bits - 1) for name in FAULT_BITS}
    assert summarize(cols, SimConfig())["fault_counts"] == expected

    fault = np.zeros(10)
    fault[[1, 2]] = FAULT_BITS["saturation"]
    fault[3] = FAULT_BITS["saturation"] | FAULT_BITS["ground"]
    fault[7] = FAULT_BITS["nan"] | FAULT_BITS["attitude"]
    fault[8] = np.nan  # a corrupt flag column counts as no fault
    assert fault_counts(fault) == {"nan": 1, "saturation": 3, "ground": 1, "attitude": 1,
                                   "band": 0}


def test_diverged_run_gives_none_and_stays_json_safe() -> None:
    cols = _columns()
    cols["roll"][600:] = np.nan
    cols["a1_roll"][-1] = np.inf
    cols["M_roll"][-1] = np.nan
    s = summarize(cols, SimConfig())
    assert s["roll"]["rms_error"] is None
    assert s["roll"]["final_identified"]["a1"] is None
    assert s["roll"]["final_M"] is None
    json.dumps(s, allow_nan=False)  # raises on NaN or inf


def test_twin_block_only_with_fixed_columns() -> None:
    assert "fixed" not in summarize(_columns(twin=False), SimConfig())

    cols = _columns(twin=True)
    cols["twin_roll"] = cols["twin_roll_ref"] + 0.5
    cols["twin_mass_kg"][-1] = 3.5
    cols["twin_fault"][:3] = FAULT_BITS["saturation"]
    s = summarize(cols, SimConfig())
    assert s["fixed"]["roll"]["rms_error"] == pytest.approx(0.5)
    assert s["roll"]["rms_error"] == 0.0
    assert s["fixed"]["final_mass_kg"] == 3.5
    assert s["fixed"]["fault_counts"]["saturation"] == 3
    assert s["fault_counts"]["saturation"] == 0
    assert set(s["fixed"]) >= set(CHANNELS)
    json.dumps(s, allow_nan=False)


def test_rms_helper() -> None:
    assert rms(np.array([3.0, -3.0, 3.0])) == pytest.approx(3.0)
    assert rms(np.array([])) is None


# -- edges: one sample, integers, an empty run, and the twin's block of a real flight ------------
def test_rms_of_one_sample_and_of_integers() -> None:
    assert rms(np.array([3.0])) == 3.0
    assert rms(np.array([-2.0])) == 2.0
    assert rms(np.array([], dtype=float)) is None
    big = np.array([2**32, -(2**32)], dtype=np.int64)  # squares overflow int64
    assert rms(big) == pytest.approx(2.0**32, rel=1e-12)


def test_fault_counts_of_integer_and_nan_columns() -> None:
    ints = fault_counts(np.array([0, 1, 3, 1], dtype=np.int64))
    floats = fault_counts(np.array([0.0, 1.0, 3.0, 1.0]))
    assert ints == floats
    assert fault_counts(np.array([math.nan, 1.0])) == fault_counts(np.array([0.0, 1.0]))


def _flown_columns(sim: Simulation, rows: np.ndarray) -> dict[str, np.ndarray]:
    return {n: rows[:, i] for i, n in enumerate(sim.field_names)}


def test_summary_of_a_one_frame_run_has_its_final_values() -> None:
    sim = Simulation(scenarios.get("paper"), seed=0)
    cols = _flown_columns(sim, sim.run(1))
    out = summarize(cols, sim.config)
    assert out["final_mass_kg"] == pytest.approx(float(cols["mass_kg"][0]))
    assert out["roll"]["final_M"] == pytest.approx(float(cols["M_roll"][0]))
    assert out["duration_s"] == pytest.approx(sim.config.sample_time_s)


def test_summary_of_an_empty_run() -> None:
    sim = Simulation(scenarios.get("paper"), seed=0)
    cols = {n: np.array([], dtype=float) for n in sim.field_names}
    out = summarize(cols, sim.config)
    assert out["duration_s"] == 0.0
    assert out["final_mass_kg"] is None and out["roll"]["rms_error"] is None
    assert out["roll"]["median_M_rel_error"] is None


def test_twin_block_is_the_main_block_of_the_same_columns() -> None:
    config = scenarios.get("paper")
    sim = Simulation(config, seed=0)
    rows = sim.run(400)  # 8 s: some frames inside the 5 s transient, some after
    cols = _flown_columns(sim, rows)
    main = {n: c for n, c in cols.items() if not n.startswith("twin_")}
    both = {**main, **{"twin_" + n: c for n, c in main.items() if n != "t_s"}}
    out = summarize(both, sim.config)
    alone = summarize(main, sim.config)
    assert "fixed" in out and "fixed" not in alone
    fixed = out.pop("fixed")
    assert out == alone
    for key, block in fixed.items():
        assert block == alone[key], key
    # The transient is left out of the tracking error.
    t = main["t_s"]
    err = main["roll"] - main["roll_ref"]
    assert out["roll"]["rms_error"] == pytest.approx(float(np.sqrt(np.mean(err[t > 5.0] ** 2))))
