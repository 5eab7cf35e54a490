"""The estimator family: pure functions over arrays with a leading axis, and the paper's RLS class.

The ARX model of eq. 14, y(k) = -a1 y(k-1) - a2 y(k-2) + b1 u(k-1) + b2 u(k-2), is written
y(k) = X^T theta (eq. 15) with theta = (-a1, -a2, b1, b2) and X = (y(k-1), y(k-2), u(k-1), u(k-2)).

Every ``*_step`` function takes ``theta`` of shape (c, n), ``P`` (c, n, n), regressors ``X`` (c, n),
outputs ``y`` (c,) and an ``active`` mask (c,), and returns an :class:`Step` with the new
``theta`` and ``P``, the ``gain`` (c, n) and the a-priori ``residual`` (c,). The leading axis is
whatever the caller batches: the four channels of one flight, or channels of many flights. An
inactive channel (frozen: saturation, ground contact) and a channel whose update would produce a
non-finite value keep their estimate and covariance.

Numerics. The covariance update is the true Joseph form (I - K X^T) P (I - K X^T)^T / lambda
+ K K^T: a congruence of a positive definite P plus a positive semi-definite term, so rounding
cannot take it indefinite, whatever lambda. The expanded form P - K X^T P - P X K^T + ... is
algebraically the same, but its rounding error is amplified by 1/lambda every step and P went
indefinite after ~1500 updates at lambda = 0.98. Bounds: exponential forgetting keeps trace(P)
below ``trace_max`` (scaled down when it would grow past it, the windup under poor excitation);
EFRA bounds P from both sides by construction; the Kalman filter's P is bounded below by Q.
"""

from __future__ import annotations

import math
from typing import NamedTuple

import numpy as np

from . import estimator_rows as rows
from .estimator_rows import TRACE_BOUNDED
from .params import EstimatorParams


class Step(NamedTuple):
    """The result of one estimator update over the leading axis."""

    theta: np.ndarray  # (c, n) new estimate
    P: np.ndarray  # (c, n, n) new covariance (for NLMS: its step matrix)
    gain: np.ndarray  # (c, n) K
    residual: np.ndarray  # (c,) a-priori residual Y(k) - X_k^T theta_{k-1}



def _prepare(theta: np.ndarray, P: np.ndarray, X: np.ndarray, y: np.ndarray,
             active: np.ndarray) -> tuple[np.ndarray, ...]:
    """Fresh float copies of theta and P (updated in place), contiguous inputs, gain and residual
    buffers: the arguments of the compiled row functions."""
    th = np.array(theta, dtype=float)
    Pn = np.array(P, dtype=float)
    c = th.shape[0]
    X = np.ascontiguousarray(X, dtype=float)
    y = np.ascontiguousarray(np.broadcast_to(np.asarray(y, dtype=float), (c,)))
    act = np.ascontiguousarray(np.broadcast_to(np.asarray(active, dtype=bool), (c,)))
    return th, Pn, X, y, act, np.zeros_like(th), np.zeros(c)


def _update(kind: str, theta: np.ndarray, P: np.ndarray, X: np.ndarray, y: np.ndarray,
            active: np.ndarray, Q: np.ndarray | float = 0.0, R: np.ndarray | float = 1.0,
            **par: float) -> Step:
    """One update of a recursive estimator over the leading axis, by the compiled row maths."""
    th, Pn, X, y, act, K, res = _prepare(theta, P, X, y, active)
    c, n = th.shape
    values = {"forgetting": 1.0, "trace_max": math.inf, "alpha": 0.0, "beta": 0.0,
              "delta": 0.0, "mu": 0.0, "eps": 0.0} | par
    code = {"rls": rows.ROW_RLS, "kalman": rows.ROW_KALMAN, "efra": rows.ROW_EFRA,
            "nlms": rows.ROW_NLMS}[kind]
    rows.update_rows(code, th, Pn, X, y, act, np.array([float(v) for v in values.values()]),
                     np.ascontiguousarray(np.broadcast_to(np.asarray(Q, dtype=float), (c, n))),
                     np.ascontiguousarray(np.broadcast_to(np.asarray(R, dtype=float), (c,))),
                     K, res)
    return Step(th, Pn, K, res)


_EYE = {n: np.eye(n) for n in range(1, 9)}


