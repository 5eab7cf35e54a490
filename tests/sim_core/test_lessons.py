"""Each lesson preset's claim, the one its "what to watch" text makes, as a test.

Every run here flies the lesson's adaptive flight and its twin on identical noise and wind, seed 0,
for the preset's own duration or less.
"""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from sim_core import Simulation, scenarios
from sim_core.params import apply_changes
from sim_core.telemetry import FAULT_ATTITUDE, FAULT_SATURATION

CHANNELS = ("roll", "pitch", "yaw", "alt")


def _fly(config, seconds: float, seed: int = 0) -> dict[str, np.ndarray]:
    sim = Simulation(dataclasses.replace(config, twin=True), seed=seed)
    rows = sim.run(round(seconds / config.sample_time_s))
    return {name: rows[:, i] for i, name in enumerate(sim.field_names)}


def _m_error(c: dict[str, np.ndarray], ch: str, window: np.ndarray, prefix: str = "") -> float:
    """Median |M / M* - 1| over ``window``."""
    ratio = c[f"{prefix}M_{ch}"][window] / c[f"{prefix}M_ideal_{ch}"][window]
    return float(np.median(np.abs(ratio - 1.0)))


def _b_ratio(c: dict[str, np.ndarray], ch: str, window: np.ndarray, prefix: str = "") -> float:
    """Median (b1 + b2) / (2 b1_model) over ``window``."""
    b = c[f"{prefix}b1_{ch}"] + c[f"{prefix}b2_{ch}"]
    return float(np.median(b[window] / (2.0 * c[f"{prefix}b1_model_{ch}"][window])))


def _rms(c: dict[str, np.ndarray], ch: str, window: np.ndarray, prefix: str = "") -> float:
    e = c[f"{prefix}{ch}"][window] - c[f"{prefix}{ch}_ref"][window]
    return float(np.sqrt(np.mean(e**2)))


def test_every_lesson_has_two_lines_to_watch_and_a_description() -> None:
    for name in scenarios.NAMES:
        assert len(scenarios.WATCH[name].split("\n")) == 2, name
        assert scenarios.DESCRIPTIONS[name], name


def test_heavy_tether_fixed_twin_loses_the_loop_while_adaptive_holds() -> None:
    c = _fly(scenarios.get("heavy-tether"), 80.0)
    after = c["t_s"] > 5.0
    fault, twin_fault = c["fault"].astype(int), c["twin_fault"].astype(int)
    assert not (fault & FAULT_ATTITUDE).any()
    assert (twin_fault & FAULT_ATTITUDE).any()  # the fixed twin loses the loop
    assert _rms(c, "roll", after, "twin_") > 5 * _rms(c, "roll", after)
    # The mass grew elevenfold and the adaptive M followed it down, inside its band.
    assert c["mass_kg"][-1] == pytest.approx(2.0 + 2.0 * 10.0, rel=0.01)
    late = c["t_s"] > 60.0
    for ch in ("roll", "pitch"):
        assert _m_error(c, ch, late) < 0.1
        assert not c[f"band_hit_{ch}"][late].any()


def test_no_forgetting_m_lags_the_mass_while_the_forgetting_twin_follows() -> None:
    c = _fly(scenarios.get("no-forgetting"), 80.0)
    late = (c["t_s"] > 55.0) & (c["t_s"] < 80.0)
    for ch in ("roll", "pitch"):
        lagging, following = _m_error(c, ch, late), _m_error(c, ch, late, "twin_")
        assert lagging > 0.25 and following < 0.1
        assert lagging > 5 * following


def test_excitation_dither_makes_yaw_and_altitude_m_follow() -> None:
    lesson = scenarios.get("excitation")
    assert lesson.dither.amp_rad > 0 and lesson.dither.alt_m > 0
    on = _fly(lesson, 80.0)
    off = _fly(apply_changes(lesson, {"dither_amp_rad": 0.0, "dither_alt_m": 0.0}), 80.0)
    after = on["t_s"] > 10.0
    for ch in ("yaw", "alt"):
        with_dither, without = _m_error(on, ch, after), _m_error(off, ch, after)
        assert with_dither < 0.1 and with_dither < 0.5 * without, (ch, with_dither, without)
    # The dither is in the reference both flights track: identical for flight and twin.
    np.testing.assert_array_equal(on["yaw_ref"], on["twin_yaw_ref"])
    assert not np.array_equal(on["yaw_ref"], off["yaw_ref"])


