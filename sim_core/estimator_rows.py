"""The estimator family's compiled maths, one row (channel) at a time, written once.

The ``*_row`` functions are the whole family: Plackett's RLS with forgetting (true Joseph form,
trace bound), the random-walk Kalman filter, EFRA, NLMS, the sliding-window least squares, and
the directional trace bound of exponential forgetting. :mod:`sim_core.estimator`'s batch
functions call them over their leading axis, :class:`sim_core.estimator.PlackettRLS` calls
:func:`rls_update_inplace`, and the engine (:mod:`sim_core.engine`) calls the
same functions for every channel of every flight, so a channel gives the same bits wherever it is
updated. The loops fix the order of every sum. numba compiles them once (cached on disk).

Each row function updates row ``r`` of ``theta`` (rows, >= n) and ``P`` (rows, >= n, >= n), its
first ``n`` parameters, in place when the row is ``active`` and every new value is finite (else
both are left as they were), writes the gain to ``K`` (>= n) and returns the a-priori residual
Y(k) - X_k^T theta_{k-1}. Rows are addressed by index, not by slicing, and ``work`` is scratch
space of at least :func:`work_size` (n) floats passed in: the hot loop of the batch kernel then
creates no array at all.

The engine's identification step (:func:`identify`: the prefilter, the regressors, the row
update of the flight's method, its trace bound) and the one dispatch from a method to its row
function (:func:`estimate`) are here too.
"""

from __future__ import annotations

import math

import numpy as np

from ._jit import jit, jit_inline
from .layout import FP, SF, SI
from .params import ESTIMATORS

# Layout of ``work`` for n parameters: three vectors of n, then matrices of n x n at
# 3 n + i n^2 (element (a, b) of matrix i at 3 n + i n^2 + a n + b).


@jit
def work_size(n: int) -> int:
    """Scratch floats a row update of ``n`` parameters needs."""
    return 3 * n + 4 * n * n


@jit
def _residual(theta: np.ndarray, r: int, n: int, x: np.ndarray, y: float) -> float:
    """Y(k) - X_k^T theta_{k-1} of row r."""
    acc = 0.0
    for i in range(n):
        acc += x[i] * theta[r, i]
    return y - acc


@jit
def _p_times_x(P: np.ndarray, r: int, n: int, x: np.ndarray, work: np.ndarray) -> float:
    """P x of row r into work[0:n]; returns x^T P x."""
    xPx = 0.0
    for i in range(n):
        acc = 0.0
        for j in range(n):
            acc += P[r, i, j] * x[j]
        work[i] = acc
        xPx += x[i] * acc
    return xPx


@jit
def _joseph(P: np.ndarray, r: int, n: int, x: np.ndarray, K: np.ndarray,
            work: np.ndarray) -> None:
    """(I - K x^T) P (I - K x^T)^T of row r into matrix 0 of ``work``, upper triangle (j >= i)
    only: the result is symmetric (P x must be in work[0:n]).

    The two products are evaluated as rank-one corrections of the factors, not expanded into
    P - K x'P - P x K' + ...: (I - K x^T) P = P - K (P x)^T exactly for a symmetric P, then
    M (I - K x^T)^T = M - (M x) K^T. Each equals its product for any K, which is what makes the
    Joseph form insensitive to rounding in K (the expanded sum of four terms is not: its error
    grows by 1/lambda per step and it loses definiteness).
    """
    J, Mx = 3 * n, n
    for i in range(n):
        # Row i of M = (I - K x^T) P, and (M x)_i.
        Ki = K[i]
        acc = 0.0
        for j in range(n):
            m = P[r, i, j] - Ki * work[j]
            work[J + i * n + j] = m
            acc += m * x[j]
        work[Mx + i] = acc
    for i in range(n):  # M (I - K x^T)^T = M - (M x) K^T, upper triangle
        Mxi = work[Mx + i]
        for j in range(i, n):
            work[J + i * n + j] -= Mxi * K[j]


@jit
def _accept(theta: np.ndarray, P: np.ndarray, r: int, n: int, work: np.ndarray, t_off: int,
            p_off: int, active: bool) -> bool:
    """Copy the new estimate (work[t_off:], and the upper triangle of work[p_off:] as n x n,
    mirrored) into row r when the row is active and every value is finite."""
    if not active:
        return False
    for i in range(n):
        if not np.isfinite(work[t_off + i]):
            return False
        for j in range(i, n):
            if not np.isfinite(work[p_off + i * n + j]):
                return False
    for i in range(n):
        theta[r, i] = work[t_off + i]
        for j in range(i, n):
            v = work[p_off + i * n + j]
            P[r, i, j] = v
            P[r, j, i] = v
    return True


