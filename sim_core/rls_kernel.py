"""The estimator family's compiled maths, one row (channel) at a time, written once.

The ``*_row`` functions are the whole family: Plackett's RLS with forgetting (true Joseph form,
trace bound), the random-walk Kalman filter, EFRA, NLMS, the sliding-window least squares, and
the directional trace bound of exponential forgetting. :mod:`sim_core.estimator`'s batch
functions call them over their leading axis, :class:`sim_core.estimator.PlackettRLS` calls
:func:`rls_update_inplace`, and the batch engine's kernel (:mod:`sim_core.batch_kernel`) calls the
same functions for every channel of every flight, so a channel gives the same bits wherever it is
updated. The loops fix the order of every sum. numba compiles them once (cached on disk).

Each row function updates ``theta`` (n,) and ``P`` (n, n) in place when the row is ``active``
and every new value is finite (else both are left as they were), writes the gain to ``K`` (n,)
and returns the a-priori residual Y(k) - X_k^T theta_{k-1}. ``work`` is scratch space of at
least :func:`work_size` (n) floats, passed in so that the hot loop allocates nothing.
"""

from __future__ import annotations

import numpy as np
from numba import njit

# Offsets into ``work`` for n parameters: Px (n), theta_new (n), then four n x n matrices.


@njit(cache=True, nogil=True)
def work_size(n: int) -> int:
    """Scratch floats a row update of ``n`` parameters needs."""
    return 2 * n + 4 * n * n


@njit(cache=True, nogil=True)
def _mat(work: np.ndarray, n: int, i: int) -> np.ndarray:
    """The i-th n x n scratch matrix of ``work``."""
    start = 2 * n + i * n * n
    return work[start:start + n * n].reshape((n, n))


@njit(cache=True, nogil=True)
def _residual(theta: np.ndarray, x: np.ndarray, y: float) -> float:
    """Y(k) - X_k^T theta_{k-1}."""
    acc = 0.0
    for i in range(theta.shape[0]):
        acc += x[i] * theta[i]
    return y - acc


@njit(cache=True, nogil=True)
def _p_times_x(P: np.ndarray, x: np.ndarray, Px: np.ndarray) -> float:
    """Px = P x; returns x^T P x."""
    n = x.shape[0]
    xPx = 0.0
    for i in range(n):
        acc = 0.0
        for j in range(n):
            acc += P[i, j] * x[j]
        Px[i] = acc
        xPx += x[i] * acc
    return xPx


@njit(cache=True, nogil=True)
def _joseph_into(P: np.ndarray, x: np.ndarray, K: np.ndarray, A: np.ndarray, AP: np.ndarray,
                 out: np.ndarray) -> None:
    """out = (I - K x^T) P (I - K x^T)^T, formed as the products.

    The same matrix written as rank-one corrections, P - K (P X)^T - ..., is algebraically equal
    but its rounding error grows by 1/lambda per step and it loses definiteness.
    """
    n = x.shape[0]
    for i in range(n):
        for j in range(n):
            A[i, j] = (1.0 if i == j else 0.0) - K[i] * x[j]
    for i in range(n):
        for j in range(n):
            acc = 0.0
            for k in range(n):
                acc += A[i, k] * P[k, j]
            AP[i, j] = acc
    for i in range(n):
        for j in range(n):
            acc = 0.0
            for k in range(n):
                acc += AP[i, k] * A[j, k]
            out[i, j] = acc


@njit(cache=True, nogil=True)
def _accept(theta: np.ndarray, P: np.ndarray, theta_new: np.ndarray, P_new: np.ndarray,
            active: bool) -> bool:
    """Copy the new estimate in when the row is active and every value is finite."""
    if not active:
        return False
    n = theta.shape[0]
    for i in range(n):
        if not np.isfinite(theta_new[i]):
            return False
        for j in range(n):
            if not np.isfinite(P_new[i, j]):
                return False
    for i in range(n):
        theta[i] = theta_new[i]
        for j in range(n):
            P[i, j] = P_new[i, j]
    return True


