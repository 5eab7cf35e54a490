"""The lessons' metrics (sim_core.lessons.METRICS): closed-form answers on synthetic columns,
their windows and units, and their argument checks. Fast, with no flight: the lessons' own
flights are in test_lessons.py."""

from __future__ import annotations

import math

import numpy as np
import pytest
from quiet_columns import quiet_columns

from sim_core import lessons
from sim_core.lessons import METRICS
from sim_core.params import CHANNELS
from sim_core.telemetry import CHANNEL_UNITS, FAULT_BITS


def _columns(n: int = 1000) -> dict[str, np.ndarray]:
    """A quiet flight and twin: t_s = 0.02 ... 20 s, M on M*, b1 = b2 = b1_model = 1e-3."""
    return quiet_columns(twin=True, n=n, b_model=1e-3)


def test_windows_are_t0_exclusive_and_t1_inclusive() -> None:
    c = _columns()
    t = c["t_s"]
    c["roll"] = np.where(t <= 10.0, 3.0, 4.0)  # error 3 up to 10 s, 4 after
    assert METRICS["rms_error"](c, {"channel": "roll", "t1_s": 10.0}) == pytest.approx(3.0)
    assert METRICS["rms_error"](c, {"channel": "roll", "t0_s": 10.0}) == pytest.approx(4.0)
    # By default rms_error leaves out the transient (t <= 5 s), as the summary does.
    c["roll"] = np.where(t <= 5.0, 100.0, 2.0)
    assert METRICS["rms_error"](c, {"channel": "roll"}) == pytest.approx(2.0)
    # A window with no frames is undefined.
    assert math.isnan(METRICS["rms_error"](c, {"channel": "roll", "t0_s": 30.0}))


def test_gain_error_metrics_in_per_cent() -> None:
    c = _columns(5)
    c["M_ideal_alt"] = np.array([2.0, 4.0, 1.0, 0.5, 10.0])
    c["M_alt"] = c["M_ideal_alt"] * (1 + np.array([0.1, -0.3, 0.2, 0.05, -0.4]))
    assert METRICS["M_rel_error"](c, {"channel": "alt"}) == pytest.approx(20.0)
    assert METRICS["M_rel_error_max"](c, {"channel": "alt"}) == pytest.approx(40.0)
    # t_s = 0.04 and 0.06: errors 30 % and 20 %.
    assert METRICS["M_rel_error"](c, {"channel": "alt", "t0_s": 0.03, "t1_s": 0.06}) == \
        pytest.approx(25.0)
    assert METRICS["M_rel_error"](c, {"channel": "alt", "flight": "twin"}) == 0.0


def test_identification_metrics() -> None:
    c = _columns(4)
    c["b1_pitch"] = np.array([1.0, 1.2, 1.4, 2.0]) * 1e-3
    c["b2_pitch"] = np.array([1.0, 1.2, 1.0, 2.0]) * 1e-3
    # (b1 + b2) / (2 b1_model) = 1.0, 1.2, 1.2, 2.0: median 1.2.
    assert METRICS["b_sum_ratio"](c, {"channel": "pitch"}) == pytest.approx(1.2)
    c["a1_pitch"] = np.array([-2.0, -2.001, -2.002, -2.0])
    assert METRICS["a_sum"](c, {"channel": "pitch"}) == pytest.approx(-0.0005)
    assert METRICS["a_sum"](c, {"channel": "roll"}) == 0.0


def test_b1_share_is_b1_over_the_b_sum() -> None:
    c = _columns(4)
    c["b1_roll"] = np.array([1.0, 0.0, -1.0, 3.0]) * 1e-3
    c["b2_roll"] = np.array([1.0, 2.0, 3.0, 1.0]) * 1e-3
    # b1 / (b1 + b2) = 0.5, 0, -0.5, 0.75: median 0.25.
    assert METRICS["b1_share"](c, {"channel": "roll"}) == pytest.approx(0.25)
    assert METRICS["b1_share"](c, {"channel": "pitch"}) == pytest.approx(0.5)  # b1 = b2
    assert METRICS["b1_share"](c, {"channel": "roll", "t0_s": 0.07}) == pytest.approx(0.75)


def test_tension_ratio_is_the_mean_tension_over_rho_g_h() -> None:
    c = _columns(4)
    g = lessons.QuadParams().g_mps2
    c["tether_density_kg_per_m"] = np.full(4, 0.2)
    c["z_m"] = np.array([5.0, 10.0, 10.0, 10.0])
    c["tether_force_N"] = 0.2 * g * np.array([5.0, 11.0, 13.0, 12.0])
    # The means: 0.2 g 10.25 m against 0.2 g 8.75 m.
    assert METRICS["tension_ratio"](c, {}) == pytest.approx(10.25 / 8.75)
    assert METRICS["tension_ratio"](c, {"t0_s": 0.03}) == pytest.approx(1.2)
    c["tether_force_N"][3] = np.nan  # a lost flight's frame
    assert math.isnan(METRICS["tension_ratio"](c, {}))
    c["z_m"][:] = 0.0  # on the ground: no weight to compare with
    assert math.isnan(METRICS["tension_ratio"](c, {"t1_s": 0.06}))


