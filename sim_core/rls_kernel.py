"""The compiled single-channel update behind :class:`sim_core.estimator.PlackettRLS`.

The maths is :func:`sim_core.estimator.rls_step` (eqs. 18-19, true Joseph form, trace bound) for a
leading axis of one, written as loops that numba compiles once (cached on disk). A 4-parameter
update then costs about 1 us instead of about 20 us of numpy calls on 4x4 arrays. The numpy
batch function stays the reference: a test holds this kernel to it.
"""

from __future__ import annotations

import numpy as np
from numba import njit


@njit(cache=True)
def rls_update_inplace(theta: np.ndarray, P: np.ndarray, x: np.ndarray, y: float,
                       forgetting: float, trace_max: float, K: np.ndarray) -> tuple[float, bool]:
    """One RLS update of ``theta`` (n,) and ``P`` (n, n) in place; the gain goes to ``K`` (n,).

    Returns the a-priori residual and whether the update was applied (a non-finite result is
    rejected, leaving ``theta`` and ``P`` untouched).
    """
    n = theta.shape[0]
    residual = y  # Y(k) - X_k^T theta_{k-1}
    for i in range(n):
        residual -= x[i] * theta[i]
    Px = np.empty(n)  # P_{k-1} X_k
    denom = forgetting  # lambda + X_k^T P_{k-1} X_k
    for i in range(n):
        acc = 0.0
        for j in range(n):
            acc += P[i, j] * x[j]
        Px[i] = acc
        denom += x[i] * acc
    for i in range(n):
        K[i] = Px[i] / denom  # eq. 19's gain
    # The products are formed in full: the same matrix written as rank-one corrections,
    # P - K (P X)^T - ..., is algebraically equal but loses definiteness to rounding.
    A = np.empty((n, n))  # I - K X^T
    for i in range(n):
        for j in range(n):
            A[i, j] = (1.0 if i == j else 0.0) - K[i] * x[j]
    AP = np.empty((n, n))  # (I - K X^T) P
    for i in range(n):
        for j in range(n):
            acc = 0.0
            for k in range(n):
                acc += A[i, k] * P[k, j]
            AP[i, j] = acc
    P_new = np.empty((n, n))  # eq. 18: (I - K X^T) P (I - K X^T)^T / lambda + K K^T
    trace = 0.0
    for i in range(n):
        for j in range(n):
            acc = 0.0
            for k in range(n):
                acc += AP[i, k] * A[j, k]
            P_new[i, j] = acc / forgetting + K[i] * K[j]
        trace += P_new[i, i]
    scale = trace_max / trace if trace > trace_max else 1.0
    ok = np.isfinite(trace) and np.isfinite(residual)
    for i in range(n):
        ok = ok and np.isfinite(theta[i] + K[i] * residual)
    if not ok:
        return residual, False
    for i in range(n):
        theta[i] += K[i] * residual  # eq. 19
        for j in range(n):
            # Symmetric to the last bit: rounding in the two products is not.
            P[i, j] = 0.5 * (P_new[i, j] + P_new[j, i]) * scale
    return residual, True