@njit(cache=True, nogil=True)
def _rls(theta: np.ndarray, P: np.ndarray, x: np.ndarray, y: float, active: bool,
         forgetting: float, trace_max: float, K: np.ndarray,
         work: np.ndarray) -> tuple[float, bool]:
    """RLS (eqs. 18-19); returns the residual and whether the update was applied."""
    n = theta.shape[0]
    Px, theta_new = work[:n], work[n:2 * n]
    A, AP, J, P_new = _mat(work, n, 0), _mat(work, n, 1), _mat(work, n, 2), _mat(work, n, 3)
    residual = _residual(theta, x, y)
    denom = forgetting + _p_times_x(P, x, Px)  # lambda + X^T P X
    for i in range(n):
        K[i] = Px[i] / denom  # eq. 19's gain
        theta_new[i] = theta[i] + K[i] * residual  # eq. 19
    _joseph_into(P, x, K, A, AP, J)
    trace = 0.0
    for i in range(n):
        for j in range(n):
            # eq. 18, symmetric to the last bit (rounding in the two products is not).
            P_new[i, j] = 0.5 * ((J[i, j] / forgetting + K[i] * K[j])
                                 + (J[j, i] / forgetting + K[j] * K[i]))
        trace += P_new[i, i]
    if trace > trace_max:
        scale = trace_max / max(trace, 1e-300)  # the windup bound under poor excitation
        for i in range(n):
            for j in range(n):
                P_new[i, j] *= scale
    return residual, _accept(theta, P, theta_new, P_new, active)


@njit(cache=True, nogil=True)
def rls_row(theta: np.ndarray, P: np.ndarray, x: np.ndarray, y: float, active: bool,
            forgetting: float, trace_max: float, K: np.ndarray, work: np.ndarray) -> float:
    """Plackett's RLS with forgetting lambda, true Joseph form and the bound trace(P) <= max."""
    return _rls(theta, P, x, y, active, forgetting, trace_max, K, work)[0]


@njit(cache=True, nogil=True)
def rls_update_inplace(theta: np.ndarray, P: np.ndarray, x: np.ndarray, y: float,
                       forgetting: float, trace_max: float, K: np.ndarray) -> tuple[float, bool]:
    """One RLS update of ``theta`` (n,) and ``P`` (n, n) in place; the gain goes to ``K`` (n,).

    Returns the a-priori residual and whether the update was applied (a non-finite result is
    rejected, leaving ``theta`` and ``P`` untouched). The update behind PlackettRLS.
    """
    work = np.empty(work_size(theta.shape[0]))
    return _rls(theta, P, x, y, True, forgetting, trace_max, K, work)


@njit(cache=True, nogil=True)
def kalman_row(theta: np.ndarray, P: np.ndarray, x: np.ndarray, y: float, active: bool,
               Q: np.ndarray, R: float, K: np.ndarray, work: np.ndarray) -> float:
    """Kalman filter for random-walk parameters: Joseph measurement update, then P + Q."""
    n = theta.shape[0]
    Px, theta_new = work[:n], work[n:2 * n]
    A, AP, J, P_new = _mat(work, n, 0), _mat(work, n, 1), _mat(work, n, 2), _mat(work, n, 3)
    residual = _residual(theta, x, y)  # innovation
    denom = R + _p_times_x(P, x, Px)  # S = R + X^T P X
    for i in range(n):
        K[i] = Px[i] / denom
        theta_new[i] = theta[i] + K[i] * residual
    _joseph_into(P, x, K, A, AP, J)
    for i in range(n):
        for j in range(n):
            P_new[i, j] = 0.5 * ((J[i, j] + R * (K[i] * K[j])) + (J[j, i] + R * (K[j] * K[i])))
        P_new[i, i] += Q[i]  # time update: + Q
    _accept(theta, P, theta_new, P_new, active)
    return residual


@njit(cache=True, nogil=True)
def efra_row(theta: np.ndarray, P: np.ndarray, x: np.ndarray, y: float, active: bool,
             forgetting: float, alpha: float, beta: float, delta: float, K: np.ndarray,
             work: np.ndarray) -> float:
    """EFRA: P/lambda - alpha P X X^T P / (1 + X^T P X) + beta I - delta P^2."""
    n = theta.shape[0]
    Px, theta_new = work[:n], work[n:2 * n]
    raw, P_new = _mat(work, n, 0), _mat(work, n, 1)
    residual = _residual(theta, x, y)
    denom = 1.0 + _p_times_x(P, x, Px)
    for i in range(n):
        K[i] = alpha * Px[i] / denom
        theta_new[i] = theta[i] + K[i] * residual
    for i in range(n):
        for j in range(n):
            PP = 0.0
            for k in range(n):
                PP += P[i, k] * P[k, j]
            raw[i, j] = ((P[i, j] / forgetting - K[i] * Px[j])
                         + (beta if i == j else 0.0)) - delta * PP
    for i in range(n):
        for j in range(n):
            P_new[i, j] = 0.5 * (raw[i, j] + raw[j, i])
    _accept(theta, P, theta_new, P_new, active)
    return residual


