"""Survivors of the first mutation run in summary.py and rotations.py, killed by behaviour:

* the z-up attitude quaternion is the NED one seen through F = diag(1, -1, -1);
* the summary of a one-frame or an empty run is defined, integer columns are summed as floats,
  and the twin's block is the main block computed on the same columns (after the transient).
"""

from __future__ import annotations

import math

import numpy as np
import pytest

from sim_core import Simulation, scenarios
from sim_core.rotations import R_from_quat_wxyz, R_world_body, quat_wxyz_zup
from sim_core.summary import fault_counts, rms, summarize


@pytest.mark.parametrize("angles", [(0.3, -0.2, 1.1), (-1.0, 0.7, -2.5), (0.05, 0.4, 3.0)])
def test_zup_quaternion_is_the_ned_rotation_seen_through_the_axis_flip(angles: tuple) -> None:
    F = np.diag([1.0, -1.0, -1.0])
    q = quat_wxyz_zup(*angles)
    assert np.linalg.norm(q) == pytest.approx(1.0, rel=1e-12)
    np.testing.assert_allclose(R_from_quat_wxyz(q), F @ R_world_body(*angles) @ F, atol=1e-12)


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


def _columns(sim: Simulation, rows: np.ndarray) -> dict[str, np.ndarray]:
    return {n: rows[:, i] for i, n in enumerate(sim.field_names)}


def test_summary_of_a_one_frame_run_has_its_final_values() -> None:
    sim = Simulation(scenarios.get("paper"), seed=0)
    cols = _columns(sim, sim.run(1))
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
    cols = _columns(sim, rows)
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