def test_estimator_race_flies_two_estimators_on_the_same_disturbances() -> None:
    c = _fly(scenarios.get("estimator-race"), 80.0)
    after = c["t_s"] > 5.0
    np.testing.assert_array_equal(c["wind_x_mps"], c["twin_wind_x_mps"])
    np.testing.assert_allclose(c["roll_meas"] - c["roll"], c["twin_roll_meas"] - c["twin_roll"],
                               atol=1e-12)
    # Both adapt, differently: the two M traces are not the same, both follow M*.
    assert not np.allclose(c["M_roll"], c["twin_M_roll"])
    for ch in ("roll", "pitch"):
        assert _m_error(c, ch, after) < 0.1 and _m_error(c, ch, after, "twin_") < 0.1
    for prefix in ("", "twin_"):
        assert not (c[prefix + "fault"].astype(int) & FAULT_ATTITUDE).any()


def test_model_structure_arx4_is_biased_in_the_hold_and_known_a_is_not() -> None:
    c = _fly(scenarios.get("model-structure"), 300.0)
    hold = c["t_s"] > 200.0
    for ch in ("roll", "pitch"):
        assert _b_ratio(c, ch, hold) > 1.12
        assert 0.97 < _b_ratio(c, ch, hold, "twin_") < 1.05
        assert _m_error(c, ch, hold, "twin_") < _m_error(c, ch, hold)


def test_a_tether_too_heavy_for_the_motors_is_flown_and_the_ceiling_is_reported() -> None:
    config = apply_changes(scenarios.get("paper"), {"tether_density_kg_per_m": 5.0,
                                                    "omega_max_radps": 1300.0})
    sim = Simulation(config, seed=0)
    # 4 b omega_max^2 / g = 6.89 kg can be carried: 2 kg + 5 kg/m * h gives h = 0.98 m.
    ceiling = (4 * 9.6e-6 * 1300.0**2 / 9.81 - 2.0) / 5.0
    (notice,) = sim.notices()
    assert notice.startswith(f"cannot climb above h = {ceiling:.1f} m at omega_max = 1300 rad/s")
    rows = sim.run(round(40.0 / 0.02))
    c = {name: rows[:, i] for i, name in enumerate(sim.field_names)}
    assert np.isfinite(rows).all()
    assert c["alt"].max() < 1.1 * ceiling  # it climbs until thrust runs out, no further
    assert c["alt"].max() > 0.5 * ceiling
    late = c["t_s"] > 20.0
    assert (c["fault"][late].astype(int) & FAULT_SATURATION).mean() > 0.5
    assert c["frozen_alt"][late].mean() > 0.5  # identification stops on saturated data
    # With motors that can carry it, the same tether is no notice.
    assert Simulation(apply_changes(config, {"omega_max_radps": 4000.0})).notices() == []


def test_the_band_flag_and_fault_bit_say_when_the_band_sets_m() -> None:
    # A band of x1.05 is narrower than the mass growth: M* leaves it during the climb.
    c = _fly(apply_changes(scenarios.get("paper"), {"M_band": 1.05}), 60.0)
    late = c["t_s"] > 40.0
    assert c["band_hit_roll"][late].all()
    ratio = c["M_roll"][late] / c["M_ideal_roll"][late]
    assert (ratio > 1.05).all()  # held above M* by the band's lower edge, M0 / 1.05
    assert (c["fault"][late].astype(int) & 16).all()
    # The fixed twin does not adapt: no band applies to it.
    assert not c["twin_band_hit_roll"].any()
    early = c["t_s"] < 1.0
    assert not c["band_hit_roll"][early].any()


def test_health_fields_are_the_estimators_own_numbers() -> None:
    sim = Simulation(scenarios.get("paper"), seed=0)
    sim.run(500)
    frame = sim.step()
    for c, ch in enumerate(CHANNELS):
        # trace_P_* of a frame is the covariance that produced its estimate.
        assert frame[f"trace_P_{ch}"] == pytest.approx(np.trace(sim.flight.P[c]), rel=1e-12)
        assert frame[f"residual_{ch}"] == pytest.approx(sim.flight.residual[c], rel=1e-12)
        assert frame[f"frozen_{ch}"] in (0.0, 1.0)


def test_estimator_and_structure_switch_live_without_a_bump() -> None:
    sim = Simulation(scenarios.get("paper"), seed=0)
    sim.run(1500)
    for estimator, structure in (("kalman", "arx4"), ("window", "known-a"), ("efra", "known-a"),
                                 ("nlms", "known-a"), ("rls", "arx4"), ("forgetting", "arx4")):
        M_before = sim.flight.M.copy()
        sim.set_params(estimator=estimator, model_structure=structure)
        frame = sim.step()
        # M moves on from where it was: the new estimator starts from the present estimate.
        np.testing.assert_allclose([frame[f"M_{ch}"] for ch in CHANNELS], M_before, rtol=0.02)
        rows = sim.run(500)
        assert np.isfinite(rows).all(), estimator
        assert sim.flight.P.shape[-1] == (4 if structure == "arx4" else 2)
        assert (np.linalg.eigvalsh(sim.flight.P) > 0).all(), estimator
