"""The paper's linearised SISO plants (eqs. 3-6) and their exact zero-order-hold discretisation.

Each channel is a double integrator y'' = K(m) u whose gain follows the current mass through the
hover speed (see :func:`sim_core.quadrotor.linear_gains`). Stepping uses the exact ZOH solution, so
the discrete plant is eq. 22 scaled by K: y(k) = 2 y(k-1) - y(k-2) + K T^2/2 (u(k-1) + u(k-2)).
The engine's compiled kernel (:mod:`sim_core.batch_kernel`) steps it.
"""

from __future__ import annotations

import numpy as np


def zoh_second_order(Phi: np.ndarray, Gamma: np.ndarray, C: np.ndarray) -> tuple[float, ...]:
    """ARX coefficients (a1, a2, b1, b2) of a 2-state discrete system, as in eqs. 11-13.

    For x(k+1) = Phi x(k) + Gamma u(k), y = C x:
    A(z^-1) = 1 - tr(Phi) z^-1 + det(Phi) z^-2 and B(z^-1) = C Gamma z^-1 + C (Phi - tr(Phi) I) Gamma
    z^-2, because adj(zI - Phi) = zI + Phi - tr(Phi) I for a 2x2 matrix.
    """
    tr = float(np.trace(Phi))
    a1 = -tr
    a2 = float(np.linalg.det(Phi))
    b1 = float(C @ Gamma)
    b2 = float(C @ (Phi - tr * np.eye(2)) @ Gamma)
    return a1, a2, b1, b2


def double_integrator_zoh(gain: float, T_s: float) -> tuple[float, float, float, float]:
    """Exact ZOH of K/s^2 at sample time T: (a1, a2, b1, b2) = (-2, 1, K T^2/2, K T^2/2) (eq. 22)."""
    Phi = np.array([[1.0, T_s], [0.0, 1.0]])
    Gamma = gain * np.array([T_s * T_s / 2.0, T_s])
    return zoh_second_order(Phi, Gamma, np.array([1.0, 0.0]))


def model_b1(gains: np.ndarray, T_s: float) -> np.ndarray:
    """The linearised model's b1 = b2 = K T^2/2 for every channel, shape like ``gains``."""
    return gains * (T_s * T_s / 2.0)


