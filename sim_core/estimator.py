"""Plackett's recursive least squares (eqs. 14-19), one 4-parameter ARX model per channel.

The ARX model of eq. 14, y(k) = -a1 y(k-1) - a2 y(k-2) + b1 u(k-1) + b2 u(k-2), is written
y(k) = X^T theta (eq. 15) with theta = (-a1, -a2, b1, b2) and X = (y(k-1), y(k-2), u(k-1), u(k-2)).

Closed-loop data from a marginally stable plant is hard on RLS, so the covariance update uses the
expanded Joseph form (symmetric by construction, algebraically eq. 18), is bounded in trace when
forgetting < 1, and an update that would produce a non-finite value is rejected whole.
"""

from __future__ import annotations

import math

import numpy as np


def rls_update(
    theta: np.ndarray,
    P: np.ndarray,
    x: np.ndarray,
    y: float,
    forgetting: float = 1.0,
    trace_max: float = np.inf,
) -> tuple[np.ndarray, np.ndarray, np.ndarray, float, bool]:
    """One Plackett update, the pure-function form and the reference for :func:`rls_update_batch`.

    Parameters
    ----------
    theta : numpy.ndarray, shape (n,)
        Previous estimate theta_{k-1}.
    P : numpy.ndarray, shape (n, n)
        Previous covariance P_{k-1}.
    x : numpy.ndarray, shape (n,)
        Regressor X_k.
    y : float
        Measured output Y(k).
    forgetting : float
        Exponential forgetting factor lambda in (0, 1]; 1 is the paper's algorithm.
    trace_max : float
        Upper bound on trace(P); the covariance is scaled down to it if it grows past it.

    Returns
    -------
    theta, P, gain, residual, accepted
        The new estimate and covariance (the old ones if the update was rejected), the gain
        vector, the a-priori residual Y(k) - X^T theta_{k-1}, and whether the update was applied.

    Notes
    -----
    Products are written as element-wise multiplications summed over the last axis, the same
    operations in the same order as the batched fast path, so the two agree to the last bit.
    """
    residual = float(y - (x * theta).sum())  # Y(k) - X_k^T theta_{k-1}
    Px = (P * x).sum(axis=1)  # P_{k-1} X_k
    denom = forgetting + float((x * Px).sum())  # lambda + X_k^T P_{k-1} X_k
    gain = Px / denom  # eq. 19's gain
    theta_new = theta + gain * residual  # eq. 19
    # Eq. 18 in Joseph form, (I - K X^T) P (I - K X^T)^T + lambda K K^T, expanded: symmetric by
    # construction, and it does not lose positive definiteness to rounding as P - K X^T P can.
    KPx = gain[:, None] * Px[None, :]
    P_new = (P - KPx - KPx.T + denom * (gain[:, None] * gain[None, :])) / forgetting
    trace = float(np.trace(P_new))
    if trace > trace_max:
        P_new = P_new * (trace_max / trace)
    if not (np.isfinite(theta_new.sum()) and np.isfinite(P_new.sum())):
        return theta, P, gain, residual, False
    return theta_new, P_new, gain, residual, True


def rls_update_batch(
    theta: np.ndarray,
    P: np.ndarray,
    X: np.ndarray,
    y: np.ndarray,
    active: np.ndarray,
    forgetting: float = 1.0,
    trace_max: float = np.inf,
) -> tuple[np.ndarray, np.ndarray]:
    """:func:`rls_update` for several independent channels at once (the simulation's fast path).

    Parameters
    ----------
    theta : numpy.ndarray, shape (c, n)
    P : numpy.ndarray, shape (c, n, n)
    X : numpy.ndarray, shape (c, n)
    y : numpy.ndarray, shape (c,)
    active : numpy.ndarray of bool, shape (c,)
        Channels to update; the others keep their estimate (frozen).

    Returns
    -------
    theta, P
        New arrays; a channel whose update is rejected or inactive is returned unchanged.
    """
    residual = y - (X * theta).sum(axis=1)  # Y(k) - X_k^T theta_{k-1}
    Px = (P * X[:, None, :]).sum(axis=2)  # P_{k-1} X_k
    denom = forgetting + (X * Px).sum(axis=1)  # lambda + X_k^T P_{k-1} X_k
    gain = Px / denom[:, None]  # eq. 19's gain
    theta_new = theta + gain * residual[:, None]  # eq. 19
    KPx = gain[:, :, None] * Px[:, None, :]
    KK = gain[:, :, None] * gain[:, None, :]
    P_new = (P - KPx - KPx.transpose(0, 2, 1) + denom[:, None, None] * KK) / forgetting  # eq. 18
    if trace_max < np.inf:
        trace = np.trace(P_new, axis1=1, axis2=2)
        over = trace > trace_max
        if over.any():
            P_new[over] = P_new[over] * (trace_max / trace[over])[:, None, None]
    if np.isfinite(theta_new.sum() + P_new.sum()):
        ok = active  # the common case: one check for every channel
    else:
        ok = active & np.isfinite(theta_new.sum(axis=1)) & np.isfinite(P_new.sum(axis=(1, 2)))
    if ok.all():
        return theta_new, P_new
    return np.where(ok[:, None], theta_new, theta), np.where(ok[:, None, None], P_new, P)


