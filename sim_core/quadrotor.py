"""Nonlinear 6-DOF quad-rotor (Newton-Euler, eqs. 1, 2, 8, 9) and its mixer.

Frames: world NED, body FRD, as in the paper. Rotor 1 is at the front (+x body), 2 right (+y),
3 rear, 4 left; rotors 1 and 3 spin the other way to 2 and 4, which gives the signs of eq. 8.

The translational equations are integrated in the world frame: that is eq. 1 rotated out of the
body frame, and it keeps the external forces (tether, wind drag) in the frame where they are known.
:func:`derivative` and :func:`mix` are the engine's compiled steps of this concern, called from
Python as they are.
"""

from __future__ import annotations

import math
from collections.abc import Sequence

import numpy as np

from ._jit import jit, jit_inline
from .layout import FP
from .params import QuadParams
from .tether import carried_mass_kg, straight_pull_N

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


@jit_inline
def derivative(src: np.ndarray, so: int, omega_radps: np.ndarray, fp: np.ndarray,
               wind_ned_mps: np.ndarray, out: np.ndarray, oo: int) -> bool:
    """State derivative of the tethered quad, ``f(t, x, u, p) -> xdot``, written to
    ``out[oo:oo + 12]``.

    Parameters
    ----------
    src : numpy.ndarray
        Holds the state x at ``src[so:so + 12]``: north, east, down position (m), NED velocity
        (m/s), roll, pitch, yaw (rad), body rates p, q, r (rad/s).
    omega_radps : numpy.ndarray, shape (4,)
        Rotor speeds (rad/s), held over the step.
    fp : numpy.ndarray, shape (FLIGHT_PARAMS.size,)
        The flight's parameters (:data:`sim_core.layout.FLIGHT_PARAMS`).
    wind_ned_mps : numpy.ndarray, shape (3,)
        The wind velocity, NED.

    Returns
    -------
    bool
        False for an infinite attitude or a pitch of exactly +-90 degrees, where eq. 2 has no
        derivative.

    Notes
    -----
    Eqs. 1, 2, 8 and 9 with the gyroscopic term; the straight tether's pull and mass
    (:mod:`sim_core.tether`); wind drag 0.5 rho_air C_d A |v_rel| v_rel on the air-relative
    velocity.
    """
    phi, theta, psi = src[so + 6], src[so + 7], src[so + 8]
    if math.isinf(phi) or math.isinf(theta) or math.isinf(psi):
        return False
    ct = math.cos(theta)
    if ct == 0.0:
        return False
    b, d, L = fp[FP.thrust_coeff], fp[FP.torque_coeff], fp[FP.arm_m]
    Ixx, Iyy, Izz, Ir = fp[FP.Ixx], fp[FP.Iyy], fp[FP.Izz], fp[FP.Ir]
    m0, g, rho = fp[FP.m0_kg], fp[FP.g_mps2], fp[FP.rho_kg_per_m]
    w1, w2, w3, w4 = omega_radps[0], omega_radps[1], omega_radps[2], omega_radps[3]
    s1, s2, s3, s4 = w1 * w1, w2 * w2, w3 * w3, w4 * w4
    U1 = b * (s1 + s2 + s3 + s4)  # eq. 8
    U2 = L * b * (s4 - s2)
    U3 = L * b * (s1 - s3)
    U4 = d * (s1 + s3 - s2 - s4)
    rotor_sum = w2 + w4 - w1 - w3
    cf, sf = math.cos(phi), math.sin(phi)
    st = math.sin(theta)
    cp, sp = math.cos(psi), math.sin(psi)
    # The anchor is given in the world frame (x north, y west): east is -y.
    dn, de, dd = src[so] - fp[FP.anchor_x_m], src[so + 1] + fp[FP.anchor_y_m], src[so + 2]
    mass = carried_mass_kg(m0, rho, math.sqrt(dn * dn + de * de + dd * dd))
    ftn, fte, ftd = straight_pull_N(rho, g, dn, de, dd)
    vn, ve, vd = src[so + 3], src[so + 4], src[so + 5]
    rvn, rve, rvd = wind_ned_mps[0] - vn, wind_ned_mps[1] - ve, wind_ned_mps[2] - vd
    drag = fp[FP.half_rho_cda] * math.sqrt(rvn * rvn + rve * rve + rvd * rvd)
    inv_m = 1.0 / mass
    out[oo], out[oo + 1], out[oo + 2] = vn, ve, vd
    out[oo + 3] = (-U1 * (cf * st * cp + sf * sp) + ftn + drag * rvn) * inv_m  # eq. 1
    out[oo + 4] = (-U1 * (cf * st * sp - sf * cp) + fte + drag * rve) * inv_m
    out[oo + 5] = (-U1 * (cf * ct) + ftd + drag * rvd + m0 * g) * inv_m
    sq_cr = sf * src[so + 10] + cf * src[so + 11]
    pr, qr, rr = src[so + 9], src[so + 10], src[so + 11]
    out[oo + 6] = pr + st / ct * sq_cr  # eq. 2
    out[oo + 7] = cf * qr - sf * rr
    out[oo + 8] = sq_cr / ct
    out[oo + 9] = ((Iyy - Izz) * qr * rr - Ir * qr * rotor_sum + U2) / Ixx  # eq. 9
    out[oo + 10] = ((Izz - Ixx) * pr * rr + Ir * pr * rotor_sum + U3) / Iyy
    out[oo + 11] = ((Ixx - Iyy) * pr * qr + U4) / Izz
    return True


