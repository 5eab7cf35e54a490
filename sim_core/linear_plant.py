"""The paper's linearised SISO plants (eqs. 3-6) and their exact zero-order-hold discretisation.

Each channel is a double integrator y'' = K(m) u whose gain follows the current mass through the
hover speed (see :func:`sim_core.quadrotor.linear_gains`). Stepping uses the exact ZOH solution, so
the discrete plant is eq. 22 scaled by K: y(k) = 2 y(k-1) - y(k-2) + K T^2/2 (u(k-1) + u(k-2)).
Its compiled :func:`linear_step` is the engine's plant step of this model.
"""

from __future__ import annotations

import math

import numpy as np

from ._jit import jit_inline
from .layout import SF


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




@jit_inline
def linear_step(sf: np.ndarray, K: np.ndarray, u: np.ndarray, T_s: float,
                drag_per_mps: float, rel_wind_z_mps: float, stiffness_per_s2: float) -> bool:
    """One exact ZOH step of the four double integrators, in place.

    Parameters
    ----------
    sf : numpy.ndarray
        The flight's state row (:data:`sim_core.layout.FLIGHT_STATE`): ``y`` and ``ydot``.
    K : numpy.ndarray, shape (4,)
        The channels' gains at the current mass.
    u : numpy.ndarray, shape (4,)
        The channel inputs, held over the step.
    drag_per_mps : float
        Wind drag per unit relative speed and mass, 0.5 rho_air C_d A |v_rel| / m (1/s).
    rel_wind_z_mps : float
        The vertical wind relative to the quad (m/s, up).
    stiffness_per_s2 : float
        kappa = -d(acceleration)/dh of the altitude channel over the step (1/s^2): 0 while the
        trim follows the mass (the paper's plant), :func:`pinned_stiffness` while the motor
        limits pin the collective.

    Returns
    -------
    bool
        Whether the quad is on the ground (the altitude is held at 0, not below).

    Notes
    -----
    The paper's SISO plants have no horizontal motion: the linear plant holds its position over
    the anchor, so its tether is vertical, l = h, and its length, pull and mass agree.

    With the collective pinned the altitude obeys h'' = a0 - kappa (h - h0) over the step, whose
    exact solution (with w = sqrt(kappa)) is h0 + v0 sin(wT)/w + a0 (1 - cos wT)/kappa: it keeps
    the spring's energy, where holding a0 over the step would add a fraction (wT)^2/2 of it every
    step, and tends to the ZOH as kappa goes to 0.
    """
    half_T2 = 0.5 * T_s * T_s
    for c in range(4):
        acc = K[c] * u[c] + (drag_per_mps * rel_wind_z_mps if c == 3 else 0.0)
        y, ydot = sf[SF.y + c], sf[SF.ydot + c]
        if c == 3 and stiffness_per_s2 > 0.0:
            w = math.sqrt(stiffness_per_s2)
            s, half = math.sin(w * T_s), math.sin(0.5 * w * T_s)
            sf[SF.y + c] = y + ydot * s / w + acc * (2.0 * half * half) / stiffness_per_s2
            sf[SF.ydot + c] = ydot * math.cos(w * T_s) + acc * s / w
        else:
            sf[SF.y + c] = y + T_s * ydot + half_T2 * acc
            sf[SF.ydot + c] = ydot + T_s * acc
    if sf[SF.y + 3] < 0.0:
        sf[SF.y + 3] = 0.0
        sf[SF.ydot + 3] = max(sf[SF.ydot + 3], 0.0)
        return True
    return False


@jit_inline
def pinned_stiffness(rho_kg_per_m: float, K_alt: float, u_alt: float, omega_h_radps: float,
                     mass_kg: float) -> float:
    """kappa = -d(K(m) u)/dh of the altitude channel with the rotor speeds held (1/s^2).

    With the rotors pinned at their limits the input u = sum(omega) - 4 omega_h(m) is the
    deviation from the hover speed of the mass, which grows with h (dm/dh = rho). With
    K = c omega_h / m and omega_h proportional to sqrt(m), d(K u)/dm = -(K / m) (u/2 + 2 omega_h),
    so kappa = rho K (u/2 + 2 omega_h) / m; near the hover it is rho g / m, the weight's spring.
    """
    return rho_kg_per_m * K_alt * (0.5 * u_alt + 2.0 * omega_h_radps) / mass_kg