@jit
def _rls(theta: np.ndarray, P: np.ndarray, r: int, n: int, x: np.ndarray, y: float,
         active: bool, forgetting: float, trace_max: float, K: np.ndarray,
         work: np.ndarray) -> tuple[float, bool]:
    """RLS (eqs. 18-19); returns the residual and whether the update was applied."""
    T, J = 2 * n, 3 * n
    residual = _residual(theta, r, n, x, y)
    inv = 1.0 / (forgetting + _p_times_x(P, r, n, x, work))  # 1 / (lambda + X^T P X)
    for i in range(n):
        K[i] = work[i] * inv  # eq. 19's gain
        work[T + i] = theta[r, i] + K[i] * residual  # eq. 19
    _joseph(P, r, n, x, K, work)
    inv_lam = 1.0 / forgetting
    trace = 0.0
    for i in range(n):
        for j in range(i, n):  # eq. 18, in place of the Joseph product (upper triangle)
            work[J + i * n + j] = work[J + i * n + j] * inv_lam + K[i] * K[j]
        trace += work[J + i * n + i]
    if trace > trace_max:
        scale = trace_max / max(trace, 1e-300)  # the windup bound under poor excitation
        for i in range(n * n):
            work[J + i] *= scale
    return residual, _accept(theta, P, r, n, work, T, J, active)


@jit
def rls_row(theta: np.ndarray, P: np.ndarray, r: int, n: int, x: np.ndarray, y: float,
            active: bool, forgetting: float, trace_max: float, K: np.ndarray,
            work: np.ndarray) -> float:
    """Plackett's RLS with forgetting lambda, true Joseph form and the bound trace(P) <= max."""
    return _rls(theta, P, r, n, x, y, active, forgetting, trace_max, K, work)[0]


@jit_inline
def _dot4(a0: float, a1: float, a2: float, a3: float, b0: float, b1: float, b2: float,
          b3: float) -> float:
    """a . b summed in index order from 0.0, as the loops of :func:`_rls` sum it."""
    return (((0.0 + a0 * b0) + a1 * b1) + a2 * b2) + a3 * b3


@jit_inline
def _joseph_entry(P: np.ndarray, r: int, i: int, j: int, Ki: float, Pxj: float) -> float:
    """Entry (i, j) of (I - K x^T) P: P_ij - K_i (P x)_j."""
    return P[r, i, j] - Ki * Pxj


