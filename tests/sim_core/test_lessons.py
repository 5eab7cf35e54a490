"""The lessons: declared once, their claims checked on seeds 0-9 of their own flights, and the
behaviours the claims cannot state alone (the metrics' closed forms: test_lesson_metrics.py).

Every lesson flight here is the live lab's: the adaptive flight and its twin on identical noise
and wind (``recording.fly``, a :class:`Simulation` with the twin on), at the lesson's duration.
The ten seeds of all ten lessons fly in about 35 s.
"""

from __future__ import annotations

import dataclasses
import json
import math

import numpy as np
import pytest

from sim_core import Simulation, lessons, scenarios
from sim_core.lessons import METRICS, format_spread
from sim_core.params import CHANNELS, SimConfig, apply_changes
from sim_core.recording import fly
from sim_core.summary import summarize, summarize_lesson
from sim_core.telemetry import FAULT_ATTITUDE, FAULT_BITS, FAULT_SATURATION

DT = 0.02


def _fly(config: SimConfig, seconds: float, seed: int = 0) -> dict[str, np.ndarray]:
    return fly(config, seed=seed, duration_s=seconds)


# ------------------------------------------------------------------------------------------------
# Declarations: one lesson per preset, and everything else derived from it
# ------------------------------------------------------------------------------------------------

def test_every_preset_has_one_lesson_and_the_default_is_the_paper() -> None:
    assert sorted(lesson.preset for lesson in lessons.LESSONS.values()) == sorted(scenarios.NAMES)
    for name in scenarios.NAMES:
        assert lessons.for_preset(name).preset == name
    assert lessons.for_preset("no-such-preset") is None
    assert lessons.DEFAULT == "paper" and lessons.get("paper").preset == "paper"
    assert tuple(lessons.LESSONS) == lessons.NAMES


def test_unknown_lesson_names_the_choices_without_echoing() -> None:
    with pytest.raises(KeyError) as info:
        lessons.get("<script>")
    assert "paper" in str(info.value) and "<script>" not in str(info.value)


def test_scenario_texts_and_durations_are_the_lessons() -> None:
    for name in scenarios.NAMES:
        lesson = lessons.for_preset(name)
        assert scenarios.WATCH[name] == "\n".join(lesson.watch)
        assert scenarios.DESCRIPTIONS[name] == lesson.title
        assert scenarios.DEFAULT_DURATION_S[name] == lesson.duration_s


def test_every_lesson_has_lines_to_watch_steps_questions_and_claims() -> None:
    for lesson in lessons.LESSONS.values():
        assert 2 <= len(lesson.watch) <= 4 and all(line.strip() for line in lesson.watch)
        assert not any("\n" in line for line in lesson.watch)  # one line each in WATCH
        assert len(lesson.steps) >= 3 and "Run lesson" in lesson.steps[0]
        assert 2 <= len(lesson.questions) <= 3
        assert all(q.endswith("?") for q in lesson.questions)
        assert lesson.claims and lesson.duration_s > 0 and lesson.seed in lessons.SEEDS


def test_claims_are_well_formed_data() -> None:
    for lesson in lessons.LESSONS.values():
        for c in lesson.claims:
            metric = METRICS[c.metric]
            assert c.op in lessons.OPS
            assert c.unit == metric.unit_for(metric.check(c.args)), c.text
            assert math.isfinite(c.value)
            # The text quotes the threshold's unit and the spread the seeds give.
            assert c.text.endswith(f"({format_spread(*c.spread, c.digits, c.unit)}, seeds 0-9).")
            # The quoted spread lies on the holding side of the threshold.
            assert c.holds(c.spread[0]) and c.holds(c.spread[1]), c.text


