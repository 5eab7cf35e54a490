"""The estimator family against closed forms and known equivalences, and its numerics for ever.

Each estimator is a pure function over arrays with a leading axis; the tests drive them with a
leading axis of several channels and check each channel against the textbook result.
"""

from __future__ import annotations

import math

import numpy as np
import pytest

from sim_core import PlackettRLS
from sim_core.estimator import (
    bound_trace,
    efra_steady_p,
    efra_step,
    kalman_step,
    nlms_step,
    rls_step,
    rls_update,
    window_buffer,
    window_step,
)

THETA_TRUE = np.array([1.5, -0.7, 0.5, 0.3])  # y(k) = 1.5 y(k-1) - 0.7 y(k-2) + 0.5 u + 0.3 u


def _arx(n: int, rng: np.random.Generator, theta: np.ndarray = THETA_TRUE, noise: float = 0.0,
         jump_at: int | None = None) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Regressors, outputs and the true theta per sample of a stable ARX system driven by noise."""
    u = rng.standard_normal(n)
    y = np.zeros(n)
    truth = np.tile(theta, (n, 1))
    if jump_at is not None:
        truth[jump_at:, 2:] *= 2.0  # the b-parameters double, like a doubled mass
    for k in range(2, n):
        y[k] = truth[k] @ [y[k - 1], y[k - 2], u[k - 1], u[k - 2]] + noise * rng.standard_normal()
    X = np.column_stack([y[1:-1], y[:-2], u[1:-1], u[:-2]])
    return X, y[2:], truth[2:]


def _closed_loop(n: int, rng: np.random.Generator, noise: float = 0.01,
                 jump_at: int | None = None) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """A double integrator (a1 = -2, a2 = 1) under PD feedback to a square wave.

    The noise is the ARX model's own white equation error, so least squares is unbiased. The
    regressors are nearly collinear (y(k-1) ~ y(k-2), u(k-1) ~ u(k-2)): the data that made the
    expanded Joseph form lose definiteness.
    """
    b = np.full(n, 0.05)
    if jump_at is not None:
        b[jump_at:] = 0.1
    y = np.zeros(n)
    u = np.zeros(n)
    ym = np.zeros(n)
    for k in range(2, n):
        y[k] = 2 * y[k - 1] - y[k - 2] + b[k] * (u[k - 1] + u[k - 2]) + noise * rng.standard_normal()
        ym[k] = y[k]
        ref = 1.0 if (k // 200) % 2 else -1.0
        u[k] = 1.0 * (ref - ym[k]) - 5.0 * (ym[k] - ym[k - 1])  # stable for both b
    X = np.column_stack([ym[1:-1], ym[:-2], u[1:-1], u[:-2]])
    truth = np.column_stack([np.full(n, 2.0), np.full(n, -1.0), b, b])[2:]
    return X, ym[2:], truth


def _family_step(method: str, theta: np.ndarray, P: np.ndarray, X: np.ndarray, y: np.ndarray,
                 buf, *, lam: float, trace_max: float, delta: float, p0: float):
    """One update of ``method`` with the engine's bounds (bound_trace after RLS and Kalman)."""
    args = (theta, P, X, y, np.ones(len(y), dtype=bool))
    floor = trace_max * 1e-14
    if method in ("rls", "forgetting"):
        out = rls_step(*args, forgetting=1.0 if method == "rls" else lam)
        out = out._replace(P=bound_trace(out.P, trace_max, floor))
    elif method == "efra":
        out = efra_step(*args, forgetting=lam, alpha=0.5, beta=1e-6, delta=delta)
    elif method == "kalman":
        out = kalman_step(*args, Q=np.full(theta.shape[1], 1e-8), R=np.full(len(y), 1e-4))
        out = out._replace(P=bound_trace(out.P, trace_max, floor))
    elif method == "window":
        out, buf = window_step(*args, buf, np.zeros_like(theta), p0)
    else:
        out = nlms_step(*args, mu=0.5)
    return out, buf


