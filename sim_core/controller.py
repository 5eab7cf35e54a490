"""PID-A control (eq. 23, Table 2) of every channel, and the adaptive gain M.

The controller is designed once for G(s) = 1/s^2 (eq. 21); the plant's gain is absorbed by the
multiplier M in u = Gc M, with M = (T^2/2) / b1_hat from the identified model (the paper's
0.0002 / b1 at T = 0.02 s). The ideal value is M* = 1/K at the current mass.

This module designs the controller (its polynomial and derivative filter), and its compiled
:func:`pid_a` and :func:`adaptive_M` are the engine's control step.
"""

from __future__ import annotations

import math

import numpy as np

from ._jit import jit_inline
from .layout import FP, SF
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
    """The derivative filter as 8 plain floats: F (row-major), G, w^2 and 2 zeta w, the fields
    ``pid_F``, ``pid_G``, ``pid_w2`` and ``pid_2zw`` of :data:`sim_core.layout.FLIGHT_PARAMS`.
    """
    Phi, Gamma = derivative_filter(gains.deriv_filter_radps, gains.deriv_filter_zeta, T_s)
    w = gains.deriv_filter_radps
    return (float(Phi[0, 0]), float(Phi[0, 1]), float(Phi[1, 0]), float(Phi[1, 1]),
            float(Gamma[0]), float(Gamma[1]), w * w, 2.0 * gains.deriv_filter_zeta * w)




@jit_inline
def pid_a(sf: np.ndarray, fp: np.ndarray, c: int, e: float, hold: bool) -> float:
    """Channel ``c``'s PID-A output Gc (eq. 23) for the error ``e``, one sample on.

    The derivative filter (Tustin, :func:`derivative_filter`) gives e_f, its rate and its
    acceleration; the integral holds while ``hold`` (anti-windup: the channel's input was
    clipped and the error would drive it further) and stays within the integral limit. The
    state is the flight's row ``sf`` (:data:`sim_core.layout.FLIGHT_STATE`).
    """
    ef_old, ed_old = sf[SF.e_f + c], sf[SF.e_dot + c]
    drive = sf[SF.e_prev + c] + e
    F, G = FP.pid_F, FP.pid_G
    ef = fp[F] * ef_old + fp[F + 1] * ed_old + fp[G] * drive
    ed = fp[F + 2] * ef_old + fp[F + 3] * ed_old + fp[G + 1] * drive
    edd = fp[FP.pid_w2] * (e - ef) - fp[FP.pid_2zw] * ed
    integral = sf[SF.integral + c] if hold else sf[SF.integral + c] + fp[FP.T_s] * e
    lim = fp[FP.integral_limit]
    integral = min(max(integral, -lim), lim)
    sf[SF.e_f + c], sf[SF.e_dot + c], sf[SF.e_ddot + c] = ef, ed, edd
    sf[SF.integral + c] = integral
    sf[SF.e_prev + c] = e
    return fp[FP.Kp] * e + fp[FP.Ki] * integral + fp[FP.Kd] * ed + fp[FP.Ka] * edd


@jit_inline
def adaptive_M(b_hat: float, M_prev: float, c: int, fp: np.ndarray) -> tuple[float, bool]:
    """Channel ``c``'s adaptive gain M = (T^2/2) / b_hat, and whether the band set it.

    A non-positive or non-finite estimate keeps the previous M; the slew limit bounds the change
    per sample to M_slew_per_s T |M|; the band (the last resort) keeps M within
    [M_min, M_max], the M* of the physically possible masses widened by M_band
    (:func:`sim_core.rows.M_limits`).
    """
    T = fp[FP.T_s]
    M = 0.5 * T * T / b_hat if 0.0 < b_hat < np.inf else M_prev
    if not math.isfinite(M):
        M = M_prev
    slew = fp[FP.M_slew_per_s] * T
    if slew < np.inf:
        step = slew * abs(M_prev)
        M = min(max(M, M_prev - step), M_prev + step)
    lo, hi = fp[FP.M_min + c], fp[FP.M_max + c]
    M = min(max(M, lo), hi)
    return M, lo * (1 + 1e-12) >= M or hi * (1 - 1e-12) <= M