@njit(cache=True, nogil=True)
def nlms_row(theta: np.ndarray, P: np.ndarray, x: np.ndarray, y: float, active: bool,
             mu: float, eps: float, K: np.ndarray, work: np.ndarray) -> float:
    """Normalised gradient: theta += mu X e / (eps + X^T X); P is the step matrix."""
    n = theta.shape[0]
    theta_new = work[n:2 * n]
    P_new = _mat(work, n, 0)
    residual = _residual(theta, x, y)
    xx = 0.0
    for i in range(n):
        xx += x[i] * x[i]
    step = mu / (eps + xx)
    for i in range(n):
        K[i] = step * x[i]
        theta_new[i] = theta[i] + K[i] * residual
        for j in range(n):
            P_new[i, j] = step if i == j else 0.0
    _accept(theta, P, theta_new, P_new, active)
    return residual


@njit(cache=True, nogil=True)
def _cholesky(A: np.ndarray, L: np.ndarray) -> bool:
    """Lower Cholesky factor of a symmetric A into L; False when A is not positive definite."""
    n = A.shape[0]
    for j in range(n):
        d = A[j, j]
        for k in range(j):
            d -= L[j, k] * L[j, k]
        if not d > 0.0:  # also catches NaN
            return False
        L[j, j] = np.sqrt(d)
        for i in range(j + 1, n):
            s = A[i, j]
            for k in range(j):
                s -= L[i, k] * L[j, k]
            L[i, j] = s / L[j, j]
        for i in range(j):
            L[i, j] = 0.0
    return True


@njit(cache=True, nogil=True)
def window_row(theta: np.ndarray, P: np.ndarray, x: np.ndarray, y: float, active: bool,
               bx: np.ndarray, by: np.ndarray, pos: int, theta_prior: np.ndarray, p0: float,
               K: np.ndarray, work: np.ndarray) -> tuple[float, int]:
    """Sliding-window least squares over the stored samples ``bx`` (N, n), ``by`` (N,).

    theta = (sum X X^T + I/p0)^-1 (sum X y + theta_prior/p0), solved by Cholesky from the
    stored samples every step (no downdating, so no rounding accumulates); P is the inverse.
    Returns the residual and the next write slot.
    """
    n = theta.shape[0]
    N = by.shape[0]
    rhs, theta_new = work[:n], work[n:2 * n]
    info, L, Li, P_new = _mat(work, n, 0), _mat(work, n, 1), _mat(work, n, 2), _mat(work, n, 3)
    residual = _residual(theta, x, y)
    if active:
        for i in range(n):
            bx[pos, i] = x[i]  # the newest sample overwrites the oldest
        by[pos] = y
        pos = (pos + 1) % N
    for i in range(n):
        for j in range(i, n):
            acc = 0.0
            for s in range(N):
                acc += bx[s, i] * bx[s, j]
            info[i, j] = acc + (1.0 / p0 if i == j else 0.0)
            info[j, i] = info[i, j]
        acc = 0.0
        for s in range(N):
            acc += bx[s, i] * by[s]
        rhs[i] = acc + theta_prior[i] / p0
    if _cholesky(info, L):
        # P = info^-1 = L^-T L^-1: invert L (lower triangular), then multiply.
        for j in range(n):
            for i in range(j):
                Li[i, j] = 0.0
            Li[j, j] = 1.0 / L[j, j]
            for i in range(j + 1, n):
                s = 0.0
                for k in range(j, i):
                    s -= L[i, k] * Li[k, j]
                Li[i, j] = s / L[i, i]
        for i in range(n):
            for j in range(i, n):
                acc = 0.0
                for k in range(j, n):
                    acc += Li[k, i] * Li[k, j]
                P_new[i, j] = acc
                P_new[j, i] = acc
        for i in range(n):
            acc = 0.0
            for j in range(n):
                acc += P_new[i, j] * rhs[j]
            theta_new[i] = acc
    else:
        for i in range(n):
            theta_new[i] = np.nan
            for j in range(n):
                P_new[i, j] = np.nan
    for i in range(n):
        acc = 0.0
        for j in range(n):
            acc += P_new[i, j] * x[j]
        K[i] = acc
    _accept(theta, P, theta_new, P_new, active)
    return residual, pos