@jit
def rls4_row(theta: np.ndarray, P: np.ndarray, r: int, x: np.ndarray, y: float, active: bool,
             forgetting: float, K: np.ndarray) -> float:
    """:func:`rls_row` for n = 4 without a trace bound, every intermediate a local value.

    The same operations in the same order as :func:`_rls` (so the same result), with nothing
    written to memory before the update is accepted: the compiler keeps the 4x4 update in
    registers instead of storing and reloading scratch space the state arrays might alias.
    """
    x0, x1, x2, x3 = x[0], x[1], x[2], x[3]
    residual = y - _dot4(x0, x1, x2, x3, theta[r, 0], theta[r, 1], theta[r, 2], theta[r, 3])
    Px = (_dot4(P[r, 0, 0], P[r, 0, 1], P[r, 0, 2], P[r, 0, 3], x0, x1, x2, x3),
          _dot4(P[r, 1, 0], P[r, 1, 1], P[r, 1, 2], P[r, 1, 3], x0, x1, x2, x3),
          _dot4(P[r, 2, 0], P[r, 2, 1], P[r, 2, 2], P[r, 2, 3], x0, x1, x2, x3),
          _dot4(P[r, 3, 0], P[r, 3, 1], P[r, 3, 2], P[r, 3, 3], x0, x1, x2, x3))
    inv = 1.0 / (forgetting + _dot4(x0, x1, x2, x3, Px[0], Px[1], Px[2], Px[3]))
    k = (Px[0] * inv, Px[1] * inv, Px[2] * inv, Px[3] * inv)  # eq. 19's gain
    t = (theta[r, 0] + k[0] * residual, theta[r, 1] + k[1] * residual,
         theta[r, 2] + k[2] * residual, theta[r, 3] + k[3] * residual)
    for i in range(4):
        K[i] = k[i]
    inv_lam = 1.0 / forgetting
    r0 = _updated_row(P, r, 0, k, Px, x0, x1, x2, x3, inv_lam)
    r1 = _updated_row(P, r, 1, k, Px, x0, x1, x2, x3, inv_lam)
    r2 = _updated_row(P, r, 2, k, Px, x0, x1, x2, x3, inv_lam)
    r3 = _updated_row(P, r, 3, k, Px, x0, x1, x2, x3, inv_lam)
    finite = True
    for v in (t[0], t[1], t[2], t[3], r0[0], r0[1], r0[2], r0[3], r1[1], r1[2], r1[3], r2[2],
              r2[3], r3[3]):
        finite = finite and math.isfinite(v)
    if not (active and finite):
        return residual
    for i in range(4):
        theta[r, i] = t[i]
    P[r, 0, 0], P[r, 1, 1], P[r, 2, 2], P[r, 3, 3] = r0[0], r1[1], r2[2], r3[3]
    P[r, 0, 1] = P[r, 1, 0] = r0[1]
    P[r, 0, 2] = P[r, 2, 0] = r0[2]
    P[r, 0, 3] = P[r, 3, 0] = r0[3]
    P[r, 1, 2] = P[r, 2, 1] = r1[2]
    P[r, 1, 3] = P[r, 3, 1] = r1[3]
    P[r, 2, 3] = P[r, 3, 2] = r2[3]
    return residual


@jit_inline
def _updated_row(P: np.ndarray, r: int, i: int, k: tuple, Px: tuple, x0: float, x1: float,
                 x2: float, x3: float, inv_lam: float) -> tuple:
    """Row i of (I - K x^T) P (I - K x^T)^T / lambda + K K^T (entries j >= i are the result):
    M = (I - K x^T) P row by row, then M - (M x) K^T, as :func:`_joseph` evaluates them."""
    m0 = _joseph_entry(P, r, i, 0, k[i], Px[0])
    m1 = _joseph_entry(P, r, i, 1, k[i], Px[1])
    m2 = _joseph_entry(P, r, i, 2, k[i], Px[2])
    m3 = _joseph_entry(P, r, i, 3, k[i], Px[3])
    mx = _dot4(m0, m1, m2, m3, x0, x1, x2, x3)
    return ((m0 - mx * k[0]) * inv_lam + k[i] * k[0], (m1 - mx * k[1]) * inv_lam + k[i] * k[1],
            (m2 - mx * k[2]) * inv_lam + k[i] * k[2], (m3 - mx * k[3]) * inv_lam + k[i] * k[3])


@jit
def rls_update_inplace(theta: np.ndarray, P: np.ndarray, x: np.ndarray, y: float,
                       forgetting: float, trace_max: float, K: np.ndarray) -> tuple[float, bool]:
    """One RLS update of ``theta`` (n,) and ``P`` (n, n) in place; the gain goes to ``K`` (n,).

    Returns the a-priori residual and whether the update was applied (a non-finite result is
    rejected, leaving ``theta`` and ``P`` untouched). The update behind PlackettRLS.
    """
    n = theta.shape[0]
    return _rls(theta.reshape((1, n)), P.reshape((1, n, n)), 0, n, x, y, True, forgetting,
                trace_max, K, np.empty(work_size(n)))


@jit
def kalman_row(theta: np.ndarray, P: np.ndarray, r: int, n: int, x: np.ndarray, y: float,
               active: bool, Q: np.ndarray, R: float, K: np.ndarray, work: np.ndarray) -> float:
    """Kalman filter for random-walk parameters: Joseph measurement update, then P + Q (n,)."""
    T, J = 2 * n, 3 * n
    residual = _residual(theta, r, n, x, y)  # innovation
    inv = 1.0 / (R + _p_times_x(P, r, n, x, work))  # 1 / S, S = R + X^T P X
    for i in range(n):
        K[i] = work[i] * inv
        work[T + i] = theta[r, i] + K[i] * residual
    _joseph(P, r, n, x, K, work)
    for i in range(n):
        for j in range(i, n):  # Joseph form with R (upper triangle)
            work[J + i * n + j] += R * (K[i] * K[j])
        work[J + i * n + i] += Q[i]  # time update: + Q
    _accept(theta, P, r, n, work, T, J, active)
    return residual