def test_lesson_info_is_json_and_lists_every_declared_field() -> None:
    for name in lessons.NAMES:
        info = lessons.lesson_info(name)
        lesson = lessons.get(name)
        json.dumps(info, allow_nan=False)
        assert set(info) == {"name", "title", "preset", "seed", "duration_s", "watch", "claims",
                             "steps", "questions"}
        assert info["watch"] == list(lesson.watch)
        assert [c["text"] for c in info["claims"]] == [c.text for c in lesson.claims]
        assert set(info["claims"][0]) == {"text", "metric", "args", "op", "value", "unit"}


# ------------------------------------------------------------------------------------------------
# The claims hold on seeds 0-9, at the spread their texts quote
# ------------------------------------------------------------------------------------------------

@pytest.fixture(scope="module")
def evaluated() -> dict[str, list[list[dict]]]:
    """lessons.evaluate of every lesson's flight with each seed 0-9: [seed][claim]."""
    return {name: [lessons.evaluate(name, fly(name, seed=seed)) for seed in lessons.SEEDS]
            for name in lessons.NAMES}


@pytest.mark.parametrize("name", lessons.NAMES)
def test_every_claim_holds_on_seeds_0_to_9(evaluated, name: str) -> None:
    for seed, results in zip(lessons.SEEDS, evaluated[name], strict=True):
        failed = [(r["text"], r["measured"]) for r in results if not r["holds"]]
        assert not failed, (seed, failed)


@pytest.mark.parametrize("name", lessons.NAMES)
def test_the_quoted_spread_is_the_measured_one(evaluated, name: str) -> None:
    lesson = lessons.get(name)
    for i, c in enumerate(lesson.claims):
        values = [results[i]["measured"] for results in evaluated[name]]
        measured = format_spread(min(values), max(values), c.digits, c.unit)
        assert measured == format_spread(*c.spread, c.digits, c.unit), c.text


def test_evaluate_reports_each_claim_as_json() -> None:
    columns = fly("heavy-tether", duration_s=10.0)
    results = lessons.evaluate(lessons.get("heavy-tether"), columns)
    json.dumps(results, allow_nan=False)
    assert [r["text"] for r in results] == [c.text for c in lessons.get("heavy-tether").claims]
    for r, c in zip(results, lessons.get("heavy-tether").claims, strict=True):
        assert r["holds"] == c.holds(c.measure(columns))
        assert set(r) == {"text", "metric", "measured", "op", "value", "unit", "holds"}
    # Ten seconds in, the twin has not failed yet: its first fault is undefined, not a number.
    by_metric = {r["metric"]: r for r in results}
    assert by_metric["first_fault_t_s"]["measured"] is None
    assert by_metric["first_fault_t_s"]["holds"] is False


def test_the_claims_fail_when_the_behaviour_they_describe_breaks() -> None:
    # heavy-tether without adaptation: the flight is the fixed gain, and loses the loop.
    lesson = lessons.get("heavy-tether")
    fixed = _fly(apply_changes(scenarios.get("heavy-tether"), {"adaptive": False}), 80.0)
    broken = {r["text"] for r in lessons.evaluate(lesson, fixed) if not r["holds"]}
    assert lesson.claims[0].text in broken  # the adaptive roll RMS error
    assert lesson.claims[1].text in broken  # no attitude fault of the adaptive flight
    # model-structure with known-a on both flights: no arx4 bias to show.
    lesson = lessons.get("model-structure")
    known = _fly(apply_changes(scenarios.get("model-structure"), {"model_structure": "known-a"}),
                 lesson.duration_s)
    broken = {r["metric"] for r in lessons.evaluate(lesson, known) if not r["holds"]}
    assert {"b_sum_ratio", "a_sum", "M_rel_error", "rms_ratio"} <= broken
    # no-forgetting with forgetting: M no longer lags.
    lesson = lessons.get("no-forgetting")
    forgets = _fly(apply_changes(scenarios.get("no-forgetting"),
                                 {"estimator": "forgetting", "forgetting": 0.995}), 80.0)
    results = lessons.evaluate(lesson, forgets)
    assert not any(r["holds"] for r in results[:4])  # the four lag claims


