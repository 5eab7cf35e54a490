"""PID-A against closed forms: the derivative filter is the exact Tustin image of its continuous
filter (so on a ramp its derivative converges to the slope and is not a sample late), the integral
is the clamped running sum that holds exactly where asked (anti-windup), the output is eq. 23, and
the adaptive gain is M = (T^2/2) / b_hat inside its band and slew limit. A fresh or reset
controller has no derivative and no integral."""

from __future__ import annotations

import math
from dataclasses import replace

import numpy as np
import pytest
from reference_models import PIDA
from scipy import signal

from sim_core.controller import adaptive_M, closed_loop_polynomial, derivative_filter
from sim_core.layout import FLIGHT_PARAMS
from sim_core.params import PIDAGains

T = 0.02


def _gains(**kwargs: float) -> PIDAGains:
    return replace(PIDAGains(), **kwargs)


def _tustin_responses(errors: np.ndarray, w: float, zeta: float, T_s: float
                      ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Filtered error ef, its derivative and its second derivative, from the continuous filters
    ef = w^2 / (s^2 + 2 zeta w s + w^2) e and ef' = s ef, discretised by the bilinear transform
    and started at rest on the first error (as if the error had always been that value); the
    second derivative is the filter's own ODE, ef'' = w^2 (e - ef) - 2 zeta w ef'."""
    den = [1.0, 2.0 * zeta * w, w * w]
    out = []
    for num in ([w * w], [w * w, 0.0]):
        bz, az = signal.bilinear(num, den, fs=1.0 / T_s)
        zi = signal.lfilter_zi(bz, az) * errors[0]
        out.append(signal.lfilter(bz, az, errors, zi=zi)[0])
    ef, ed = out
    return ef, ed, w * w * (errors - ef) - 2.0 * zeta * w * ed


def _run(ctrl: PIDA, errors: np.ndarray, hold: np.ndarray | None = None) -> dict[str, np.ndarray]:
    n = errors.shape[1]
    hold = np.zeros_like(errors, dtype=bool) if hold is None else hold
    rows: dict[str, list[np.ndarray]] = {"out": [], "edot": [], "eddot": [], "integral": []}
    for e, h in zip(errors, hold, strict=True):
        rows["out"].append(ctrl.update(e, h))
        rows["edot"].append(ctrl.edot)
        rows["eddot"].append(ctrl.eddot)
        rows["integral"].append(ctrl.integral)
        assert ctrl.edot.shape == ctrl.eddot.shape == ctrl.integral.shape == (n,)
    return {k: np.array(v) for k, v in rows.items()}


# -- derivative filter ----------------------------------------------------------------------------
@pytest.mark.parametrize(("w", "zeta"), [(40.0, 0.8), (12.0, 0.5), (90.0, 1.3)])
def test_filtered_derivatives_are_the_tustin_filter_of_the_error(w: float, zeta: float) -> None:
    rng = np.random.default_rng(3)
    n = 300
    errors = np.column_stack([
        0.3 + np.cumsum(rng.normal(size=n)) * 0.05,  # a random walk
        np.sin(np.arange(n) * T * 3.0) + 1.0,  # a sinusoid that does not start at zero
        np.where(np.arange(n) >= 40, 2.0, -0.5),  # a step
        rng.normal(size=n),  # white noise
    ])
    ctrl = PIDA(_gains(deriv_filter_radps=w, deriv_filter_zeta=zeta), T)
    got = _run(ctrl, errors)
    for c in range(4):
        _ef, ed, edd = _tustin_responses(errors[:, c], w, zeta, T)
        scale = 1.0 + np.max(np.abs(ed))
        np.testing.assert_allclose(got["edot"][:, c], ed, rtol=1e-9, atol=1e-10 * scale)
        np.testing.assert_allclose(got["eddot"][:, c], edd, rtol=1e-8, atol=1e-8 * scale * w)


@pytest.mark.parametrize("slope", [0.5, -2.0])
def test_derivative_of_a_ramp_converges_to_the_slope_without_delay(slope: float) -> None:
    """On e = e0 + s t the filter's derivative settles on s and its second derivative on 0; a
    derivative read one sample late would leave ef'' at w^2 s T / 2 instead."""
    w, zeta = 40.0, 0.8
    ctrl = PIDA(_gains(deriv_filter_radps=w, deriv_filter_zeta=zeta), T, n=1)
    t = np.arange(600) * T
    got = _run(ctrl, (1.0 + slope * t)[:, None])
    assert got["edot"][-1, 0] == pytest.approx(slope, rel=1e-9)
    assert abs(got["eddot"][-1, 0]) < 1e-6 * abs(slope) * w * w * T
    # At rest on the first error: no kick from a non-zero start.
    assert got["edot"][0, 0] == pytest.approx(0.0, abs=1e-12)
    assert got["eddot"][0, 0] == pytest.approx(0.0, abs=1e-9)


def test_derivative_filter_matrices_are_the_trapezoidal_rule() -> None:
    """s(k) - s(k-1) = T/2 (A (s(k) + s(k-1)) + B (e(k) + e(k-1))), solved for s(k)."""
    w, zeta = 40.0, 0.8
    F, G = derivative_filter(w, zeta, T)
    A = np.array([[0.0, 1.0], [-w * w, -2 * zeta * w]])
    B = np.array([0.0, w * w])
    left = np.eye(2) - A * T / 2
    np.testing.assert_allclose(left @ F, np.eye(2) + A * T / 2, rtol=1e-12, atol=1e-12)
    np.testing.assert_allclose(left @ G, B * T / 2, rtol=1e-12, atol=1e-12)
    # and scipy's bilinear state-space form has the same transition matrix.
    Fd, *_ = signal.cont2discrete((A, B[:, None], np.eye(2), np.zeros((2, 1))), T,
                                  method="bilinear")
    np.testing.assert_allclose(F, Fd, rtol=1e-12, atol=1e-14)


# -- integral and anti-windup ---------------------------------------------------------------------
def test_integral_is_the_clamped_sum_and_holds_exactly_where_asked() -> None:
    rng = np.random.default_rng(8)
    n, lim = 400, 0.7
    errors = rng.normal(size=(n, 4)) + np.array([3.0, -3.0, 0.0, 0.5])
    hold = rng.random(size=(n, 4)) < 0.3
    hold[:, 2] = True  # one channel held throughout
    ctrl = PIDA(_gains(integral_limit=lim), T)
    got = _run(ctrl, errors, hold)
    integral = np.zeros(4)
    for k in range(n):
        integral = np.where(hold[k], integral, integral + T * errors[k])
        integral = np.clip(integral, -lim, lim)
        np.testing.assert_allclose(got["integral"][k], integral, rtol=1e-12, atol=1e-15)
    # The forced saturation drove channels 0 and 1 into the clamp, in opposite directions.
    assert got["integral"][:, 0].max() == pytest.approx(lim)
    assert got["integral"][:, 1].min() == pytest.approx(-lim)
    assert np.all(got["integral"][:, 2] == 0.0)


def test_a_held_integral_is_released_from_where_it_stopped() -> None:
    """Saturate for a while (integration held), then release: the integral resumes from the value
    it had when saturation began, it does not jump to what the unheld sum would have reached."""
    ctrl = PIDA(_gains(integral_limit=100.0), T, n=1)
    e = np.array([2.0])
    for _ in range(10):
        ctrl.update(e, np.array([False]))
    before = ctrl.integral[0]
    assert before == pytest.approx(10 * T * 2.0)
    for _ in range(200):
        ctrl.update(e, np.array([True]))
    assert ctrl.integral[0] == before
    ctrl.update(e, np.array([False]))
    assert ctrl.integral[0] == pytest.approx(before + T * 2.0)


def test_output_is_eq_23() -> None:
    rng = np.random.default_rng(4)
    g = _gains(Kp=7.0, Ki=3.0, Kd=2.0, Ka=0.4, integral_limit=0.05)
    errors = rng.normal(size=(120, 4))
    hold = rng.random(size=(120, 4)) < 0.2
    got = _run(PIDA(g, T), errors, hold)
    want = (g.Kp * errors + g.Ki * got["integral"] + g.Kd * got["edot"] + g.Ka * got["eddot"])
    np.testing.assert_allclose(got["out"], want, rtol=1e-12, atol=1e-12)
    # Each term on its own.
    for name in ("Kp", "Ki", "Kd", "Ka"):
        only = _gains(**{k: (getattr(g, k) if k == name else 0.0)
                         for k in ("Kp", "Ki", "Kd", "Ka")}, integral_limit=0.05)
        part = _run(PIDA(only, T), errors, hold)
        term = {"Kp": errors, "Ki": got["integral"], "Kd": got["edot"], "Ka": got["eddot"]}[name]
        np.testing.assert_allclose(part["out"], getattr(g, name) * term, rtol=1e-12, atol=1e-12)


def test_constant_error_after_the_start_is_proportional_plus_integral() -> None:
    g = PIDAGains()
    ctrl = PIDA(g, T)
    e = np.array([0.3, -0.2, 0.1, 1.0])
    for k in range(1, 50):
        out = ctrl.update(e, np.zeros(4, dtype=bool))
        integral = np.clip(k * T * e, -g.integral_limit, g.integral_limit)
        np.testing.assert_allclose(out, g.Kp * e + g.Ki * integral, rtol=1e-12, atol=1e-12)


def test_a_fresh_or_reset_pida_has_zero_derivatives_and_integral() -> None:
    ctrl = PIDA(PIDAGains(), T)
    for arr in (ctrl.edot, ctrl.eddot, ctrl.integral):
        assert arr.tolist() == [0.0] * 4
    ctrl.update(np.ones(4), np.zeros(4, dtype=bool))
    ctrl.reset()
    for arr in (ctrl.edot, ctrl.eddot, ctrl.integral):
        assert arr.tolist() == [0.0] * 4


def test_reset_returns_to_the_fresh_state_and_configure_is_bumpless() -> None:
    rng = np.random.default_rng(9)
    errors = rng.normal(size=(60, 4))
    fresh = _run(PIDA(PIDAGains(), T), errors)
    ctrl = PIDA(PIDAGains(), T)
    _run(ctrl, rng.normal(size=(30, 4)) * 5)
    ctrl.reset()
    again = _run(ctrl, errors)
    for key in fresh:
        np.testing.assert_array_equal(again[key], fresh[key])
    # New gains keep the states: the integral carries on from where it was.
    ctrl = PIDA(PIDAGains(), T)
    _run(ctrl, errors[:30])
    before = ctrl.integral.copy()
    ctrl.configure(_gains(Kp=1.0, deriv_filter_radps=20.0))
    np.testing.assert_array_equal(ctrl.integral, before)
    ctrl.update(errors[30], np.zeros(4, dtype=bool))
    np.testing.assert_allclose(ctrl.integral, np.clip(before + T * errors[30], -5, 5), rtol=1e-12)
    assert ctrl.gains.Kp == 1.0


def test_closed_loop_polynomial_is_1_plus_c_over_s2() -> None:
    g = _gains(Kp=5.0, Ki=2.0, Kd=3.0, Ka=0.5)
    poly = closed_loop_polynomial(g)
    for s in (0.3 + 0.1j, -1.2 + 2.0j, 4.0):
        c = g.Kp + g.Ki / s + g.Kd * s + g.Ka * s * s
        assert np.polyval(poly, s) == pytest.approx(s**3 * (1 + c / s**2), rel=1e-12)


# -- adaptive gain --------------------------------------------------------------------------------
def adaptive_gain(b_hat: np.ndarray, M_prev: np.ndarray, M_nom: np.ndarray, band: float,
                  T_s: float, slew_per_s: float = np.inf) -> np.ndarray:
    """The engine's compiled adaptive gain (controller.adaptive_M), channel by channel, with the
    band [M_nom / band, M_nom band]."""
    return _adaptive_M(b_hat, M_prev, M_nom / band, M_nom * band, T_s, slew_per_s)[0]


def _adaptive_M(b_hat: np.ndarray, M_prev: np.ndarray, lo: np.ndarray, hi: np.ndarray,
                T_s: float, slew_per_s: float = np.inf) -> tuple[np.ndarray, list[bool]]:
    out, hits = [], []
    for c, (b, m) in enumerate(zip(np.atleast_1d(b_hat), np.atleast_1d(M_prev), strict=True)):
        M_min, M_max = np.zeros(4), np.zeros(4)
        M_min[c % 4], M_max[c % 4] = np.atleast_1d(lo)[c], np.atleast_1d(hi)[c]
        fp = FLIGHT_PARAMS.pack({"T_s": T_s, "M_slew_per_s": slew_per_s, "M_min": M_min,
                                 "M_max": M_max})
        M, hit = adaptive_M(float(b), float(m), c % 4, fp)
        out.append(M)
        hits.append(hit)
    return np.array(out), hits


def test_the_band_flag_is_raised_exactly_when_the_band_sets_M() -> None:
    lo, hi = np.full(3, 1.0), np.full(3, 4.0)
    b = (T * T / 2) / np.array([2.0, 9.0, 0.2])  # inside, above, below
    M, hits = _adaptive_M(b, np.full(3, 2.0), lo, hi, T)
    np.testing.assert_allclose(M, [2.0, 4.0, 1.0], rtol=1e-14)
    assert hits == [False, True, True]


def test_adaptive_gain_is_half_t_squared_over_b_inside_band() -> None:
    M_nom = np.array([2.0, 3.0, 0.5, 100.0])
    b = (T * T / 2) / (M_nom * np.array([1.3, 0.6, 1.9, 0.55]))
    M = adaptive_gain(b, M_nom.copy(), M_nom, 2.0, T)
    np.testing.assert_allclose(M, (T * T / 2) / b, rtol=1e-14)


def test_adaptive_gain_band_edges_are_inclusive_and_clamp() -> None:
    M_nom = np.array([2.0, 2.0, 2.0, 2.0])
    band = 2.0
    target = np.array([M_nom[0] * band, M_nom[0] / band, 10.0, 0.01])
    b = (T * T / 2) / target
    M = adaptive_gain(b, M_nom.copy(), M_nom, band, T)
    np.testing.assert_allclose(M, [4.0, 1.0, 4.0, 1.0], rtol=1e-14)


def test_adaptive_gain_keeps_the_previous_value_on_bad_estimates() -> None:
    M_nom = np.full(4, 2.0)
    M_prev = np.array([2.5, 1.5, 3.0, 2.2])
    b = np.array([0.0, -1e-4, np.nan, 1e-320])  # 1e-320: M overflows to inf
    M = adaptive_gain(b, M_prev, M_nom, 2.0, T)
    assert M.tolist() == M_prev.tolist()


@pytest.mark.parametrize("slew", [0.5, 2.0])
def test_adaptive_gain_slew_limit_is_a_fraction_of_itself_per_second(slew: float) -> None:
    M_nom = np.full(2, 2.0)
    M_prev = np.array([2.0, 2.0])
    b = (T * T / 2) / np.array([3.9, 1.05])  # far above and below the previous value
    M = adaptive_gain(b, M_prev, M_nom, 2.0, T, slew)
    step = slew * T * 2.0
    np.testing.assert_allclose(M, [2.0 + step, 2.0 - step], rtol=1e-14)
    # Small changes pass unlimited.
    b_small = (T * T / 2) / np.array([2.0 + step / 2, 2.0 - step / 2])
    M = adaptive_gain(b_small, M_prev, M_nom, 2.0, T, slew)
    np.testing.assert_allclose(M, [2.0 + step / 2, 2.0 - step / 2], rtol=1e-12)


def test_adaptive_gain_has_no_slew_limit_by_default() -> None:
    M = adaptive_gain(np.array([(T * T / 2) / 3.9]), np.array([2.0]), np.array([2.0]), 2.0, T)
    assert M[0] == pytest.approx(3.9, rel=1e-14)
    assert math.isfinite(M[0])