@jit
def efra_row(theta: np.ndarray, P: np.ndarray, r: int, n: int, x: np.ndarray, y: float,
             active: bool, forgetting: float, alpha: float, beta: float, delta: float,
             K: np.ndarray, work: np.ndarray) -> float:
    """EFRA: P/lambda - alpha P X X^T P / (1 + X^T P X) + beta I - delta P^2."""
    T, raw, Pn = 2 * n, 3 * n, 3 * n + n * n
    residual = _residual(theta, r, n, x, y)
    denom = 1.0 + _p_times_x(P, r, n, x, work)
    for i in range(n):
        K[i] = alpha * work[i] / denom
        work[T + i] = theta[r, i] + K[i] * residual
    for i in range(n):
        for j in range(n):
            PP = 0.0
            for k in range(n):
                PP += P[r, i, k] * P[r, k, j]
            work[raw + i * n + j] = ((P[r, i, j] / forgetting - K[i] * work[j])
                                     + (beta if i == j else 0.0)) - delta * PP
    for i in range(n):
        for j in range(n):
            work[Pn + i * n + j] = 0.5 * (work[raw + i * n + j] + work[raw + j * n + i])
    _accept(theta, P, r, n, work, T, Pn, active)
    return residual


@jit
def nlms_row(theta: np.ndarray, P: np.ndarray, r: int, n: int, x: np.ndarray, y: float,
             active: bool, mu: float, eps: float, K: np.ndarray, work: np.ndarray) -> float:
    """Normalised gradient: theta += mu X e / (eps + X^T X); P is the step matrix."""
    T, Pn = 2 * n, 3 * n
    residual = _residual(theta, r, n, x, y)
    xx = 0.0
    for i in range(n):
        xx += x[i] * x[i]
    step = mu / (eps + xx)
    for i in range(n):
        K[i] = step * x[i]
        work[T + i] = theta[r, i] + K[i] * residual
        for j in range(n):
            work[Pn + i * n + j] = step if i == j else 0.0
    _accept(theta, P, r, n, work, T, Pn, active)
    return residual


@jit
def _cholesky(A: np.ndarray, L: np.ndarray, n: int) -> bool:
    """Lower Cholesky factor of the symmetric n x n A into L; False when A is not positive
    definite."""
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


@jit
def _positive_definite(P: np.ndarray, r: int, n: int, work: np.ndarray) -> bool:
    """Whether row r of P is positive definite: the pivots of its LDL^T factorisation are > 0
    (the test a Cholesky factorisation makes, without its square roots)."""
    for j in range(n):
        d = P[r, j, j]
        for k in range(j):
            d -= work[j * n + k] * work[j * n + k] * work[n * n + k]
        if not d > 0.0:  # also catches NaN
            return False
        work[n * n + j] = d
        inv = 1.0 / d
        for i in range(j + 1, n):
            s = P[r, i, j]
            for k in range(j):
                s -= work[i * n + k] * work[j * n + k] * work[n * n + k]
            work[i * n + j] = s * inv
    return True