def test_downwind_m_is_the_distance_from_take_off_along_the_mean_wind() -> None:
    c = _columns(3)
    c["wind_x_mps"], c["wind_y_mps"] = np.full(3, 3.0), np.full(3, 4.0)  # toward (0.6, 0.8)
    c["x_m"] = np.array([1.0, 1.0 + 6.0 - 8.0, 1.0 + 3.0])  # 10 m downwind, 10 m across, ...
    c["y_m"] = np.array([2.0, 2.0 + 8.0 + 6.0, 2.0 + 4.0])  # ... then 5 m downwind
    assert METRICS["downwind_m"](c, {"t0_s": 0.02}) == pytest.approx(7.5)
    assert METRICS["downwind_m"](c, {"t0_s": 0.04}) == pytest.approx(5.0)
    c["wind_y_mps"] = np.array([4.0, 4.0, -4.0])  # in the last frame toward (0.6, -0.8)
    assert METRICS["downwind_m"](c, {"t0_s": 0.04}) == pytest.approx((3.0 * 3.0 - 4.0 * 4.0) / 5.0)
    c["wind_x_mps"] = c["wind_y_mps"] = np.zeros(3)  # calm: no direction
    assert math.isnan(METRICS["downwind_m"](c, {}))


def test_fault_and_band_metrics() -> None:
    c = _columns(10)
    c["twin_fault"][[3, 4, 8]] = FAULT_BITS["attitude"] | FAULT_BITS["saturation"]
    c["twin_fault"][5] = FAULT_BITS["saturation"]
    c["twin_fault"][6] = np.nan  # a corrupt flag counts as no fault
    twin = {"flight": "twin"}
    assert METRICS["fault_frames"](c, {"bit": "attitude", **twin}) == 3
    assert METRICS["fault_frames"](c, {"bit": "saturation", **twin}) == 4
    assert METRICS["fault_frames"](c, {"bit": "attitude"}) == 0
    assert METRICS["first_fault_t_s"](c, {"bit": "attitude", **twin}) == pytest.approx(0.08)
    assert METRICS["first_fault_t_s"](c, {"bit": "attitude", "t0_s": 0.1, **twin}) == \
        pytest.approx(0.18)
    assert math.isnan(METRICS["first_fault_t_s"](c, {"bit": "band"}))
    c["band_hit_yaw"][:4] = 1.0
    assert METRICS["band_share"](c, {"channel": "yaw"}) == pytest.approx(40.0)
    assert METRICS["band_share"](c, {"channel": "yaw", "t0_s": 0.08}) == 0.0


def test_rms_ratio_is_the_twins_error_over_the_flights() -> None:
    c = _columns()
    c["yaw"] = c["yaw_ref"] + 0.1
    c["twin_yaw"] = c["twin_yaw_ref"] - 0.3
    assert METRICS["rms_ratio"](c, {"channel": "yaw"}) == pytest.approx(3.0)
    assert math.isnan(METRICS["rms_ratio"](c, {"channel": "roll"}))  # 0 / 0


def test_metric_units() -> None:
    for ch in CHANNELS:
        assert METRICS["rms_error"].unit_for({"channel": ch}) == CHANNEL_UNITS[ch]
    assert METRICS["M_rel_error"].unit == "%" and METRICS["fault_frames"].unit == "frames"


BAD_ARGS = {
    "unknown argument": {"colour": "red"},
    "channel must be one of": {"channel": "<b>"},
    "flight must be one of": {"flight": "<b>"},
    "bit must be one of": {"bit": "<b>"},
    "t0_s must be a finite number": {"t0_s": "<b>"},
    "t1_s must be a finite number": {"t1_s": math.inf},
    "t0_s must be before t1_s": {"t0_s": 10.0, "t1_s": 5.0},
}


@pytest.mark.parametrize("name", list(METRICS))
def test_every_metric_rejects_bad_arguments_naming_them(name: str) -> None:
    metric = METRICS[name]
    good = {"channel": "roll", "bit": "band"}
    good = {k: v for k, v in good.items() if k in metric.required}
    c = _columns(10)
    metric(c, good)  # accepted
    for reason, bad in BAD_ARGS.items():
        key = next(iter(bad))
        if reason != "unknown argument" and key not in (*metric.required, *metric.optional):
            continue
        if reason == "t0_s must be before t1_s" and "t1_s" not in metric.optional:
            continue
        with pytest.raises(ValueError) as info:
            metric(c, {**good, **bad})
        message = str(info.value)
        assert message.startswith(f"{name}: ") and reason in message, message
        assert "<b>" not in message and "colour" not in message and "red" not in message
    for key in metric.required:
        with pytest.raises(ValueError, match=f"^{name}: missing argument {key}$"):
            metric(c, {k: v for k, v in good.items() if k != key})
    with pytest.raises(ValueError, match=f"^{name}: args must be a mapping$"):
        metric(c, ["roll"])
