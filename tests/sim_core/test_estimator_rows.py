"""The compiled estimator rows (sim_core.estimator_rows) against a plain numpy reference.

sim_core.estimator's batch functions and the engine both run the compiled row
functions. The plain reference below is the family written with numpy over the leading axis
(the form estimator.py had before the rows were compiled): every method, on closed-loop data
with frozen and non-finite channels, must agree with it to 1e-9 relative.
"""

from __future__ import annotations

import numpy as np
import pytest

from sim_core.estimator import (
    bound_trace,
    efra_step,
    kalman_step,
    nlms_step,
    rls_step,
    window_buffer,
    window_step,
)

# --- the plain numpy reference -------------------------------------------------------------


def _keep(new_theta, new_P, theta, P, active):
    ok = active & np.isfinite(new_theta).all(axis=1) & np.isfinite(new_P).all(axis=(1, 2))
    return np.where(ok[:, None], new_theta, theta), np.where(ok[:, None, None], new_P, P)


def _joseph(P, X, K):
    A = np.eye(P.shape[-1]) - K[:, :, None] * X[:, None, :]
    return A @ P @ A.transpose(0, 2, 1)


def _sym(M):
    return 0.5 * (M + M.transpose(0, 2, 1))


def ref_rls(theta, P, X, y, active, lam):
    res = y - (X * theta).sum(axis=1)
    Px = (P @ X[:, :, None])[:, :, 0]
    K = Px / (lam + (X * Px).sum(axis=1))[:, None]
    P_new = _sym(_joseph(P, X, K) / lam + K[:, :, None] * K[:, None, :])
    return (*_keep(theta + K * res[:, None], P_new, theta, P, active), K, res)


def ref_kalman(theta, P, X, y, active, Q, R):
    res = y - (X * theta).sum(axis=1)
    Px = (P @ X[:, :, None])[:, :, 0]
    K = Px / (R + (X * Px).sum(axis=1))[:, None]
    P_new = _sym(_joseph(P, X, K) + R[:, None, None] * (K[:, :, None] * K[:, None, :]))
    P_new = P_new + Q[:, :, None] * np.eye(P.shape[-1])
    return (*_keep(theta + K * res[:, None], P_new, theta, P, active), K, res)


def ref_efra(theta, P, X, y, active, lam, alpha, beta, delta):
    n = P.shape[-1]
    res = y - (X * theta).sum(axis=1)
    Px = (P @ X[:, :, None])[:, :, 0]
    K = alpha * Px / (1.0 + (X * Px).sum(axis=1))[:, None]
    P_new = _sym(P / lam - K[:, :, None] * Px[:, None, :] + beta * np.eye(n) - delta * (P @ P))
    return (*_keep(theta + K * res[:, None], P_new, theta, P, active), K, res)


def ref_nlms(theta, P, X, y, active, mu, eps=1e-9):
    res = y - (X * theta).sum(axis=1)
    step = mu / (eps + (X * X).sum(axis=1))
    K = step[:, None] * X
    P_new = step[:, None, None] * np.eye(P.shape[-1])
    return (*_keep(theta + K * res[:, None], P_new, theta, P, active), K, res)


def ref_window(theta, P, X, y, active, buf, prior, p0):
    bx, by, pos = (a.copy() for a in buf)
    res = y - (X * theta).sum(axis=1)
    rows = np.flatnonzero(active)
    bx[rows, pos[rows]] = X[rows]
    by[rows, pos[rows]] = y[rows]
    pos[rows] = (pos[rows] + 1) % bx.shape[1]
    info = bx.transpose(0, 2, 1) @ bx + np.eye(theta.shape[1]) / p0
    rhs = (bx * by[:, :, None]).sum(axis=1) + prior / p0
    theta_new = np.linalg.solve(info, rhs[:, :, None])[:, :, 0]
    P_new = np.linalg.inv(info)
    K = (P_new @ X[:, :, None])[:, :, 0]
    return (*_keep(theta_new, P_new, theta, P, active), K, res), (bx, by, pos)