def _run(step, X: np.ndarray, Y: np.ndarray, theta0: np.ndarray, P0: np.ndarray, **kw):
    """Feed one channel's samples through a batch step function with a leading axis of 1."""
    theta, P = theta0[None].copy(), P0[None].copy()
    active = np.array([True])
    for x, y in zip(X, Y, strict=True):
        out = step(theta, P, x[None], np.array([y]), active, **kw)
        theta, P = out.theta, out.P
    return theta[0], P[0]


def test_rls_with_lambda_one_and_large_p0_equals_batch_least_squares_on_every_channel() -> None:
    rng = np.random.default_rng(0)
    channels = [_arx(400, rng, noise=0.1) for _ in range(3)]
    theta = np.zeros((3, 4))
    P = np.stack([1e8 * np.eye(4)] * 3)
    for k in range(399 - 1):
        X = np.stack([c[0][k] for c in channels])
        y = np.array([c[1][k] for c in channels])
        out = rls_step(theta, P, X, y, np.ones(3, dtype=bool))
        theta, P = out.theta, out.P
    for c, (X, Y, _) in enumerate(channels):
        X, Y = X[:398], Y[:398]
        ls, *_ = np.linalg.lstsq(X, Y, rcond=None)
        np.testing.assert_allclose(theta[c], ls, rtol=1e-6, atol=1e-8)
        np.testing.assert_allclose(P[c], np.linalg.inv(X.T @ X + np.eye(4) / 1e8), rtol=1e-6)


def test_kalman_with_zero_q_and_unit_r_is_rls() -> None:
    rng = np.random.default_rng(1)
    X, Y, _ = _arx(500, rng, noise=0.05)
    th_rls, P_rls = _run(rls_step, X, Y, np.zeros(4), 1e4 * np.eye(4))
    th_kf, P_kf = _run(kalman_step, X, Y, np.zeros(4), 1e4 * np.eye(4), Q=np.zeros(4),
                       R=np.ones(1))
    np.testing.assert_allclose(th_kf, th_rls, rtol=1e-10, atol=1e-12)
    np.testing.assert_allclose(P_kf, P_rls, rtol=1e-8, atol=1e-14)


def test_kalman_q_is_the_random_walk_it_models() -> None:
    """Without data (X = 0) the Kalman P grows by exactly Q per step: the random-walk model."""
    Q = np.array([1e-3, 2e-3, 3e-3, 4e-3])
    out = kalman_step(np.zeros((1, 4)), np.eye(4)[None], np.zeros((1, 4)), np.zeros(1),
                      np.array([True]), Q=Q, R=np.ones(1))
    np.testing.assert_allclose(np.diag(out.P[0]), 1.0 + Q, rtol=1e-15)


def test_window_estimator_equals_lstsq_over_its_last_n_samples() -> None:
    rng = np.random.default_rng(2)
    X, Y, _ = _arx(700, rng, noise=0.2, jump_at=350)
    N = 120
    buf = window_buffer(1, 4, N)
    theta, P = np.zeros((1, 4)), np.eye(4)[None]
    for k in range(len(Y)):
        out, buf = window_step(theta, P, X[k][None], Y[k:k + 1], np.array([True]), buf,
                               np.zeros((1, 4)), 1e12)
        theta, P = out.theta, out.P
        if k in (N + 10, 400, len(Y) - 1):
            ls, *_ = np.linalg.lstsq(X[k - N + 1:k + 1], Y[k - N + 1:k + 1], rcond=None)
            np.testing.assert_allclose(theta[0], ls, rtol=1e-7, atol=1e-9)
            np.testing.assert_allclose(np.linalg.inv(P[0]), X[k - N + 1:k + 1].T
                                       @ X[k - N + 1:k + 1], rtol=1e-9, atol=1e-9)