def test_summarize_lesson_is_the_summary_plus_the_claims() -> None:
    lesson = lessons.get("paper")
    columns = fly(lesson, duration_s=20.0)
    config = dataclasses.replace(scenarios.get("paper"), twin=True)
    out = summarize_lesson(columns, config, lesson)
    assert out == {**summarize(columns, config), "claims": lessons.evaluate(lesson, columns)}
    assert summarize_lesson(columns, config, "paper") == out
    json.dumps(out, allow_nan=False)


# ------------------------------------------------------------------------------------------------
# Metrics on a lesson's own flight (the closed forms are in test_lesson_metrics.py)
# ------------------------------------------------------------------------------------------------


def test_metric_defaults_give_the_summarys_numbers() -> None:
    c = fly("no-forgetting", duration_s=20.0)
    s = summarize(c, scenarios.get("no-forgetting"))
    for ch in CHANNELS:
        assert METRICS["rms_error"](c, {"channel": ch}) == pytest.approx(s[ch]["rms_error"],
                                                                         rel=1e-12)
        assert METRICS["rms_error"](c, {"channel": ch, "flight": "twin"}) == pytest.approx(
            s["fixed"][ch]["rms_error"], rel=1e-12)
        assert METRICS["M_rel_error"](c, {"channel": ch}) == pytest.approx(
            100 * s[ch]["median_M_rel_error"], rel=1e-12)
    assert METRICS["final_mass_kg"](c, {}) == s["final_mass_kg"]
    assert METRICS["fault_frames"](c, {"bit": "saturation"}) == s["fault_counts"]["saturation"]


# ------------------------------------------------------------------------------------------------
# Behaviours a claim on one flight cannot state
# ------------------------------------------------------------------------------------------------

def test_excitation_dither_makes_yaw_and_altitude_m_follow() -> None:
    lesson = scenarios.get("excitation")
    assert lesson.dither.amp_rad > 0 and lesson.dither.alt_m > 0
    on = _fly(lesson, 80.0)
    off = _fly(apply_changes(lesson, {"dither_amp_rad": 0.0, "dither_alt_m": 0.0}), 80.0)
    for ch in ("yaw", "alt"):
        args = {"channel": ch, "t0_s": 10.0}
        with_dither, without = METRICS["M_rel_error"](on, args), METRICS["M_rel_error"](off, args)
        assert with_dither < 10.0 and with_dither < 0.5 * without, (ch, with_dither, without)
    # The dither is in the reference both flights track: identical for flight and twin.
    np.testing.assert_array_equal(on["yaw_ref"], on["twin_yaw_ref"])
    assert not np.array_equal(on["yaw_ref"], off["yaw_ref"])


def test_estimator_race_flies_two_estimators_on_the_same_disturbances() -> None:
    c = _fly(scenarios.get("estimator-race"), 80.0)
    np.testing.assert_array_equal(c["wind_x_mps"], c["twin_wind_x_mps"])
    np.testing.assert_allclose(c["roll_meas"] - c["roll"], c["twin_roll_meas"] - c["twin_roll"],
                               atol=1e-12)
    # Both adapt, differently: the two M traces are not the same.
    assert not np.allclose(c["M_roll"], c["twin_M_roll"])


def test_windy_climb_flies_both_flights_in_the_same_wind() -> None:
    c = _fly(scenarios.get("windy-climb"), 40.0)
    for axis in "xyz":
        np.testing.assert_array_equal(c[f"wind_{axis}_mps"], c[f"twin_wind_{axis}_mps"])
    assert np.std(c["wind_x_mps"]) > 0.1  # turbulence: the wind is not constant