def ref_bound_trace(P, trace_max, p_min):
    n = P.shape[-1]
    level = trace_max / (2 * n)
    over = np.trace(P, axis1=1, axis2=2) > trace_max
    if p_min > 0.0:
        over |= P[:, np.arange(n), np.arange(n)].min(axis=1) < p_min * n
        if not over.all():
            try:
                np.linalg.cholesky(P)
            except np.linalg.LinAlgError:
                over[:] = True
    if not over.any():
        return P
    w, V = np.linalg.eigh(P[over])
    w = np.where(w > level, level, np.maximum(w, p_min))
    out = P.copy()
    out[over] = _sym((V * w[:, None, :]) @ V.transpose(0, 2, 1))
    return out


# --- data: three channels of a double integrator under feedback, nearly collinear ------------


def _data(n_steps: int, n: int, rng: np.random.Generator):
    """Regressors (steps, 3, n) and outputs (steps, 3); channel 2 sees noise only."""
    X = np.empty((n_steps, 3, n))
    Y = np.empty((n_steps, 3))
    for c, b in enumerate((0.05, 0.1, 0.0)):
        y = np.zeros(n_steps + 2)
        u = np.zeros(n_steps + 2)
        for k in range(2, n_steps + 2):
            y[k] = 2 * y[k - 1] - y[k - 2] + b * (u[k - 1] + u[k - 2])
            y[k] += 0.01 * rng.standard_normal()
            ref = 1.0 if (k // 50) % 2 else -1.0
            u[k] = (ref - y[k]) - 5.0 * (y[k] - y[k - 1]) + 0.1 * rng.standard_normal()
        full = np.column_stack([y[1:-1], y[:-2], u[1:-1], u[:-2]])
        X[:, c] = full[:, 4 - n:]
        Y[:, c] = y[2:]
    return X, Y


def _active(k: int) -> np.ndarray:
    """A frozen channel now and then, so the keep-the-estimate path runs too."""
    return np.array([k % 37 != 5, True, k % 11 != 3])


CASES = {
    "rls": (lambda th, P, X, y, a, _: rls_step(th, P, X, y, a, 0.99),
            lambda th, P, X, y, a, _: ref_rls(th, P, X, y, a, 0.99)),
    "kalman": (lambda th, P, X, y, a, _: kalman_step(th, P, X, y, a, np.full(P.shape[-1], 1e-6),
                                                       np.full(3, 1e-3)),
               lambda th, P, X, y, a, _: ref_kalman(th, P, X, y, a,
                                                    np.full(th.shape, 1e-6), np.full(3, 1e-3))),
    "efra": (lambda th, P, X, y, a, _: efra_step(th, P, X, y, a, 0.99, 0.5, 1e-6, 1e-3),
             lambda th, P, X, y, a, _: ref_efra(th, P, X, y, a, 0.99, 0.5, 1e-6, 1e-3)),
    "nlms": (lambda th, P, X, y, a, _: nlms_step(th, P, X, y, a, 0.5),
             lambda th, P, X, y, a, _: ref_nlms(th, P, X, y, a, 0.5)),
}


@pytest.mark.parametrize("n", [4, 2, 3])
@pytest.mark.parametrize("method", sorted(CASES))
def test_compiled_rows_equal_the_numpy_reference(method: str, n: int) -> None:
    compiled, reference = CASES[method]
    X, Y = _data(300, n, np.random.default_rng(20 + n))
    X[150, 1, 0] = np.nan  # one non-finite regressor: that channel keeps its estimate
    theta = np.zeros((3, n))
    P = np.stack([100.0 * np.eye(n)] * 3)
    th_r, P_r = theta.copy(), P.copy()
    for k in range(len(Y)):
        out = compiled(theta, P, X[k], Y[k], _active(k), None)
        th_r, P_r, K_r, res_r = reference(th_r, P_r, X[k], Y[k], _active(k), None)
        theta, P = out.theta, out.P
        np.testing.assert_allclose(theta, th_r, rtol=1e-9, atol=1e-12)
        np.testing.assert_allclose(P, P_r, rtol=1e-9, atol=1e-9 * np.abs(P_r).max())
        np.testing.assert_allclose(out.residual, res_r, rtol=1e-9, atol=1e-12, equal_nan=True)
        np.testing.assert_allclose(out.gain, K_r, rtol=1e-9, atol=1e-9 * np.nanmax(np.abs(K_r)),
                                   equal_nan=True)
    assert np.isfinite(theta).all()


@pytest.mark.parametrize("n", [4, 2])
def test_compiled_window_rows_equal_the_numpy_reference(n: int) -> None:
    X, Y = _data(120, n, np.random.default_rng(30 + n))
    theta = np.zeros((3, n))
    P = np.stack([np.eye(n)] * 3)
    prior = np.ones((3, n))
    buf = window_buffer(3, n, 40)
    ref_buf = (buf.X, buf.y, buf.pos)
    th_r, P_r = theta.copy(), P.copy()
    for k in range(len(Y)):
        out, buf = window_step(theta, P, X[k], Y[k], _active(k), buf, prior, 1e4)
        (th_r, P_r, K_r, _), ref_buf = ref_window(th_r, P_r, X[k], Y[k], _active(k), ref_buf,
                                                   prior, 1e4)
        theta, P = out.theta, out.P
        np.testing.assert_allclose(theta, th_r, rtol=1e-9, atol=1e-12)
        np.testing.assert_allclose(P, P_r, rtol=1e-9, atol=1e-12 * np.abs(P_r).max())
        np.testing.assert_allclose(out.gain, K_r, rtol=1e-9, atol=1e-12 * np.abs(K_r).max())
        np.testing.assert_array_equal(buf.pos, ref_buf[2])


def test_compiled_trace_bound_equals_the_numpy_reference() -> None:
    rng = np.random.default_rng(40)
    for trial in range(200):
        n = (2, 3, 4)[trial % 3]
        V = np.linalg.qr(rng.standard_normal((3, n, n)))[0]
        w = 10.0 ** rng.uniform(-9, 7, (3, n))
        if trial % 7 == 0:
            w[1, 0] = -1e-9  # made indefinite by rounding
        P = _sym((V * w[:, None, :]) @ V.transpose(0, 2, 1))
        np.testing.assert_allclose(bound_trace(P, 1e6, 1e-8), ref_bound_trace(P, 1e6, 1e-8),
                                   rtol=1e-9, atol=1e-9 * np.abs(P).max())


@pytest.mark.parametrize("forgetting", [1.0, 0.995])
def test_the_four_parameter_rls_row_is_the_general_row(forgetting: float) -> None:
    """The engine's register-held RLS of four parameters gives the general row's result bit for
    bit (the same operations in the same order), including what an inactive row and a
    non-finite sample leave untouched."""
    from sim_core.estimator_rows import rls4_row, rls_row, work_size

    rng = np.random.default_rng(3)
    theta = rng.normal(size=(4, 4))
    A = rng.normal(size=(4, 4, 4))
    P = A @ A.transpose(0, 2, 1) + 0.1 * np.eye(4)
    th_a, P_a, th_b, P_b = theta.copy(), P.copy(), theta.copy(), P.copy()
    K_a, K_b, work = np.empty(4), np.empty(4), np.empty(work_size(4))
    for step in range(400):
        x, y = rng.normal(size=4), float(rng.normal())
        if step == 200:
            x[1] = np.inf  # rejected: nothing changes
        r, active = step % 4, step % 7 != 0
        res_a = rls_row(th_a, P_a, r, 4, x, y, active, forgetting, np.inf, K_a, work)
        res_b = rls4_row(th_b, P_b, r, x, y, active, forgetting, K_b)
        assert res_a == res_b or (np.isnan(res_a) and np.isnan(res_b))
    np.testing.assert_array_equal(th_a, th_b)
    np.testing.assert_array_equal(P_a, P_b)
    assert not np.array_equal(th_a, theta)  # the rows did move
