"""A one-hour live session of the paper preset: the length of a lesson, 180,000 steps.

The 80 s runs elsewhere hid the covariance failure: P went indefinite after about 100 s and M was
then held only by its safety band. Here the adaptive flight identifies with the paper's arx4 and
its twin, on the same noise, with known-a; both use the paper preset's forgetting 0.995.
"""

from __future__ import annotations

import numpy as np
import pytest

from sim_core import Simulation, scenarios
from sim_core.params import apply_changes

HOUR_STEPS = 180_000


@pytest.fixture(scope="module")
def hour() -> dict[str, object]:
    config = apply_changes(scenarios.get("paper"), {
        "twin": True, "twin_control": "adaptive", "twin_estimator": "forgetting",
        "twin_model_structure": "known-a", "twin_forgetting": 0.995})
    sim = Simulation(config, seed=0)
    rows = np.empty((HOUR_STEPS, len(sim.field_names)))
    min_eig = {"flight": np.inf, "twin": np.inf}
    symmetric = True
    for k in range(HOUR_STEPS):
        rows[k] = sim.step_row()
        if k % 250 == 0:
            for key, flight in (("flight", sim.flight), ("twin", sim.twin)):
                min_eig[key] = min(min_eig[key], float(np.linalg.eigvalsh(flight.P).min()))
                symmetric &= bool(np.array_equal(flight.P, flight.P.transpose(0, 2, 1)))
    cols = {name: rows[:, i] for i, name in enumerate(sim.field_names)}
    return {"cols": cols, "rows": rows, "min_eig": min_eig, "symmetric": symmetric}


def _b_ratio(c, prefix: str, ch: str) -> np.ndarray:
    return (c[f"{prefix}b1_{ch}"] + c[f"{prefix}b2_{ch}"]) / (2.0 * c[f"{prefix}b1_model_{ch}"])


def _m_error(c, prefix: str, ch: str, window: np.ndarray) -> float:
    return float(np.median(np.abs(c[f"{prefix}M_{ch}"][window] / c[f"{prefix}M_ideal_{ch}"][window]
                                  - 1.0)))


def test_an_hour_keeps_every_value_finite_and_p_positive_definite(hour) -> None:
    assert np.isfinite(hour["rows"]).all()
    assert hour["min_eig"]["flight"] > 0.0 and hour["min_eig"]["twin"] > 0.0
    assert hour["symmetric"]
    c = hour["cols"]
    assert c["t_s"][-1] == pytest.approx(3600.0 - 0.02)
    for prefix in ("", "twin_"):
        for ch in ("roll", "pitch", "yaw", "alt"):
            assert (c[f"{prefix}trace_P_{ch}"] > 0).all()


def test_an_hour_of_arx4_shows_its_bias_but_never_blows_up(hour) -> None:
    c = hour["cols"]
    last = c["t_s"] >= c["t_s"][-1] - 600.0
    for ch in ("roll", "pitch"):
        ratio = _b_ratio(c, "", ch)[last]
        assert ratio.min() > 0.6 and ratio.max() < 1.6, (ch, ratio.min(), ratio.max())
        # The bias of the four-parameter fit on closed-loop noisy data is there, honestly.
        assert np.median(ratio) > 1.1
        # The band is the last resort; on the excited channels it never binds.
        assert not c[f"band_hit_{ch}"][last].any()


def test_an_hour_of_known_a_keeps_m_on_m_star(hour) -> None:
    c = hour["cols"]
    t = c["t_s"]
    last = t >= t[-1] - 600.0
    climb = (t > 5.0) & (t < 65.0)
    for ch in ("roll", "pitch"):
        assert _m_error(c, "twin_", ch, last) <= _m_error(c, "twin_", ch, climb) + 0.05
        ratio = _b_ratio(c, "twin_", ch)[last]
        assert ratio.min() > 0.85 and ratio.max() < 1.15, (ch, ratio.min(), ratio.max())