def test_nonlinear_climb_m_follows_m_star_thanks_to_the_gate_and_the_dither() -> None:
    preset = scenarios.get("nonlinear-climb")
    hold = {"t0_s": 150.0}
    # The gate keeps most of the take-off's first second from the estimator; off, it does not.
    for spread_max, lo, hi in ((preset.estimator.rotor_spread_max, 0.5, 1.0), (10.0, 0.0, 0.1)):
        c = _fly(apply_changes(preset, {"rotor_spread_max": spread_max}), 2.0)
        first_second = (c["t_s"] > 0.0) & (c["t_s"] <= 1.0)
        assert lo <= np.mean(c["frozen_roll"][first_second]) <= hi, spread_max
    # Without the dither, the hold's pitch, yaw and altitude M drift a quarter to nearly half off
    # M* (the lesson's last step); with it they stay within the claims' 5-15 %.
    lesson = lessons.get("nonlinear-climb")
    undithered = apply_changes(preset, {"dither_amp_rad": 0.0, "dither_alt_m": 0.0})
    for seed in lessons.SEEDS:
        c = _fly(undithered, lesson.duration_s, seed=seed)
        for ch in ("pitch", "yaw", "alt"):
            error = METRICS["M_rel_error"](c, {"channel": ch, **hold})
            assert 25.0 < error < 50.0, (seed, ch, error)


def test_windy_cable_tension_and_roll_error_over_calm_air() -> None:
    # The windy-cable lesson's calm comparisons: the same flights with no wind at all, and a calm
    # hover (no roll and pitch references, so the quad does not swing round the anchor).
    lesson = lessons.get("windy-cable")
    windy = scenarios.get("windy-cable")
    calm = apply_changes(windy, {"wind_speed_mps": 0.0, "turbulence": "none"})
    hover = apply_changes(calm, {"roll_amp_rad": 0.0, "pitch_amp_rad": 0.0})
    hold = {"t0_s": 65.0}
    roll = {"channel": "roll"}
    for seed in lessons.SEEDS:
        # In a calm hover the cable is the paper's law: its tension at the quad is rho g h.
        hover_ratio = METRICS["tension_ratio"](_fly(hover, lesson.duration_s, seed=seed), hold)
        assert abs(hover_ratio - 1.0) < 0.03, (seed, hover_ratio)
        # Swinging through the references in calm air, it pulls about 10 % more (the last step).
        still = _fly(calm, lesson.duration_s, seed=seed)
        calm_ratio = METRICS["tension_ratio"](still, hold)
        assert 1.05 < calm_ratio < 1.15, (seed, calm_ratio)
        # The wind raises the tension and the roll error by at least 10 %.
        blown = _fly(windy, lesson.duration_s, seed=seed)
        assert METRICS["tension_ratio"](blown, hold) >= 1.1 * calm_ratio, seed
        assert METRICS["rms_error"](blown, roll) >= 1.1 * METRICS["rms_error"](still, roll), seed


def test_motor_lag_is_what_moves_the_fits() -> None:
    lesson = lessons.get("motor-lag")
    preset = scenarios.get("motor-lag")
    assert preset.quad.motor_tau_s > 0.0
    after = {"channel": "roll", "t0_s": 10.0}
    lagged = _fly(preset, lesson.duration_s)
    instant = _fly(apply_changes(preset, {"motor_tau_s": 0.0}), lesson.duration_s)
    # Instant motors: b1 carries a good part of known-a's gain again, and arx4's b-sum is back
    # near its model (the lesson's fourth step).
    assert METRICS["b1_share"](instant, after) > 0.3 > 0.1 > METRICS["b1_share"](lagged, after)
    twin_after = {**after, "flight": "twin"}
    assert METRICS["b_sum_ratio"](instant, twin_after) > 0.95
    assert METRICS["b_sum_ratio"](lagged, twin_after) < 0.9
    # A 50 ms lag loses both loops within 5 s (the last step).
    slow = _fly(apply_changes(preset, {"motor_tau_s": 0.05}), 10.0)
    for flight in ("flight", "twin"):
        assert METRICS["first_fault_t_s"](slow, {"bit": "attitude", "flight": flight}) < 5.0


