"""Nonlinear 6-DOF quad-rotor (Newton-Euler, eqs. 1, 2, 8, 9) and its mixer.

Frames: world NED, body FRD, as in the paper. Rotor 1 is at the front (+x body), 2 right (+y),
3 rear, 4 left; rotors 1 and 3 spin the other way to 2 and 4, which gives the signs of eq. 8.

The translational equations are integrated in the world frame: that is eq. 1 rotated out of the
body frame, and it keeps the external forces (tether, wind drag) in the frame where they are known.
:func:`quad_dynamics` and :func:`mix_with_priority` call the engine's compiled functions, so there
is one implementation of each.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from types import ModuleType
from typing import NamedTuple

import numpy as np

from .params import QuadParams

# Rotor-speed deviation of each rotor (rows 1..4) per unit channel input (columns roll, pitch,
# yaw, altitude). The paper's linear plants (eqs. 3-6) leave the split of a channel input between
# the rotors open; this one, half on each of the two rotors of an axis for roll and pitch and a
# quarter on every rotor for yaw and altitude, makes eqs. 3-6 exact to first order:
# K_roll = 2 b L Omega/Ixx, K_pitch = 2 b L Omega/Iyy, K_yaw = 2 d Omega/Izz, K_alt = 2 b Omega/m.
MIX = np.array(
    [
        [0.0, 0.5, 0.25, 0.25],
        [-0.5, 0.0, -0.25, 0.25],
        [0.0, -0.5, 0.25, 0.25],
        [0.5, 0.0, -0.25, 0.25],
    ]
)


def hover_speed_radps(mass_kg: float, quad: QuadParams) -> float:
    """Hover trim 4 b Omega^2 = m g, solved for Omega (rad/s)."""
    return math.sqrt(mass_kg * quad.g_mps2 / (4.0 * quad.thrust_coeff_N_s2))


def body_wrench(omega_radps: Sequence[float], quad: QuadParams) -> tuple[float, float, float, float]:
    """Eq. 8: total thrust U1 (N) and body moments U2, U3, U4 (N m) from rotor speeds (rad/s)."""
    w1, w2, w3, w4 = (w * w for w in omega_radps)
    b, d, L = quad.thrust_coeff_N_s2, quad.torque_coeff_N_m_s2, quad.arm_length_m
    return b * (w1 + w2 + w3 + w4), L * b * (w4 - w2), L * b * (w1 - w3), d * (w1 + w3 - w2 - w4)


def gain_coefficients(quad: QuadParams) -> tuple[float, float, float, float]:
    """K / Omega_nom per channel from :data:`MIX` and eq. 8 (the altitude one also times m).

    Depends on the vehicle only, so a flight computes it once per parameter change.
    """
    b, d, L = quad.thrust_coeff_N_s2, quad.torque_coeff_N_m_s2, quad.arm_length_m
    # Each row maps squared rotor speeds to (U2, U3, U4, U1); d(Omega_i^2)/du = 2 Omega MIX.
    S = np.array(
        [
            [0.0, -L * b, 0.0, L * b],
            [L * b, 0.0, -L * b, 0.0],
            [d, -d, d, -d],
            [b, b, b, b],
        ]
    )
    dU_du = np.diag(S @ (2.0 * MIX))
    inertia = np.array([quad.Ixx_kg_m2, quad.Iyy_kg_m2, quad.Izz_kg_m2, 1.0])
    c = dU_du / inertia
    return float(c[0]), float(c[1]), float(c[2]), float(c[3])


def linear_gains(
    mass_kg: float, quad: QuadParams,
    coefficients: tuple[float, float, float, float] | None = None,
) -> np.ndarray:
    """Double-integrator gains K of the four channels at hover, derived from :data:`MIX`.

    Parameters
    ----------
    mass_kg : float
        Current mass (sets the hover speed).
    quad : QuadParams
    coefficients : tuple of 4 floats, optional
        :func:`gain_coefficients` of ``quad``, when the caller already has them.

    Returns
    -------
    numpy.ndarray, shape (4,)
        K for roll, pitch, yaw (rad/s^2 per rad/s of input) and altitude h = -z
        (m/s^2 per rad/s), so that channel c obeys y'' = K[c] u[c] near hover.
    """
    omega = hover_speed_radps(mass_kg, quad)
    c0, c1, c2, c3 = coefficients if coefficients is not None else gain_coefficients(quad)
    return np.array([c0 * omega, c1 * omega, c2 * omega, c3 * omega / mass_kg])


def _kernel() -> ModuleType:
    """:mod:`sim_core.batch_kernel`, whose compiled mixer and dynamics these functions call."""
    from .engine import kernel  # engine derives its rows from this module's functions

    return kernel()


def mix_with_priority(
    omega_trim: float, u: np.ndarray, lo: float, hi: float
) -> tuple[np.ndarray, np.ndarray]:
    """Rotor speeds for channel inputs ``u``, desaturated in priority order.

    Roll and pitch keep the vehicle upright, so they are served first, then altitude, then yaw:
    each is scaled down just enough to fit in what the rotors have left, instead of clipping rotor
    by rotor, which would let a saturated yaw command steal roll authority. A trim at or beyond
    the motor limit (a tether too heavy) first moves the collective, sacrificing altitude, so that
    roll and pitch keep their authority.

    The engine's own mixer (compiled, in :mod:`sim_core.batch_kernel`), callable from Python.

    Parameters
    ----------
    omega_trim : float
        Hover trim speed of every rotor, rad/s.
    u : numpy.ndarray, shape (4,)
        Channel inputs (roll, pitch, yaw, altitude), rad/s of rotor speed.
    lo, hi : float
        Motor limits, rad/s.

    Returns
    -------
    omega : numpy.ndarray, shape (4,)
        Rotor speeds within [lo, hi].
    u_applied : numpy.ndarray, shape (4,)
        The channel inputs those speeds realise (``u`` itself where nothing had to give).
    """
    u_in = np.ascontiguousarray(u, dtype=float)
    omega, applied = np.empty(4), np.empty(4)
    if _kernel()._mix(float(omega_trim), u_in, float(lo), float(hi), omega, applied,
                      np.empty(16)):
        return omega, applied
    return omega, u


class PlantConstants(NamedTuple):
    """Plain floats for the dynamics' inner loop (a NamedTuple of floats unpacks fastest)."""

    m0_kg: float
    g_mps2: float
    b: float
    d: float
    L_m: float
    Ixx: float
    Iyy: float
    Izz: float
    Ir: float
    rho_kg_per_m: float
    anchor_n_m: float
    anchor_e_m: float
    half_rho_air_cda: float
    wind_n_mps: float
    wind_e_mps: float
    wind_d_mps: float