def _joseph(P: np.ndarray, X: np.ndarray, K: np.ndarray) -> np.ndarray:
    """(I - K X^T) P (I - K X^T)^T over the leading axis."""
    n = P.shape[-1]
    eye = _EYE[n] if n in _EYE else np.eye(n)
    A = eye - K[:, :, None] * X[:, None, :]  # I - K X^T
    return A @ P @ A.transpose(0, 2, 1)


def rls_step(
    theta: np.ndarray,
    P: np.ndarray,
    X: np.ndarray,
    y: np.ndarray,
    active: np.ndarray,
    forgetting: float = 1.0,
    trace_max: float = math.inf,
) -> Step:
    """Plackett's RLS (eqs. 18-19) with exponential forgetting lambda, true Joseph form.

    ``forgetting = 1`` is the paper's algorithm (estimator ``rls``); below 1 it is exponential
    forgetting (estimator ``forgetting``), with trace(P) kept at most ``trace_max``.
    """
    return _update("rls", theta, P, X, y, active, forgetting=forgetting, trace_max=trace_max)


def bound_trace(P: np.ndarray, trace_max: float, p_min: float = 0.0) -> np.ndarray:
    """The windup bound of exponential forgetting: trace(P) <= trace_max, directionally.

    Under forgetting only the directions the data do not excite grow (by 1/lambda per step), so
    only they are reset: once the trace passes ``trace_max``, every eigenvalue above
    trace_max / (2n) is put back to trace_max / (2n), while the well-determined directions keep
    their small variance (scaling the whole P down to the bound, as the paper-era code did, made
    those sluggish and M lagged the mass). After a reset the trace is at most trace_max / 2, so
    a direction that keeps winding up is reset once every ln 2 / (1 - lambda) steps or less
    often, not every step. ``p_min`` floors the eigenvalues against rounding.
    """
    out = np.array(P, dtype=float)
    rows.bound_trace_batch(out, float(trace_max), float(p_min))
    return out


def _rls_raw(theta: np.ndarray, P: np.ndarray, X: np.ndarray, y: np.ndarray, forgetting: float,
             trace_max: float) -> Step:
    residual = y - (X * theta).sum(axis=1)  # Y(k) - X_k^T theta_{k-1}
    Px = (P @ X[:, :, None])[:, :, 0]  # P_{k-1} X_k
    denom = forgetting + (X * Px).sum(axis=1)  # lambda + X_k^T P_{k-1} X_k
    K = Px / denom[:, None]  # eq. 19's gain
    theta_new = theta + K * residual[:, None]  # eq. 19
    P_new = _joseph(P, X, K) / forgetting + K[:, :, None] * K[:, None, :]  # eq. 18, Joseph form
    P_new = 0.5 * (P_new + P_new.transpose(0, 2, 1))  # symmetric to the last bit
    if trace_max < math.inf:
        trace = np.trace(P_new, axis1=1, axis2=2)
        scale = np.where(trace > trace_max, trace_max / np.maximum(trace, 1e-300), 1.0)
        P_new = P_new * scale[:, None, None]  # windup bound under poor excitation
    return Step(theta_new, P_new, K, residual)


def kalman_step(
    theta: np.ndarray,
    P: np.ndarray,
    X: np.ndarray,
    y: np.ndarray,
    active: np.ndarray,
    Q: np.ndarray,
    R: np.ndarray,
) -> Step:
    """Kalman filter for parameters that drift as a random walk, theta_k = theta_{k-1} + w.

    Parameters
    ----------
    Q : numpy.ndarray, shape (c, n) or (n,)
        Variance per step of each parameter's random walk (the diagonal of Q).
    R : numpy.ndarray, shape (c,) or scalar
        Variance of the equation error. With Q = 0 and R = 1 this is RLS with lambda = 1.
    """
    return _update("kalman", theta, P, X, y, active, Q, R)


def efra_step(
    theta: np.ndarray,
    P: np.ndarray,
    X: np.ndarray,
    y: np.ndarray,
    active: np.ndarray,
    forgetting: float,
    alpha: float,
    beta: float,
    delta: float,
) -> Step:
    """Exponential forgetting and resetting (EFRA; Salgado, Goodwin and Middleton 1988).

    P_k = P/lambda - alpha P X X^T P / (1 + X^T P X) + beta I - delta P^2. Without excitation P
    tends to the root of delta p^2 - (1/lambda - 1) p - beta = 0; with it, it stays above about
    beta / alpha: bounded from both sides whatever the data, the fix for windup and for the
    vanishing gain of lambda = 1.
    """
    return _update("efra", theta, P, X, y, active, forgetting=forgetting, alpha=alpha, beta=beta,
                   delta=delta)