@jit
def window_row(theta: np.ndarray, P: np.ndarray, r: int, n: int, x: np.ndarray, y: float,
               active: bool, bx: np.ndarray, by: np.ndarray, N: int, pos: int,
               theta_prior: np.ndarray, p0: float, K: np.ndarray,
               work: np.ndarray) -> tuple[float, int]:
    """Sliding-window least squares over the first N stored samples of row r, ``bx`` (rows,
    >= N, >= n) and ``by`` (rows, >= N); ``theta_prior`` (n,).

    theta = (sum X X^T + I/p0)^-1 (sum X y + theta_prior/p0), solved by Cholesky from the
    stored samples every step (no downdating, so no rounding accumulates); P is the inverse.
    Returns the residual and the next write slot.
    """
    rhs, T = 0, 2 * n
    info = work[3 * n:3 * n + n * n].reshape((n, n))
    L = work[3 * n + n * n:3 * n + 2 * n * n].reshape((n, n))
    Li = work[3 * n + 2 * n * n:3 * n + 3 * n * n].reshape((n, n))
    Pn = 3 * n + 3 * n * n
    residual = _residual(theta, r, n, x, y)
    if active:
        for i in range(n):
            bx[r, pos, i] = x[i]  # the newest sample overwrites the oldest
        by[r, pos] = y
        pos = (pos + 1) % N
    for i in range(n):
        for j in range(i, n):
            acc = 0.0
            for s in range(N):
                acc += bx[r, s, i] * bx[r, s, j]
            info[i, j] = acc + (1.0 / p0 if i == j else 0.0)
            info[j, i] = info[i, j]
        acc = 0.0
        for s in range(N):
            acc += bx[r, s, i] * by[r, s]
        work[rhs + i] = acc + theta_prior[i] / p0
    if _cholesky(info, L, n):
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
                work[Pn + i * n + j] = acc
                work[Pn + j * n + i] = acc
        for i in range(n):
            acc = 0.0
            for j in range(n):
                acc += work[Pn + i * n + j] * work[rhs + j]
            work[T + i] = acc
    else:
        for i in range(n):
            work[T + i] = np.nan
            for j in range(n):
                work[Pn + i * n + j] = np.nan
    for i in range(n):
        acc = 0.0
        for j in range(n):
            acc += work[Pn + i * n + j] * x[j]
        K[i] = acc
    _accept(theta, P, r, n, work, T, Pn, active)
    return residual, pos


@jit
def _over(P: np.ndarray, r: int, n: int, trace_max: float, p_min: float) -> bool:
    """Whether row r's trace passes the bound or its smallest diagonal entry the floor."""
    trace = 0.0
    low = P[r, 0, 0]
    for i in range(n):
        v = P[r, i, i]
        trace += v
        if np.isnan(v) or v < low:  # the smallest diagonal entry; NaN wins, as in numpy
            low = v
    return trace > trace_max or (p_min > 0.0 and low < p_min * n)


@jit
def bound_trace_rows(P: np.ndarray, n: int, trace_max: float, p_min: float,
                     work: np.ndarray) -> None:
    """The windup bound of exponential forgetting over the rows of ``P`` (first n x n), in place.

    See :func:`sim_core.estimator.bound_trace`: rows whose trace passes ``trace_max`` (or whose
    diagonal falls below ``p_min`` n) have every eigenvalue above trace_max / (2 n) put back to
    it and every one below ``p_min`` raised to it; a row that is not positive definite sends
    every row through the same repair.
    """
    c = P.shape[0]
    n_over = 0
    for r in range(c):
        n_over += _over(P, r, n, trace_max, p_min)
    every = False
    if p_min > 0.0 and n_over < c:
        # Rounding at a condition number near 1/eps can leave a tiny negative eigenvalue that
        # no diagonal shows; a factorisation is the cheap test of definiteness.
        for r in range(c):
            if not _positive_definite(P, r, n, work):
                every = True
                break
    if n_over == 0 and not every:
        return
    level = trace_max / (2 * n)
    for r in range(c):
        if not every and not _over(P, r, n, trace_max, p_min):
            continue
        w, V = np.linalg.eigh(np.ascontiguousarray(P[r, :n, :n]))
        for k in range(n):
            w[k] = level if w[k] > level else max(w[k], p_min)
        for i in range(n):
            for j in range(n):
                acc = 0.0
                for k in range(n):
                    acc += V[i, k] * w[k] * V[j, k]
                work[i * n + j] = acc
        for i in range(n):
            for j in range(n):
                P[r, i, j] = 0.5 * (work[i * n + j] + work[j * n + i])  # symmetric to the bit


# One entry for the recursive estimators, so that callers pick the method by a code: ``par``
# holds (forgetting, trace_max, alpha, beta, delta, mu, eps), ``Q`` (n,) and ``R`` the Kalman
# filter's random walk and equation-error variance.
ROW_RLS, ROW_KALMAN, ROW_EFRA, ROW_NLMS = 0, 1, 2, 3
N_ROW_PAR = 7