@njit(cache=True, nogil=True)
def bound_trace_rows(P: np.ndarray, trace_max: float, p_min: float, work: np.ndarray) -> None:
    """The windup bound of exponential forgetting over the leading axis of ``P``, in place.

    See :func:`sim_core.estimator.bound_trace`: rows whose trace passes ``trace_max`` (or whose
    diagonal falls below ``p_min`` n) have every eigenvalue above trace_max / (2 n) put back to
    it and every one below ``p_min`` raised to it; a row that is not positive definite (a
    Cholesky factorisation fails) sends every row through the same repair.
    """
    c, n = P.shape[0], P.shape[1]
    level = trace_max / (2 * n)
    n_over = 0
    first_over = -1
    for r in range(c):
        trace = 0.0
        low = P[r, 0, 0]
        for i in range(n):
            v = P[r, i, i]
            trace += v
            if np.isnan(v) or v < low:  # the smallest diagonal entry; NaN wins, as in numpy
                low = v
        if trace > trace_max or (p_min > 0.0 and low < p_min * n):
            n_over += 1
            if first_over < 0:
                first_over = r
    every = False
    if p_min > 0.0 and n_over < c:
        # Rounding at a condition number near 1/eps can leave a tiny negative eigenvalue that
        # no diagonal shows; a Cholesky factorisation is the cheap test of definiteness.
        L = _mat(work, n, 0)
        for r in range(c):
            if not _cholesky(P[r], L):
                every = True
                break
    if n_over == 0 and not every:
        return
    row = _mat(work, n, 1)
    for r in range(c):
        if not every:
            trace = 0.0
            low = P[r, 0, 0]
            for i in range(n):
                v = P[r, i, i]
                trace += v
                if np.isnan(v) or v < low:
                    low = v
            if not (trace > trace_max or (p_min > 0.0 and low < p_min * n)):
                continue
        w, V = np.linalg.eigh(np.ascontiguousarray(P[r]))
        for k in range(n):
            w[k] = level if w[k] > level else max(w[k], p_min)
        for i in range(n):
            for j in range(n):
                acc = 0.0
                for k in range(n):
                    acc += V[i, k] * w[k] * V[j, k]
                row[i, j] = acc
        for i in range(n):
            for j in range(n):
                P[r, i, j] = 0.5 * (row[i, j] + row[j, i])  # symmetric to the last bit


# One entry for the recursive estimators, so that callers pick the method by a code: ``par``
# holds (forgetting, trace_max, alpha, beta, delta, mu, eps), ``Q`` (n,) and ``R`` the Kalman
# filter's random walk and equation-error variance.
ROW_RLS, ROW_KALMAN, ROW_EFRA, ROW_NLMS = 0, 1, 2, 3
N_ROW_PAR = 7


@njit(cache=True, nogil=True)
def update_row(kind: int, theta: np.ndarray, P: np.ndarray, x: np.ndarray, y: float,
               active: bool, par: np.ndarray, Q: np.ndarray, R: float, K: np.ndarray,
               work: np.ndarray) -> float:
    """The row update of method ``kind`` (one of the ``ROW_*`` codes); returns the residual."""
    if kind == ROW_RLS:
        return rls_row(theta, P, x, y, active, par[0], par[1], K, work)
    if kind == ROW_KALMAN:
        return kalman_row(theta, P, x, y, active, Q, R, K, work)
    if kind == ROW_EFRA:
        return efra_row(theta, P, x, y, active, par[0], par[2], par[3], par[4], K, work)
    return nlms_row(theta, P, x, y, active, par[5], par[6], K, work)


@njit(cache=True, nogil=True)
def update_rows(kind: int, theta: np.ndarray, P: np.ndarray, X: np.ndarray, y: np.ndarray,
                active: np.ndarray, par: np.ndarray, Q: np.ndarray, R: np.ndarray,
                K: np.ndarray, residual: np.ndarray) -> None:
    """:func:`update_row` over the leading axis: theta (c, n), P (c, n, n), X (c, n), y (c,),
    active (c,), Q (c, n), R (c,); K (c, n) and residual (c,) are written."""
    work = np.empty(work_size(theta.shape[1]))
    for r in range(theta.shape[0]):
        residual[r] = update_row(kind, theta[r], P[r], X[r], y[r], active[r], par, Q[r], R[r],
                                 K[r], work)


@njit(cache=True, nogil=True)
def window_rows(theta: np.ndarray, P: np.ndarray, X: np.ndarray, y: np.ndarray,
                active: np.ndarray, bx: np.ndarray, by: np.ndarray, pos: np.ndarray,
                theta_prior: np.ndarray, p0: float, K: np.ndarray, residual: np.ndarray) -> None:
    """:func:`window_row` over the leading axis; ``bx`` (c, N, n), ``by`` (c, N) and ``pos`` (c,)
    are updated in place."""
    work = np.empty(work_size(theta.shape[1]))
    for r in range(theta.shape[0]):
        residual[r], pos[r] = window_row(theta[r], P[r], X[r], y[r], active[r], bx[r], by[r],
                                         pos[r], theta_prior[r], p0, K[r], work)


@njit(cache=True, nogil=True)
def bound_trace_batch(P: np.ndarray, trace_max: float, p_min: float) -> None:
    """:func:`bound_trace_rows` with its own scratch space."""
    bound_trace_rows(P, trace_max, p_min, np.empty(work_size(P.shape[1])))