def efra_steady_p(forgetting: float, beta: float, delta: float) -> float:
    """EFRA's covariance level without excitation, the root of delta p^2 - eta p - beta = 0."""
    eta = 1.0 / forgetting - 1.0
    if delta <= 0.0:
        return math.inf
    return (eta + math.sqrt(eta * eta + 4.0 * delta * beta)) / (2.0 * delta)


def nlms_step(
    theta: np.ndarray,
    P: np.ndarray,
    X: np.ndarray,
    y: np.ndarray,
    active: np.ndarray,
    mu: float,
    eps: float = 1e-9,
) -> Step:
    """Normalised gradient (NLMS): theta += mu X e / (eps + X^T X).

    NLMS has no covariance; ``P`` returned is its step matrix mu / (eps + X^T X) I, so that
    ``gain = P X`` as for the other estimators.
    """
    return _update("nlms", theta, P, X, y, active, mu=mu, eps=eps)


class WindowBuffer(NamedTuple):
    """The last N samples of each channel for the sliding-window least squares."""

    X: np.ndarray  # (c, N, n)
    y: np.ndarray  # (c, N)
    pos: np.ndarray  # (c,) int: next slot to write


def window_buffer(c: int, n: int, length: int) -> WindowBuffer:
    """An empty window of ``length`` samples for ``c`` channels of ``n`` parameters."""
    return WindowBuffer(np.zeros((c, length, n)), np.zeros((c, length)), np.zeros(c, dtype=int))


def window_step(
    theta: np.ndarray,
    P: np.ndarray,
    X: np.ndarray,
    y: np.ndarray,
    active: np.ndarray,
    buffer: WindowBuffer,
    theta_prior: np.ndarray,
    p0: float,
) -> tuple[Step, WindowBuffer]:
    """Finite (sliding) window least squares over the last N samples.

    theta = (sum X X^T + I/p0)^-1 (sum X y + theta_prior/p0) over the window: the least-squares
    fit of the last N samples, regularised toward ``theta_prior`` with weight 1/p0 so that a
    direction the window does not excite stays at the prior instead of being singular. It is
    solved from the stored samples every step, so no rounding accumulates (no downdating).
    ``P`` is (sum X X^T + I/p0)^-1.
    """
    th, Pn, X, y, act, K, res = _prepare(theta, P, X, y, active)
    bx = np.array(buffer.X, dtype=float)
    by = np.array(buffer.y, dtype=float)
    pos = np.array(buffer.pos, dtype=np.int64)
    prior = np.ascontiguousarray(np.broadcast_to(np.asarray(theta_prior, dtype=float), th.shape))
    rows.window_rows(th, Pn, X, y, act, bx, by, pos, prior, float(p0), K, res)
    return Step(th, Pn, K, res), WindowBuffer(bx, by, pos)




def estimator_update(
    est: EstimatorParams,
    theta: np.ndarray,
    P: np.ndarray,
    X: np.ndarray,
    y: np.ndarray,
    active: np.ndarray,
    *,
    kalman_Q: np.ndarray | None = None,
    kalman_R: np.ndarray | None = None,
    window: WindowBuffer | None = None,
    theta_prior: np.ndarray | None = None,
) -> tuple[Step, WindowBuffer | None]:
    """One update of the family member ``est.estimator``, with ``est``'s settings.

    ``est``: the :class:`~sim_core.params.EstimatorParams` of the flight. The
    Kalman filter needs ``kalman_Q`` (n,) and ``kalman_R`` (c,); the window needs its ``window``
    buffer and ``theta_prior`` (c, n). Returns the step and the window buffer after it (``None``
    for the others). Shapes as the ``*_step`` functions.
    """
    kind = est.estimator
    if kind == "rls":
        step = rls_step(theta, P, X, y, active)
    elif kind == "forgetting":
        step = rls_step(theta, P, X, y, active, est.forgetting)
    elif kind == "efra":
        step = efra_step(theta, P, X, y, active, est.forgetting, est.efra_alpha, est.efra_beta,
                         est.efra_delta)
    elif kind == "kalman":
        assert kalman_Q is not None and kalman_R is not None, "kalman needs Q and R"
        step = kalman_step(theta, P, X, y, active, kalman_Q, kalman_R)
    elif kind == "nlms":
        step = nlms_step(theta, P, X, y, active, est.nlms_step)
    elif kind == "window":
        assert window is not None and theta_prior is not None, "window needs its buffer and prior"
        step, window = window_step(theta, P, X, y, active, window, theta_prior, est.p0)
    else:
        raise ValueError(f"estimator: unknown kind {kind!r}")
    if kind in TRACE_BOUNDED:
        # The windup bound on unexcited directions (it binds under forgetting and for the Kalman
        # filter's random walk), and a floor far below any variance the data can produce, which
        # keeps P positive definite against rounding.
        tmax = est.covariance_trace_max
        step = step._replace(P=bound_trace(step.P, tmax, tmax * 1e-14))
    return step, window if kind == "window" else None