def test_window_estimator_keeps_its_prior_where_the_window_is_blind() -> None:
    """A frozen channel writes nothing; an unexcited direction stays at the prior."""
    buf = window_buffer(2, 2, 10)
    prior = np.array([[1.0, 2.0], [3.0, 4.0]])
    theta, P = prior.copy(), np.stack([np.eye(2)] * 2)
    for _ in range(30):
        out, buf = window_step(theta, P, np.array([[1.0, 0.0], [1.0, 0.0]]), np.array([5.0, 5.0]),
                               np.array([True, False]), buf, prior, 1e6)
        theta, P = out.theta, out.P
    assert theta[0, 0] == pytest.approx(5.0, rel=1e-5) and theta[0, 1] == pytest.approx(2.0)
    np.testing.assert_array_equal(theta[1], prior[1])
    assert not buf.X[1].any()


def test_nlms_converges_on_a_persistently_exciting_input() -> None:
    rng = np.random.default_rng(3)
    X, Y, _ = _arx(6000, rng)
    theta, P = _run(nlms_step, X, Y, np.zeros(4), np.eye(4), mu=0.5)
    np.testing.assert_allclose(theta, THETA_TRUE, atol=1e-4)
    # Its "P" is its step matrix mu / (eps + |x|^2) I, so that gain = P x.
    assert np.allclose(P, P[0, 0] * np.eye(4))


@pytest.mark.parametrize("method", ["rls", "forgetting", "efra", "kalman", "window", "nlms"])
def test_each_estimator_recovers_a_known_arx_system(method: str) -> None:
    rng = np.random.default_rng(4)
    X, Y, _ = _arx(3000, rng, noise=0.01)
    theta = np.zeros((1, 4))
    # EFRA starts at or below its level without excitation; the others from a vague prior.
    p_init = efra_steady_p(0.99, 1e-6, 1e-3) if method == "efra" else 1e3
    P = np.eye(4)[None] * p_init
    buf = window_buffer(1, 4, 300)
    for k in range(len(Y)):
        out, buf = _family_step(method, theta, P, X[k][None], Y[k:k + 1], buf, lam=0.99,
                                trace_max=1e6, delta=1e-3, p0=1e6)
        theta, P = out.theta, out.P
    np.testing.assert_allclose(theta[0], THETA_TRUE, atol=0.02)


def test_inactive_and_non_finite_channels_keep_their_estimate() -> None:
    theta = np.array([[1.0, 2.0], [3.0, 4.0], [5.0, 6.0]])
    P = np.stack([np.eye(2)] * 3)
    X = np.array([[1.0, 1.0], [np.nan, 1.0], [1.0, 1.0]])
    for step in (lambda *a: rls_step(*a, 0.99), lambda *a: nlms_step(*a, 0.5),
                 lambda *a: kalman_step(*a, np.zeros(2), np.ones(3)),
                 lambda *a: efra_step(*a, 0.99, 0.5, 1e-6, 1e-3)):
        out = step(theta, P, X, np.array([1.0, 1.0, 1.0]), np.array([True, True, False]))
        assert not np.array_equal(out.theta[0], theta[0])  # the live channel learned
        np.testing.assert_array_equal(out.theta[1:], theta[1:])
        np.testing.assert_array_equal(out.P[1:], P[1:])


def _textbook(theta, P, x, y, lam):
    """Textbook RLS: K = P x / (lam + x' P x), P = (P - K x' P) / lam."""
    Px = P @ x
    K = Px / (lam + x @ Px)
    return theta + K * (y - x @ theta), (P - np.outer(K, Px)) / lam