@jit_inline
def mix(trim_radps: float, u: np.ndarray, lo_radps: float, hi_radps: float,
        omega_radps: np.ndarray, applied: np.ndarray) -> bool:
    """Rotor speeds for channel inputs ``u``, desaturated in priority order; returns whether
    ``u`` had to give.

    Roll and pitch keep the vehicle upright, so they are served first, then altitude, then yaw:
    each is scaled down just enough to fit in what the rotors have left, instead of clipping rotor
    by rotor, which would let a saturated yaw command steal roll authority. A trim at or beyond
    the motor limit (a tether too heavy) first moves the collective, sacrificing altitude, so that
    roll and pitch keep their authority.

    Parameters
    ----------
    trim_radps : float
        Hover trim speed of every rotor, rad/s.
    u : numpy.ndarray, shape (4,)
        Channel inputs (roll, pitch, yaw, altitude), rad/s of rotor speed.
    lo_radps, hi_radps : float
        Motor limits, rad/s.
    omega_radps : numpy.ndarray, shape (4,)
        Written: the rotor speeds, within the limits.
    applied : numpy.ndarray, shape (4,)
        Written: the channel inputs those speeds realise (``u`` where nothing had to give).
    """
    for i in range(4):
        acc = trim_radps
        for c in range(4):
            acc += MIX[i, c] * u[c]
        omega_radps[i] = acc
    if min(omega_radps[0], omega_radps[1], omega_radps[2], omega_radps[3]) >= lo_radps and \
            max(omega_radps[0], omega_radps[1], omega_radps[2], omega_radps[3]) <= hi_radps:
        for c in range(4):
            applied[c] = u[c]
        return False
    amin, amax = np.inf, -np.inf
    for i in range(4):
        att = MIX[i, 0] * u[0] + MIX[i, 1] * u[1]
        amin, amax = min(amin, att), max(amax, att)
    lo_b, hi_b = lo_radps - amin, hi_radps - amax
    collective = min(max(trim_radps, lo_b), hi_b) if lo_b <= hi_b else 0.5 * (lo_radps + hi_radps)
    for i in range(4):
        omega_radps[i] = collective
    s_rp = _fit(0, u, omega_radps, lo_radps, hi_radps)  # priority: roll and pitch,
    s_alt = _fit(1, u, omega_radps, lo_radps, hi_radps)  # then altitude,
    s_yaw = _fit(2, u, omega_radps, lo_radps, hi_radps)  # then yaw
    applied[0], applied[1] = u[0] * s_rp, u[1] * s_rp
    applied[2], applied[3] = u[2] * s_yaw, u[3] * s_alt + 4.0 * (collective - trim_radps)
    return s_rp != 1.0 or s_alt != 1.0 or s_yaw != 1.0 or collective != trim_radps


@jit
def _group_deviation(group: int, i: int, u: np.ndarray) -> float:
    """Rotor ``i``'s speed deviation from the channels of priority ``group`` (0 roll and pitch,
    1 altitude, 2 yaw)."""
    if group == 0:
        return MIX[i, 0] * u[0] + MIX[i, 1] * u[1]
    if group == 1:
        return MIX[i, 3] * u[3]
    return MIX[i, 2] * u[2]


@jit
def _fit(group: int, u: np.ndarray, omega_radps: np.ndarray, lo_radps: float,
         hi_radps: float) -> float:
    """The largest scale in [0, 1] of ``group``'s deviations that the rotors ``omega_radps``
    still have room for; adds the scaled deviations to them (clipped) and returns the scale."""
    g = 1.0
    for i in range(4):
        v = _group_deviation(group, i, u)
        if v > 0.0:
            g = min(g, (hi_radps - omega_radps[i]) / v)
        elif v < 0.0:
            g = min(g, (lo_radps - omega_radps[i]) / v)
    g = max(g, 0.0)
    for i in range(4):
        omega_radps[i] = min(max(omega_radps[i] + g * _group_deviation(group, i, u), lo_radps),
                             hi_radps)
    return g


__all__ = ["MIX", "body_wrench", "derivative", "gain_coefficients", "hover_speed_radps",
           "linear_gains", "mix"]