# ------------------------------------------------------------------------------------------------
# The paper's algorithm as a class (public API), one channel.
# ------------------------------------------------------------------------------------------------


def rls_update(
    theta: np.ndarray,
    P: np.ndarray,
    x: np.ndarray,
    y: float,
    forgetting: float = 1.0,
    trace_max: float = math.inf,
) -> tuple[np.ndarray, np.ndarray, np.ndarray, float, bool]:
    """One Plackett update of one channel: :func:`rls_step` with a leading axis of 1.

    Returns
    -------
    theta, P, gain, residual, accepted
        The new estimate and covariance (the old ones if the update was rejected), the gain
        vector, the a-priori residual, and whether the update was applied.
    """
    raw = _rls_raw(theta[None], P[None], x[None], np.array([y]), forgetting, trace_max)
    accepted = bool(np.isfinite(raw.theta).all() and np.isfinite(raw.P).all())
    if not accepted:
        return theta, P, raw.gain[0], float(raw.residual[0]), False
    return raw.theta[0], raw.P[0], raw.gain[0], float(raw.residual[0]), True



class PlackettRLS:
    """Plackett's recursive least squares estimator (eqs. 18-19), one channel.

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

    Notes
    -----
    The update is the maths of :func:`rls_step` (true Joseph form), compiled for one channel
    (:mod:`sim_core.estimator_rows`), which makes it cheap enough to call per sample; numba is imported
    on first use only, so the simulation never waits for it.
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
        self.gain = np.zeros(n_params)  # written in place by every update
        self._update = rows.rls_update_inplace
        self.residual = 0.0
        self.n_updates = 0
        self.n_rejected = 0
        self.n_frozen = 0

    def update(self, x: np.ndarray, y: float, *, frozen: bool = False) -> np.ndarray:
        """Take one sample; return a copy of the new theta.

        With ``frozen`` (actuators saturated, ground contact) the sample is not used: the data no
        longer follow the linear model, and feeding them would corrupt the estimate.
        """
        if type(x) is not np.ndarray or x.dtype != np.float64:
            x = np.ascontiguousarray(x, dtype=float)
        if frozen:
            self.residual = float(y - x @ self.theta)
            self.n_frozen += 1
            return self.theta.copy()
        residual, ok = self._update(self.theta, self.P, x, float(y), self.forgetting,
                                    self.trace_max, self.gain)
        self.residual = residual
        self.n_updates += ok
        self.n_rejected += not ok
        return self.theta.copy()


def prefilter_coefficients(cutoff_radps: float,
                           T_s: float) -> tuple[float, float, float, float, float] | None:
    """(b0, b1, b2, a1, a2) of the identification prefilter; None when the cutoff is 0 (off).

    The bilinear transform with pre-warping of H(s) = wc^2 / (s^2 + sqrt(2) wc s + wc^2).
    """
    if not cutoff_radps > 0.0:
        return None
    k = math.tan(cutoff_radps * T_s / 2.0)
    norm = 1.0 / (1.0 + math.sqrt(2.0) * k + k * k)
    b0 = k * k * norm
    return (b0, 2.0 * b0, b0, 2.0 * (k * k - 1.0) * norm,
            (1.0 - math.sqrt(2.0) * k + k * k) * norm)


