"""PID-A control (eq. 23, Table 2) of every channel, and the adaptive gain M.

The controller is designed once for G(s) = 1/s^2 (eq. 21); the plant's gain is absorbed by the
multiplier M in u = Gc M, with M = (T^2/2) / b1_hat from the identified model (the paper's
0.0002 / b1 at T = 0.02 s). The ideal value is M* = 1/K at the current mass.
"""

from __future__ import annotations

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
        w = gains.deriv_filter_radps
        self._w2 = w * w
        self._2zw = 2.0 * gains.deriv_filter_zeta * w

    def reset(self) -> None:
        self.integral = np.zeros(self.n)
        self.ef = np.zeros(self.n)
        self.edot = np.zeros(self.n)
        self.eddot = np.zeros(self.n)
        self.e_prev = np.zeros(self.n)
        self._started = False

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
        if not self._started:
            # Start the filter at rest on the first error, so a set-point is not seen as a step.
            self.ef = error.copy()
            self.e_prev = error.copy()
            self._started = True
        F, G = self.Phi, self.Gamma
        drive = self.e_prev + error
        ef = F[0, 0] * self.ef + F[0, 1] * self.edot + G[0] * drive
        self.edot = F[1, 0] * self.ef + F[1, 1] * self.edot + G[1] * drive
        self.ef = ef
        self.e_prev = error
        self.eddot = self._w2 * (error - self.ef) - self._2zw * self.edot
        self.integral = np.where(hold_integral, self.integral, self.integral + self.T_s * error)
        np.clip(self.integral, -g.integral_limit, g.integral_limit, out=self.integral)
        return g.Kp * error + g.Ki * self.integral + g.Kd * self.edot + g.Ka * self.eddot  # eq. 23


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
    usable = b_hat > 0.0  # also False for NaN
    M = np.where(usable, (0.5 * T_s * T_s) / np.where(usable, b_hat, 1.0), M_previous)
    M = np.where(np.isfinite(M), M, M_previous)
    if np.isfinite(slew_per_s):
        step = slew_per_s * T_s * np.abs(M_previous)
        M = np.clip(M, M_previous - step, M_previous + step)
    return np.clip(M, M_nominal / band, M_nominal * band)