class PlackettRLS:
    """Plackett's recursive least squares estimator (eqs. 18-19).

    Parameters
    ----------
    n_params : int
        Number of parameters (4 for the ARX model of eq. 14).
    p0 : float
        Initial covariance P_0 = p0 I ("large positive numbers on the leading diagonal").
    theta0 : array_like, optional
        Initial estimate; zeros if omitted.
    forgetting : float
        Forgetting factor lambda; 1.0 is the paper's algorithm.
    trace_max : float, optional
        Bound on trace(P); defaults to ``n_params * p0`` so forgetting cannot wind P up.

    Attributes
    ----------
    theta : numpy.ndarray, shape (n_params,)
    P : numpy.ndarray, shape (n_params, n_params)
    gain : numpy.ndarray, shape (n_params,)
        Gain of the last update.
    residual : float
        A-priori residual of the last update.
    n_updates, n_rejected, n_frozen : int
    """

    def __init__(
        self,
        n_params: int,
        *,
        p0: float = 1e6,
        theta0: np.ndarray | None = None,
        forgetting: float = 1.0,
        trace_max: float | None = None,
    ) -> None:
        if n_params < 1:
            raise ValueError("n_params: must be at least 1")
        if not 0.0 < forgetting <= 1.0:
            raise ValueError("forgetting: must be in (0, 1]")
        if not p0 > 0.0:
            raise ValueError("p0: must be positive")
        self.n_params = n_params
        self.forgetting = float(forgetting)
        self.trace_max = float(n_params * p0 if trace_max is None else trace_max)
        self.theta = (
            np.zeros(n_params) if theta0 is None else np.asarray(theta0, dtype=float).copy()
        )
        if self.theta.shape != (n_params,):
            raise ValueError(f"theta0: must have shape ({n_params},)")
        self.P = p0 * np.eye(n_params)
        self.gain = np.zeros(n_params)
        self.residual = 0.0
        self.n_updates = 0
        self.n_rejected = 0
        self.n_frozen = 0

    def update(self, x: np.ndarray, y: float, *, frozen: bool = False) -> np.ndarray:
        """Take one sample; return a copy of the new theta.

        With ``frozen`` (actuators saturated, ground contact) the sample is not used: the data no
        longer follow the linear model, and feeding them would corrupt the estimate.
        """
        x = np.asarray(x, dtype=float)
        if frozen:
            self.residual = float(y - x @ self.theta)
            self.n_frozen += 1
            return self.theta.copy()
        self.theta, self.P, self.gain, self.residual, ok = rls_update(
            self.theta, self.P, x, float(y), self.forgetting, self.trace_max
        )
        self.n_updates += ok
        self.n_rejected += not ok
        return self.theta.copy()


class Prefilter:
    """Second-order Butterworth low-pass applied alike to a channel's output and input data.

    Filtering y and u with the same L(q) leaves the ARX relation A (L y) = B (L u) + L e intact,
    while it removes the high-frequency sensor noise that the second difference in eq. 14 would
    otherwise amplify into a large equation error correlated with the regressors (the bias of
    least squares on noisy closed-loop data). A cutoff of 0 passes the data through unchanged,
    the paper's raw algorithm.

    Parameters
    ----------
    cutoff_radps : float
        Cut-off angular frequency; 0 disables the filter.
    T_s : float
        Sample time.
    shape : tuple of int
        Shape of the signal array filtered at each call.
    """

    def __init__(self, cutoff_radps: float, T_s: float, shape: tuple[int, ...]) -> None:
        self.enabled = cutoff_radps > 0.0
        self.shape = shape
        self.z1 = np.zeros(shape)
        self.z2 = np.zeros(shape)
        self.started = False
        if not self.enabled:
            return
        # Bilinear transform with pre-warping of H(s) = wc^2 / (s^2 + sqrt(2) wc s + wc^2).
        k = math.tan(cutoff_radps * T_s / 2.0)
        norm = 1.0 / (1.0 + math.sqrt(2.0) * k + k * k)
        self.b0 = k * k * norm
        self.b1 = 2.0 * self.b0
        self.b2 = self.b0
        self.a1 = 2.0 * (k * k - 1.0) * norm
        self.a2 = (1.0 - math.sqrt(2.0) * k + k * k) * norm

    def __call__(self, v: np.ndarray) -> np.ndarray:
        """Filter one sample of every signal (transposed direct form II)."""
        if not self.enabled:
            return v
        if not self.started:
            # Start in steady state at the first sample, so a non-zero start is not a step.
            self.z1 = v * (1.0 - self.b0)
            self.z2 = v * (self.b2 - self.a2)
            self.started = True
        out = self.b0 * v + self.z1
        self.z1 = self.b1 * v - self.a1 * out + self.z2
        self.z2 = self.b2 * v - self.a2 * out
        return out