@jit
def update_row(kind: int, theta: np.ndarray, P: np.ndarray, r: int, n: int, x: np.ndarray,
               y: float, active: bool, par: np.ndarray, Q: np.ndarray, R: float, K: np.ndarray,
               work: np.ndarray) -> float:
    """The row update of method ``kind`` (one of the ``ROW_*`` codes); returns the residual.

    (Copies compiled for n = 4 and n = 2 with unrolled loops ran about 1.7 times faster in the
    batch kernel but more than doubled its compile time, past the 30 s a first start may take.
    The kernel calls :func:`rls_row` and :func:`bound_trace_rows` with a constant n = 4 for the
    paper's arx4 RLS alone, which LLVM unrolls for about 2 s of compile.)
    """
    if kind == ROW_RLS:
        return rls_row(theta, P, r, n, x, y, active, par[0], par[1], K, work)
    if kind == ROW_KALMAN:
        return kalman_row(theta, P, r, n, x, y, active, Q, R, K, work)
    if kind == ROW_EFRA:
        return efra_row(theta, P, r, n, x, y, active, par[0], par[2], par[3], par[4], K, work)
    return nlms_row(theta, P, r, n, x, y, active, par[5], par[6], K, work)


@jit
def update_rows(kind: int, theta: np.ndarray, P: np.ndarray, X: np.ndarray, y: np.ndarray,
                active: np.ndarray, par: np.ndarray, Q: np.ndarray, R: np.ndarray,
                K: np.ndarray, residual: np.ndarray) -> None:
    """:func:`update_row` over the leading axis: theta (c, n), P (c, n, n), X (c, n), y (c,),
    active (c,), Q (c, n), R (c,); K (c, n) and residual (c,) are written."""
    n = theta.shape[1]
    work = np.empty(work_size(n))
    for r in range(theta.shape[0]):
        residual[r] = update_row(kind, theta, P, r, n, X[r], y[r], active[r], par, Q[r], R[r],
                                 K[r], work)


@jit
def window_rows(theta: np.ndarray, P: np.ndarray, X: np.ndarray, y: np.ndarray,
                active: np.ndarray, bx: np.ndarray, by: np.ndarray, pos: np.ndarray,
                theta_prior: np.ndarray, p0: float, K: np.ndarray, residual: np.ndarray) -> None:
    """:func:`window_row` over the leading axis; ``bx`` (c, N, n), ``by`` (c, N) and ``pos`` (c,)
    are updated in place."""
    n = theta.shape[1]
    work = np.empty(work_size(n))
    for r in range(theta.shape[0]):
        residual[r], pos[r] = window_row(theta, P, r, n, X[r], y[r], active[r], bx, by,
                                         by.shape[1], pos[r], theta_prior[r], p0, K[r], work)


@jit
def bound_trace_batch(P: np.ndarray, trace_max: float, p_min: float) -> None:
    """:func:`bound_trace_rows` over a whole (c, n, n) stack, with its own scratch space."""
    n = P.shape[1]
    bound_trace_rows(P, n, trace_max, p_min, np.empty(work_size(n)))


# ------------------------------------------------------------------------------------------------
# The engine's identification step: one dispatch from a method (its index in ESTIMATORS) to its
# row function.
# ------------------------------------------------------------------------------------------------
RLS, FORGETTING, EFRA, KALMAN, WINDOW, NLMS = (ESTIMATORS.index(k) for k in (
    "rls", "forgetting", "efra", "kalman", "window", "nlms"))
#: The methods whose covariance gets the trace bound after each update: the windup bound on
#: unexcited directions (it binds under forgetting and for the Kalman filter's random walk) and
#: a floor far below any variance the data can produce, against rounding.
TRACE_BOUNDED: frozenset[str] = frozenset({"rls", "forgetting", "kalman"})
_BOUNDED = tuple(k in TRACE_BOUNDED for k in ESTIMATORS)
NLMS_EPS = 1e-9  # the NLMS step's regularisation of X^T X