def test_a_tether_too_heavy_for_the_motors_is_flown_and_the_ceiling_is_reported() -> None:
    config = apply_changes(scenarios.get("paper"), {"tether_density_kg_per_m": 5.0,
                                                    "omega_max_radps": 1300.0})
    sim = Simulation(config, seed=0)
    # 4 b omega_max^2 / g = 6.89 kg can be carried: 2 kg + 5 kg/m * h gives h = 0.98 m.
    ceiling = (4 * 9.6e-6 * 1300.0**2 / 9.81 - 2.0) / 5.0
    (notice,) = sim.notices()
    assert notice.startswith(f"cannot climb above h = {ceiling:.1f} m at omega_max = 1300 rad/s")
    rows = sim.run(round(300.0 / DT))
    c = {name: rows[:, i] for i, name in enumerate(sim.field_names)}
    assert np.isfinite(rows).all()
    late = c["t_s"] > 20.0
    # It climbs until thrust runs out, no further: with the rotors pinned the weight is a spring
    # about the ceiling, nothing damps it, and its bobbing neither grows nor drifts over 5 min.
    assert c["alt"].max() < 1.1 * ceiling
    assert abs(c["alt"][late].mean() / ceiling - 1.0) < 0.02
    first, last = c["alt"][late & (c["t_s"] <= 100.0)], c["alt"][c["t_s"] > 220.0]
    assert last.max() - ceiling < 1.2 * (first.max() - ceiling)
    assert (c["fault"][late].astype(int) & FAULT_SATURATION).mean() > 0.5
    assert c["frozen_alt"][late].mean() > 0.5  # identification stops on saturated data
    # With motors that can carry it, the same tether is no notice.
    assert Simulation(apply_changes(config, {"omega_max_radps": 4000.0})).notices() == []


def test_the_band_flag_and_fault_bit_say_when_the_band_sets_m() -> None:
    # The band spans the M* of the masses the winch's tether allows, m0 to m0 + rho l_max, widened
    # by M_band. Declare a 2 m tether (the linear plant's mass law does not read it) and a x1.05
    # band: past 2 m the mass leaves that range, M* falls below the band, and the band holds M on
    # its lower edge, M*(m_max) / 1.05 = M* sqrt(m / m_max) / 1.05 (roll's M* goes as 1/sqrt(m)).
    config = apply_changes(scenarios.get("paper"), {"M_band": 1.05, "tether_length_max_m": 2.0})
    c = _fly(config, 60.0)
    late = c["t_s"] > 40.0
    assert c["band_hit_roll"][late].all()
    m_max = config.quad.mass0_kg + config.tether.density_kg_per_m * 2.0
    edge = np.sqrt(c["mass_kg"][late] / m_max) / 1.05
    np.testing.assert_allclose(c["M_roll"][late] / c["M_ideal_roll"][late], edge, rtol=1e-9)
    assert (c["fault"][late].astype(int) & FAULT_BITS["band"]).all()
    # The fixed twin does not adapt: no band applies to it.
    assert not c["twin_band_hit_roll"].any()
    early = c["t_s"] < 1.0
    assert not c["band_hit_roll"][early].any()


def test_flown_on_past_the_lesson_the_paper_yaw_m_drifts_to_half_of_m_star() -> None:
    # What the paper lesson's text says happens after its 80 s: yaw's M drifts on, to about half
    # of M* by 300 s, and the band (on the M* of the masses the quad can carry) never binds.
    for seed in (0, 1):
        c = _fly(scenarios.get("paper"), 300.0, seed=seed)
        t = c["t_s"]
        ratio = c["M_yaw"] / c["M_ideal_yaw"]
        at_80_s = np.median(ratio[(t > 60.0) & (t <= 80.0)])
        at_300_s = np.median(ratio[t > 280.0])
        assert 0.4 < at_300_s < 0.6 and at_300_s < at_80_s - 0.1, (seed, at_80_s, at_300_s)
        assert METRICS["fault_frames"](c, {"bit": "band"}) == 0
        assert not (c["fault"][t > 1.0].astype(int) & FAULT_ATTITUDE).any()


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
