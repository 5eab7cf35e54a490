"""PID-A control (eq. 23, Table 2) of every channel, and the adaptive gain M.

The controller is designed once for G(s) = 1/s^2 (eq. 21); the plant's gain is absorbed by the
multiplier M in u = Gc M, with M = (T^2/2) / b1_hat from the identified model (the paper's
0.0002 / b1 at T = 0.02 s). The ideal value is M* = 1/K at the current mass.

This module designs the controller (its polynomial and derivative filter); the engine's compiled
kernel (:mod:`sim_core.batch_kernel`) runs it every step, with the adaptive gain.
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


def pid_coefficients(gains: PIDAGains, T_s: float) -> tuple[float, ...]:
    """The derivative filter as 8 plain floats: F (row-major), G, w^2 and 2 zeta w.

    The engine's controller reads them in this order (``batch_kernel.FP_PID``).
    """
    Phi, Gamma = derivative_filter(gains.deriv_filter_radps, gains.deriv_filter_zeta, T_s)
    w = gains.deriv_filter_radps
    return (float(Phi[0, 0]), float(Phi[0, 1]), float(Phi[1, 0]), float(Phi[1, 1]),
            float(Gamma[0]), float(Gamma[1]), w * w, 2.0 * gains.deriv_filter_zeta * w)


