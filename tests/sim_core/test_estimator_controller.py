"""Plackett RLS against batch least squares; PID-A against its analytic closed loop."""

from __future__ import annotations

import numpy as np
import pytest
from reference_models import PIDA, Prefilter, step_channels

from sim_core import PIDAGains, PlackettRLS, closed_loop_polynomial


def _arx_data(n: int, rng: np.random.Generator, noise: float = 0.0):
    """A known stable ARX system y(k) = 1.5 y(k-1) - 0.7 y(k-2) + 0.5 u(k-1) + 0.3 u(k-2) + e."""
    theta_true = np.array([1.5, -0.7, 0.5, 0.3])
    u = rng.standard_normal(n)
    y = np.zeros(n)
    for k in range(2, n):
        y[k] = theta_true @ [y[k - 1], y[k - 2], u[k - 1], u[k - 2]] + noise * rng.standard_normal()
    X = np.column_stack([y[1:-1], y[:-2], u[1:-1], u[:-2]])
    return theta_true, X, y[2:]


def test_rls_with_forgetting_one_equals_batch_least_squares():
    rng = np.random.default_rng(0)
    _, X, Y = _arx_data(400, rng, noise=0.1)
    rls = PlackettRLS(4, p0=1e6)
    for x, y in zip(X, Y, strict=True):
        rls.update(x, y)
    theta_ls, *_ = np.linalg.lstsq(X, Y, rcond=None)
    assert np.allclose(rls.theta, theta_ls, rtol=1e-6, atol=1e-8)
    # Eq. 17: P is the inverse of the information matrix (plus the tiny prior).
    assert np.allclose(rls.P, np.linalg.inv(X.T @ X + np.eye(4) / 1e6), rtol=1e-6)


def test_rls_recovers_a_known_arx_system_from_noise_free_data():
    rng = np.random.default_rng(1)
    theta_true, X, Y = _arx_data(60, rng)
    rls = PlackettRLS(4)
    for x, y in zip(X, Y, strict=True):
        theta = rls.update(x, y)
    assert np.allclose(theta, theta_true, atol=1e-6)
    assert abs(rls.residual) < 1e-6


def test_rls_stays_safe_on_marginally_stable_closed_loop_like_data():
    """Nearly collinear regressors, forgetting < 1, no excitation: bounded, symmetric, finite."""
    rls = PlackettRLS(4, forgetting=0.95, p0=1e6)
    for k in range(20000):
        y = 1.0 + 1e-9 * k
        rls.update(np.array([y, y, 0.5, 0.5]), y)
        assert np.all(np.isfinite(rls.P))
    assert np.allclose(rls.P, rls.P.T)
    assert np.trace(rls.P) <= rls.trace_max * (1 + 1e-12)
    assert np.all(np.linalg.eigvalsh(rls.P) > -1e-6 * np.trace(rls.P))


def test_rls_rejects_non_finite_updates_and_freezes_on_request():
    rls = PlackettRLS(4)
    before = rls.theta.copy()
    rls.update(np.array([1.0, np.nan, 0.0, 0.0]), 1.0)
    assert np.array_equal(rls.theta, before) and rls.n_rejected == 1
    rls.update(np.array([1.0, 2.0, 3.0, 4.0]), 5.0, frozen=True)
    assert np.array_equal(rls.theta, before) and rls.n_frozen == 1
    with pytest.raises(ValueError, match="forgetting"):
        PlackettRLS(4, forgetting=1.5)


def test_prefilter_is_a_unit_gain_lowpass():
    f = Prefilter(10.0, 0.02, (1,))
    out = [f(np.array([1.0]))[0] for _ in range(10)]
    assert out == pytest.approx([1.0] * 10)  # started in steady state at the first sample
    f = Prefilter(10.0, 0.02, (1,))
    t = np.arange(5000) * 0.02
    fast = np.array([f(np.array([v]))[0] for v in np.sin(60.0 * t)])
    # Second-order Butterworth at 10 rad/s: |H(60j)| = 1/sqrt(1 + 6^4) ~ 0.028 (pre-warped).
    assert np.max(np.abs(fast[1000:])) < 0.05


def test_pida_closed_loop_on_double_integrator_has_the_analytic_poles():
    poles = np.sort_complex(np.roots(closed_loop_polynomial(PIDAGains())))
    assert np.allclose(poles, [-5.87 - 5.62j, -5.87 + 5.62j, -0.76], atol=0.01)


def test_discrete_pida_loop_decays_at_the_slow_analytic_pole():
    """The real controller on the exact ZOH of 1/s^2: after a disturbance, the error's envelope
    decays like exp(-0.76 t), the slow pole of 1.2 s^3 + 15 s^2 + 90 s + 60."""
    T = 0.02
    ctrl = PIDA(PIDAGains(deriv_filter_radps=150.0, deriv_filter_zeta=0.9), T, n=1)
    y, ydot = np.array([1.0]), np.array([0.0])
    hist = []
    for _ in range(600):
        e = -y
        u = ctrl.update(e, np.array([False]))
        y, ydot = step_channels(y, ydot, u, T)
        hist.append(y[0])
    t = np.arange(1, 601) * T
    late = (t > 4.0) & (t < 10.0)
    slope = np.polyfit(t[late], np.log(np.abs(np.asarray(hist)[late])), 1)[0]
    slow = np.roots(closed_loop_polynomial(PIDAGains())).real.max()
    assert slope == pytest.approx(slow, rel=0.05)