@jit_inline
def estimate(kind: int, theta: np.ndarray, P: np.ndarray, c: int, n: int, x: np.ndarray,
             y: float, active: bool, fp: np.ndarray, sf: np.ndarray, si: np.ndarray,
             bx: np.ndarray, by: np.ndarray, length: int, K: np.ndarray,
             work: np.ndarray) -> float:
    """Row ``c``'s update by method ``kind`` (an index of ``ESTIMATORS``) with the flight's
    parameters ``fp``; returns the residual.

    The sliding window (``length`` samples in ``bx``, ``by``) takes its prior from the flight's
    state ``sf`` and keeps its write slot in its flags ``si``.
    """
    if kind == WINDOW:
        prior = sf[SF.prior + 4 * c:SF.prior + 4 * c + n]
        res, si[SI.window_pos + c] = window_row(theta, P, c, n, x, y, active, bx, by, length,
                                                si[SI.window_pos + c], prior, fp[FP.p0], K, work)
        return res
    if kind in (RLS, FORGETTING):
        lam = 1.0 if kind == RLS else fp[FP.forgetting]
        if n == 4:  # the paper's case, in registers
            return rls4_row(theta, P, c, x, y, active, lam, K)
        return rls_row(theta, P, c, n, x, y, active, lam, np.inf, K, work)
    if kind == KALMAN:
        return kalman_row(theta, P, c, n, x, y, active, fp[FP.kalman_q:FP.kalman_q + n],
                          fp[FP.kalman_r + c], K, work)
    if kind == EFRA:
        return efra_row(theta, P, c, n, x, y, active, fp[FP.forgetting], fp[FP.efra_alpha],
                        fp[FP.efra_beta], fp[FP.efra_delta], K, work)
    return nlms_row(theta, P, c, n, x, y, active, fp[FP.nlms_step], NLMS_EPS, K, work)


@jit_inline
def prefilter(fp: np.ndarray, sf: np.ndarray, i: int, v: float) -> float:
    """One step of the identification prefilter (second order, transposed direct form II,
    ``fp``'s (b0, b1, b2, a1, a2)) of signal ``i`` (the 4 outputs, then the 4 inputs), its
    states in ``sf``."""
    f, z1, z2 = FP.prefilter, SF.pf_z1 + i, SF.pf_z2 + i
    out = fp[f] * v + sf[z1]
    sf[z1] = fp[f + 1] * v - fp[f + 3] * out + sf[z2]
    sf[z2] = fp[f + 2] * v - fp[f + 4] * out
    return out


@jit_inline
def prefilter_start(fp: np.ndarray, sf: np.ndarray, i: int, v: float) -> None:
    """Signal ``i``'s prefilter states at rest at the value ``v`` (a unit DC gain)."""
    sf[SF.pf_z1 + i] = v * (1.0 - fp[FP.prefilter])
    sf[SF.pf_z2 + i] = v * (fp[FP.prefilter + 2] - fp[FP.prefilter + 4])


@jit_inline
def regression(sf: np.ndarray, c: int, n: int, b0: float, y: float, x: np.ndarray) -> float:
    """Channel ``c``'s normalised regressor into ``x`` and its target.

    The flight's ``regressors`` hold (y(k-1), y(k-2), u(k-1), u(k-2)) per channel. arx4 (n = 4)
    regresses y(k) on all four, the inputs scaled by b0 (theta = (-a1, -a2, b1/b0, b2/b0));
    known-a (n = 2) regresses y(k) - 2 y(k-1) + y(k-2) on the inputs alone.
    """
    X = SF.regressors + 4 * c
    if n == 4:
        x[0], x[1] = sf[X], sf[X + 1]
        x[2], x[3] = sf[X + 2] * b0, sf[X + 3] * b0
        return y
    x[0], x[1] = sf[X + 2] * b0, sf[X + 3] * b0
    return y - 2.0 * sf[X] + sf[X + 1]


@jit_inline
def physical(theta: np.ndarray, c: int, n: int, b0: float, out: np.ndarray, o: int) -> None:
    """Channel ``c``'s physical (-a1, -a2, b1, b2) from the normalised estimate into
    ``out[o:o + 4]``."""
    if n == 4:
        out[o], out[o + 1] = theta[c, 0], theta[c, 1]
        out[o + 2], out[o + 3] = theta[c, 2] * b0, theta[c, 3] * b0
    else:
        out[o], out[o + 1] = 2.0, -1.0
        out[o + 2], out[o + 3] = theta[c, 0] * b0, theta[c, 1] * b0


@jit_inline
def bound(kind: int, P: np.ndarray, n: int, fp: np.ndarray, work: np.ndarray) -> None:
    """The trace bound of the methods in :data:`TRACE_BOUNDED`, on every channel."""
    if _BOUNDED[kind]:
        if n == 4:  # a constant n again, for the same reason
            bound_trace_rows(P, 4, fp[FP.trace_max], fp[FP.trace_min], work)
        else:
            bound_trace_rows(P, n, fp[FP.trace_max], fp[FP.trace_min], work)
