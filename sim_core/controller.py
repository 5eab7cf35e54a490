"""PID-A control (eq. 23, Table 2) of every channel, and the adaptive gain M.

The controller is designed once for G(s) = 1/s^2 (eq. 21); the plant's gain is absorbed by the
multiplier M in u = Gc M, with M = (T^2/2) / b1_hat from the identified model (the paper's
0.0002 / b1 at T = 0.02 s). The ideal value is M* = 1/K at the current mass.
"""

from __future__ import annotations

import math

import numpy as np

from .params import PIDAGains


def closed_loop_polynomial(gains: PIDAGains) -> np.ndarray:
    """Characteristic polynomial of C(s) = Kp + Ki/s + Kd s + Ka s^2 around 1/s^2.

    1 + C(s)/s^2 = 0 gives (1 + Ka) s^3 + Kd s^2 + Kp s + Ki = 0; coefficients, highest power first.
    """
    return np.array([1.0 + gains.Ka, gains.Kd, gains.Kp, gains.Ki])


def derivative_filter(omega_radps: float, zeta: float, T_s: float) -> tuple[np.ndarray, np.ndarray]:
    """Tustin discretisation of the state-variable filter that yields the error's derivatives.

    ef'' = w^2 (e - ef) - 2 zeta w ef', states s = (ef, ef'). Returns (F, G) with
    s(k) = F s(k-1) + G (e(k-1) + e(k)): the state at k already uses e(k), so the derivatives
    read from it are not a sample late.
    """
    A = np.array([[0.0, 1.0], [-(omega_radps**2), -2.0 * zeta * omega_radps]])
    B = np.array([0.0, omega_radps**2])
    left = np.linalg.inv(np.eye(2) - 0.5 * T_s * A)
    return left @ (np.eye(2) + 0.5 * T_s * A), left @ B * (0.5 * T_s)


def pid_coefficients(gains: PIDAGains, T_s: float) -> tuple[float, ...]:
    """The derivative filter as 8 plain floats: F (row-major), G, w^2 and 2 zeta w.

    The engine's controller reads them in this order (``batch_kernel.FP_PID``).
    """
    Phi, Gamma = derivative_filter(gains.deriv_filter_radps, gains.deriv_filter_zeta, T_s)
    w = gains.deriv_filter_radps
    return (float(Phi[0, 0]), float(Phi[0, 1]), float(Phi[1, 0]), float(Phi[1, 1]),
            float(Gamma[0]), float(Gamma[1]), w * w, 2.0 * gains.deriv_filter_zeta * w)


class PIDA:
    """PID-A (eq. 23) for ``n`` channels at once, with filtered derivatives and anti-windup.

    Gc = Kp e + Ki int(e) + Kd e' + Ka e''. The derivatives come from a second-order
    state-variable filter (see :func:`derivative_filter`); e'' uses the current error through the
    filter's direct path, so it lags less than a differenced e'. The integral stops growing on a
    channel whose actuator saturated in the direction the error pushes (conditional integration),
    and is clamped to ``gains.integral_limit``.
    """

    def __init__(self, gains: PIDAGains, T_s: float, n: int = 4) -> None:
        self.T_s = T_s
        self.n = n
        self.configure(gains)
        self.reset()

    def configure(self, gains: PIDAGains) -> None:
        """Take new gains; the filter and integrator states are kept (bumpless)."""
        self.gains = gains
        self.Phi, self.Gamma = derivative_filter(
            gains.deriv_filter_radps, gains.deriv_filter_zeta, self.T_s
        )
        self._coef = pid_coefficients(gains, self.T_s)

    def reset(self) -> None:
        self._integral = [0.0] * self.n
        self._ef = [0.0] * self.n
        self._edot = [0.0] * self.n
        self._eddot = [0.0] * self.n
        self._e_prev = [0.0] * self.n
        self._started = False

    @property
    def integral(self) -> np.ndarray:
        """Integral of the error per channel."""
        return np.array(self._integral)

    @property
    def edot(self) -> np.ndarray:
        """Filtered first derivative of the error per channel."""
        return np.array(self._edot)

    @property
    def eddot(self) -> np.ndarray:
        """Filtered second derivative of the error per channel."""
        return np.array(self._eddot)

    def update(self, error: np.ndarray, hold_integral: np.ndarray) -> np.ndarray:
        """Controller output Gc for the errors of this step, shape (n,).

        Parameters
        ----------
        error : numpy.ndarray, shape (n,)
            e = reference - measurement.
        hold_integral : numpy.ndarray of bool, shape (n,)
            Channels whose integral must not move this step (anti-windup).
        """
        g = self.gains
        e = np.asarray(error, dtype=float).tolist()
        hold = np.asarray(hold_integral, dtype=bool).tolist()
        if not self._started:
            # Start the filter at rest on the first error, so a set-point is not seen as a step.
            self._ef = list(e)
            self._e_prev = list(e)
            self._started = True
        f00, f01, f10, f11, g0, g1, w2, zw2 = self._coef
        T, lim = self.T_s, g.integral_limit
        Kp, Ki, Kd, Ka = g.Kp, g.Ki, g.Kd, g.Ka
        out = []
        for i in range(self.n):
            ei = e[i]
            drive = self._e_prev[i] + ei
            ef_old, ed_old = self._ef[i], self._edot[i]
            ef = f00 * ef_old + f01 * ed_old + g0 * drive
            ed = f10 * ef_old + f11 * ed_old + g1 * drive
            edd = w2 * (ei - ef) - zw2 * ed
            integral = self._integral[i] if hold[i] else self._integral[i] + T * ei
            integral = min(max(integral, -lim), lim)
            self._ef[i], self._edot[i], self._eddot[i] = ef, ed, edd
            self._integral[i] = integral
            self._e_prev[i] = ei
            out.append(Kp * ei + Ki * integral + Kd * ed + Ka * edd)  # eq. 23
        return np.array(out)


def adaptive_gain(
    b_hat: np.ndarray,
    M_previous: np.ndarray,
    M_nominal: np.ndarray,
    band: float,
    T_s: float,
    slew_per_s: float = np.inf,
) -> np.ndarray:
    """M = (T^2/2) / b_hat, kept inside [M_nominal / band, M_nominal * band].

    A non-positive or non-finite b_hat would flip or blow up the loop: the previous M is kept.
    M may change by at most a fraction ``slew_per_s`` of itself per second, so one bad sample
    cannot kick the loop gain.
    """
    half_T2 = 0.5 * T_s * T_s
    slew = slew_per_s * T_s
    out = []
    for b, M_prev, M_nom in zip(b_hat.tolist(), M_previous.tolist(), M_nominal.tolist(),
                                strict=True):
        M = half_T2 / b if 0.0 < b < math.inf else M_prev  # also False for NaN
        if not math.isfinite(M):
            M = M_prev
        if slew < math.inf:
            step = slew * abs(M_prev)
            M = min(max(M, M_prev - step), M_prev + step)
        out.append(min(max(M, M_nom / band), M_nom * band))
    return np.array(out)