def test_plackett_rls_tracks_a_jump_and_stays_positive_definite_for_a_million_updates() -> None:
    """The issue's case: lambda = 0.98 on closed-loop data with a doubling of b halfway."""
    rng = np.random.default_rng(7)
    n = 1_000_000
    X, Y, truth = _closed_loop(n, rng, jump_at=n // 2)
    rls = PlackettRLS(4, p0=1e6, forgetting=0.98)
    min_eig = math.inf
    for k in range(len(Y)):
        rls.update(X[k], Y[k])
        if k % 50_000 == 0 or k == len(Y) - 1:
            min_eig = min(min_eig, float(np.linalg.eigvalsh(rls.P).min()))
            assert np.isfinite(rls.P).all() and np.array_equal(rls.P, rls.P.T)
    assert min_eig > 0.0
    # The doubled b is tracked (b1 + b2 is what closed-loop data determine well).
    b_sum = rls.theta[2] + rls.theta[3]
    assert abs(b_sum - (truth[-1, 2] + truth[-1, 3])) < 0.02
    # Likewise -a1 - a2 (y(k-1) ~ y(k-2)): 2 - 1 for the double integrator.
    assert abs(rls.theta[0] + rls.theta[1] - 1.0) < 0.02


def test_the_expanded_joseph_form_is_what_lost_definiteness() -> None:
    """On the same closed-loop data at lambda = 0.98 the old expanded form goes indefinite
    (after ~1650 updates, as reported), while the true Joseph form stays positive definite."""
    rng = np.random.default_rng(8)
    X, Y, _ = _closed_loop(4000, rng)
    lam, trace_max = 0.98, 4e6
    P_e = 1e6 * np.eye(4)
    rls = PlackettRLS(4, p0=1e6, forgetting=lam, trace_max=trace_max)
    expanded_min = ours_min = math.inf
    for k, (x, y) in enumerate(zip(X, Y, strict=True)):
        Px = P_e @ x
        d = lam + x @ Px
        K = Px / d
        KPx = np.outer(K, Px)
        P_e = (P_e - KPx - KPx.T + d * np.outer(K, K)) / lam  # the expanded form
        P_e *= min(1.0, trace_max / np.trace(P_e))
        rls.update(x, y)
        if k % 50 == 0:
            expanded_min = min(expanded_min, np.linalg.eigvalsh(P_e).min())
            ours_min = min(ours_min, np.linalg.eigvalsh(rls.P).min())
    assert expanded_min < 0.0 < ours_min


def test_compiled_plackett_rls_equals_the_numpy_reference() -> None:
    rng = np.random.default_rng(9)
    X, Y, _ = _closed_loop(3000, rng)
    rls = PlackettRLS(4, p0=1e6, forgetting=0.97, trace_max=1e5)
    theta, P = np.zeros(4), 1e6 * np.eye(4)
    for x, y in zip(X, Y, strict=True):
        rls.update(x, y)
        theta, P, gain, residual, ok = rls_update(theta, P, x, y, 0.97, 1e5)
        assert ok
        np.testing.assert_allclose(rls.gain, gain, rtol=1e-7, atol=1e-12 * np.abs(gain).max())
        assert rls.residual == pytest.approx(residual, rel=1e-7, abs=1e-12)
    np.testing.assert_allclose(rls.theta, theta, rtol=1e-7)
    np.testing.assert_allclose(rls.P, P, rtol=1e-7, atol=1e-12 * np.abs(P).max())


def test_a_divergence_between_the_compiled_and_reference_updates_is_detected() -> None:
    """The tolerance above is sharp: a relative change of 1e-5 in one input shows up."""
    x = np.array([1.0, 2.0, 3.0, 4.0])
    rls = PlackettRLS(4, p0=10.0)
    rls.update(x * (1 + 1e-5), 1.0)
    theta, *_ = rls_update(np.zeros(4), 10.0 * np.eye(4), x, 1.0)
    assert not np.allclose(rls.theta, theta, rtol=1e-7, atol=0.0)


@pytest.mark.parametrize("lam", [0.9, 0.95, 1.0])
@pytest.mark.parametrize("method", ["rls", "forgetting", "efra", "kalman", "window", "nlms"])
def test_every_estimator_keeps_p_positive_definite_and_bounded_under_poor_excitation(
        method: str, lam: float) -> None:
    """Channel 0 is excited, channel 1 sees only noise (like yaw and altitude): P stays SPD
    and within bounds from both sides whatever the number of updates."""
    rng = np.random.default_rng(10)
    n_steps = 20000
    X0, Y0, _ = _closed_loop(n_steps + 2, rng)
    X1 = np.column_stack([np.full(n_steps, 1.0), np.full(n_steps, 1.0), np.zeros(n_steps),
                          np.zeros(n_steps)]) + 1e-3 * rng.standard_normal((n_steps, 4))
    Y1 = np.ones(n_steps) + 1e-3 * rng.standard_normal(n_steps)
    theta = np.zeros((2, 4))
    P = np.stack([100.0 * np.eye(4)] * 2)
    buf = window_buffer(2, 4, 200)
    trace_max = 1e4
    for k in range(n_steps):
        X = np.stack([X0[k], X1[k]])
        y = np.array([Y0[k], Y1[k]])
        out, buf = _family_step(method, theta, P, X, y, buf, lam=lam, trace_max=trace_max,
                                delta=1e-4, p0=1e4)
        theta, P = out.theta, out.P
        if k % 1000 == 0 or k == n_steps - 1:
            eig = np.linalg.eigvalsh(P)
            assert np.isfinite(P).all() and np.isfinite(theta).all()
            assert eig.min() > 0.0, (k, eig.min())
            if method in ("forgetting", "kalman"):
                assert eig.max() <= trace_max * (1 + 1e-9)
            if method == "efra":
                assert eig.max() <= 1.1 * efra_steady_p(lam, 1e-6, 1e-4) + 100.0
            if method == "window":
                assert eig.max() <= 1e4 * (1 + 1e-9)


def test_bound_trace_resets_only_the_unexcited_directions() -> None:
    V = np.linalg.qr(np.random.default_rng(11).standard_normal((3, 3)))[0]
    P = (V * np.array([1e-2, 1.0, 1e8])) @ V.T
    out = bound_trace(P[None], 1e3, 1e-12)[0]
    # Past the bound, the big direction goes to trace_max / (2 n); the others keep their values.
    np.testing.assert_allclose(np.sort(np.linalg.eigvalsh(out)), [1e-2, 1.0, 1e3 / 6], rtol=1e-4)
    np.testing.assert_array_equal(out, out.T)
    inside = (V * np.array([1e-6, 1.0, 10.0])) @ V.T
    np.testing.assert_array_equal(bound_trace(inside[None], 1e3, 1e-12), inside[None])
    # A matrix made indefinite by rounding is repaired up to the floor.
    bad = (V * np.array([-1e-9, 1.0, 10.0])) @ V.T
    assert np.linalg.eigvalsh(bound_trace(bad[None], 1e3, 1e-8)[0]).min() >= 1e-8 * (1 - 1e-6)


# -- inputs of any real type; EFRA's level and the window's residual --------------------------------
def _integer_samples(n: int) -> tuple[np.ndarray, np.ndarray]:
    """Integer regressors and integer outputs of y = x . (1, -2, 3)."""
    X = np.random.default_rng(11).integers(-5, 6, size=(n, 3))
    return X, X @ np.array([1, -2, 3])


def _plackett(theta0: object, to_x: object, to_y: object) -> list[np.ndarray]:
    X, Y = _integer_samples(60)
    rls = PlackettRLS(3, theta0=theta0, forgetting=0.98)
    assert rls.theta.dtype == np.float64  # a float estimate from the start, never truncated
    for x, y in zip(X, Y, strict=True):
        rls.update(to_x(x), to_y(y))  # type: ignore[operator]
    return [rls.theta, rls.P]


def _batch(step: str, X: np.ndarray, Q: object = 0.25) -> list[np.ndarray]:
    rng = np.random.default_rng(7)
    c, n = 3, 4
    theta, P = rng.normal(size=(c, n)), np.stack([np.eye(n) * 10.0] * c)
    y, act = rng.normal(size=c), np.ones(c, dtype=bool)
    if step == "rls":
        out = rls_step(theta, P, X, y, act, 0.99)
    elif step == "nlms":
        out = nlms_step(theta, P, X, y, act, 0.5)
    else:
        out = kalman_step(theta, P, X, y, act, Q, 2.0)
    return [out.theta, out.P, out.residual]


_X_BATCH = (np.random.default_rng(8).normal(size=(3, 4)) * 1e3).astype(np.float32)


def _plackett_pair(theta0: object, to_x: object, to_y: object) -> tuple[object, object]:
    """PlackettRLS fed as given, and fed the float64 values of the same inputs."""
    return (lambda: _plackett(theta0, to_x, to_y),
            lambda: _plackett(np.asarray(theta0, dtype=float),
                              lambda x: np.asarray(to_x(x), dtype=float),  # type: ignore[operator]
                              lambda y: float(to_y(y))))  # type: ignore[operator]


#: Entry point -> (its result for inputs of another real type, its result for their float64
#: values). Integers, float32 and long double are all read as doubles: the same bits.
_AS_DOUBLE = {
    "PlackettRLS, integer lists": _plackett_pair([1, 0, -2], lambda x: [int(v) for v in x], int),
    "PlackettRLS, integer arrays": _plackett_pair(np.array([1, 0, -2]), np.asarray, np.int64),
    "PlackettRLS, float32 regressors": _plackett_pair(
        [1.0, 0.0, -2.0], lambda x: (x * 0.1).astype(np.float32), float),
    "rls_step, float32 regressors": (
        lambda: _batch("rls", _X_BATCH), lambda: _batch("rls", _X_BATCH.astype(float))),
    "nlms_step, float32 regressors": (
        lambda: _batch("nlms", _X_BATCH), lambda: _batch("nlms", _X_BATCH.astype(float))),
    "kalman_step, long double Q": (
        lambda: _batch("kalman", _X_BATCH.astype(float), np.longdouble(0.25)),
        lambda: _batch("kalman", _X_BATCH.astype(float))),
    "kalman_step, float32 Q": (
        lambda: _batch("kalman", _X_BATCH.astype(float), np.float32(0.25)),
        lambda: _batch("kalman", _X_BATCH.astype(float))),
    "kalman_step, float32 Q per parameter": (
        lambda: _batch("kalman", _X_BATCH.astype(float), np.full(4, 0.25, dtype=np.float32)),
        lambda: _batch("kalman", _X_BATCH.astype(float))),
}


@pytest.mark.parametrize("entry", sorted(_AS_DOUBLE))
def test_any_real_input_is_read_as_double(entry: str) -> None:
    given, as_double = _AS_DOUBLE[entry]
    for got, want in zip(given(), as_double(), strict=True):
        np.testing.assert_array_equal(got, want)


@pytest.mark.parametrize(("forgetting", "beta", "delta"), [
    (0.9, 1e-6, 1e-4), (0.99, 1e-3, 1e-2), (1.0, 1e-6, 1e-4), (0.5, 0.0, 1.0)])
def test_efras_level_without_excitation_is_the_positive_root(forgetting: float, beta: float,
                                                             delta: float) -> None:
    """delta p^2 - eta p - beta = 0 with eta = 1/lambda - 1; no delta, no level."""
    p = efra_steady_p(forgetting, beta, delta)
    eta = 1.0 / forgetting - 1.0
    assert p >= 0.0
    assert delta * p * p - eta * p - beta == pytest.approx(0.0, abs=1e-12 * max(1.0, p * p))
    assert efra_steady_p(forgetting, beta, 0.0) == math.inf


def test_the_window_estimator_reports_the_a_priori_residual() -> None:
    theta, P = np.array([[1.0, 2.0]]), 100.0 * np.eye(2)[None]
    buf = window_buffer(1, 2, 5)
    X, y = np.array([[1.0, 1.0]]), np.array([5.0])
    step, buf = window_step(theta, P, X, y, np.array([True]), buf, np.zeros(2), 100.0)
    assert step.residual.shape == (1,) and step.residual[0] == 5.0 - 3.0
    step, _ = window_step(step.theta, step.P, X, y, np.array([True]), buf, np.zeros(2), 100.0)
    assert step.residual[0] == pytest.approx(5.0 - float(X[0] @ step.theta[0]), abs=0.5)