def quad_dynamics(
    t: float, x: Sequence[float], omega_radps: Sequence[float], p: PlantConstants
) -> list[float]:
    """State derivative of the tethered quad, ``f(t, x, u, p) -> xdot``.

    The engine's own rigid-body dynamics (compiled, in :mod:`sim_core.batch_kernel`), callable
    from Python.

    Parameters
    ----------
    t : float
        Time (s); the dynamics are time-invariant, it is there for the integrator's contract.
    x : sequence of 12 floats
        North, east, down position (m); NED velocity (m/s); roll, pitch, yaw (rad);
        body rates p, q, r (rad/s).
    omega_radps : sequence of 4 floats
        Rotor speeds (rad/s), held over the step.
    p : PlantConstants

    Returns
    -------
    list of 12 floats
        The derivative of ``x``.

    Raises
    ------
    ValueError
        For an infinite attitude angle, or a pitch of exactly +-90 degrees (eq. 2 is singular).

    Notes
    -----
    Eqs. 1, 2, 8 and 9 with the gyroscopic term. The tether is straight, from the anchor on the
    ground to the quad; the quad carries its whole weight rho g l, which pulls along the tether
    toward the anchor, and the paid-out tether moves with the quad, so the translational mass is
    m = m0 + rho l (eq. 24 with l = h over the anchor). Wind drag is 0.5 rho_air C_d A |v_rel|
    v_rel on the air-relative velocity.
    """
    state = np.array(x, dtype=float)
    out = np.empty(12)
    constants = np.array(p[:13], dtype=float)
    if not _kernel()._dynamics(state, 0, np.array(omega_radps, dtype=float), constants,
                               float(p[13]), float(p[14]), float(p[15]), out, 0):
        raise ValueError("x: the attitude is infinite or the pitch is +-90 degrees")
    return out.tolist()


def static_plant_constants(
    quad: QuadParams, rho_kg_per_m: float, anchor_ne_m: tuple[float, float]
) -> tuple[float, ...]:
    """The parts of :class:`PlantConstants` that change only with the parameters (all but wind)."""
    return (
        quad.mass0_kg, quad.g_mps2, quad.thrust_coeff_N_s2, quad.torque_coeff_N_m_s2,
        quad.arm_length_m, quad.Ixx_kg_m2, quad.Iyy_kg_m2, quad.Izz_kg_m2, quad.Ir_kg_m2,
        rho_kg_per_m, anchor_ne_m[0], anchor_ne_m[1],
        0.5 * quad.air_density_kg_per_m3 * quad.drag_area_m2,
    )


def plant_constants(
    quad: QuadParams, rho_kg_per_m: float, anchor_ne_m: tuple[float, float],
    wind_ned_mps: Sequence[float],
) -> PlantConstants:
    """Bundle the parameters of :func:`quad_dynamics` for one control step."""
    return with_wind(static_plant_constants(quad, rho_kg_per_m, anchor_ne_m), wind_ned_mps)


def with_wind(static: tuple[float, ...], wind_ned_mps: Sequence[float]) -> PlantConstants:
    """:class:`PlantConstants` from :func:`static_plant_constants` and this step's wind (NED)."""
    w_n, w_e, w_d = wind_ned_mps
    return PlantConstants._make((*static, float(w_n), float(w_e), float(w_d)))
