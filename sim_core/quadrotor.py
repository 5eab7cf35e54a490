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
from .layout import FP, PI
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
               env: np.ndarray, out: np.ndarray, oo: int) -> bool:
    """State derivative of the tethered quad, ``f(t, x, u, p) -> xdot``, written to
    ``out[oo:oo + 12]``.

    Parameters
    ----------
    src : numpy.ndarray
        Holds the state x at ``src[so:so + 12]``: north, east, down position (m), NED velocity
        (m/s), roll, pitch, yaw (rad), body rates p, q, r (rad/s).
    omega_radps : numpy.ndarray, shape (4,)
        Rotor speeds (rad/s), held over the step.
    fp : numpy.ndarray or tuple, shape (FLIGHT_PARAMS.size,)
        The flight's parameters (:data:`sim_core.layout.FLIGHT_PARAMS`).
    env : numpy.ndarray, shape (PLANT_INPUT.size,)
        What is held over the step besides the rotor speeds (:data:`sim_core.layout.PLANT_INPUT`):
        the wind (NED), and with the cable its force on the quad (NED) and the mass the
        translation is integrated with.

    Returns
    -------
    bool
        False for an infinite attitude or a pitch of exactly +-90 degrees, where eq. 2 has no
        derivative.

    Notes
    -----
    Eqs. 1, 2, 8 and 9 with the gyroscopic term; the straight tether's pull and mass
    (:mod:`sim_core.tether`), or the cable's force at the attachment point with its moment;
    wind drag 0.5 rho_air C_d A |v_rel| v_rel on the air-relative velocity; and each rotor's
    H-force and blade-flapping moment (:func:`rotor_aero`).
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
    vn, ve, vd = src[so + 3], src[so + 4], src[so + 5]
    pr, qr, rr = src[so + 9], src[so + 10], src[so + 11]
    wn, we, wd = env[PI.wind_ned_mps], env[PI.wind_ned_mps + 1], env[PI.wind_ned_mps + 2]
    if env[PI.cable] != 0.0:
        mass = env[PI.mass_kg]
        ftn, fte, ftd = (env[PI.cable_force_ned_N], env[PI.cable_force_ned_N + 1],
                         env[PI.cable_force_ned_N + 2])
        mx, my, mz = attachment_moment(ftn, fte, ftd, cf, sf, ct, st, cp, sp, fp[FP.attach_m],
                                       fp[FP.attach_m + 1], fp[FP.attach_m + 2])
    else:
        # The anchor is given in the world frame (x north, y west): east is -y.
        dn, de, dd = src[so] - fp[FP.anchor_x_m], src[so + 1] + fp[FP.anchor_y_m], src[so + 2]
        mass = carried_mass_kg(m0, rho, math.sqrt(dn * dn + de * de + dd * dd))
        ftn, fte, ftd = straight_pull_N(rho, g, dn, de, dd)
        mx = my = mz = 0.0
    # The air-relative velocity in the body frame, R^T (v - wind), R = R_world_body (Z-Y-X).
    rn, re, rd = vn - wn, ve - we, vd - wd
    r00, r01, r02 = ct * cp, sf * st * cp - cf * sp, cf * st * cp + sf * sp
    r10, r11, r12 = ct * sp, sf * st * sp + cf * cp, cf * st * sp - sf * cp
    r20, r21, r22 = -st, sf * ct, cf * ct
    ub = r00 * rn + r10 * re + r20 * rd
    vb = r01 * rn + r11 * re + r21 * rd
    wb = r02 * rn + r12 * re + r22 * rd
    hx, hy, hz, ax_, ay_, az_ = rotor_aero(ub, vb, wb, pr, qr, rr, w1, w2, w3, w4, L,
                                           fp[FP.rotor_drag_xy], fp[FP.rotor_drag_z],
                                           fp[FP.flap_coeff])
    drag = fp[FP.half_rho_cda] * math.sqrt(rn * rn + re * re + rd * rd)
    inv_m = 1.0 / mass
    out[oo], out[oo + 1], out[oo + 2] = vn, ve, vd
    # eq. 1: thrust -U1 along body z and the rotors' H-force, rotated to the world.
    out[oo + 3] = (r00 * hx + r01 * hy + r02 * (hz - U1) + ftn - drag * rn) * inv_m
    out[oo + 4] = (r10 * hx + r11 * hy + r12 * (hz - U1) + fte - drag * re) * inv_m
    out[oo + 5] = (r20 * hx + r21 * hy + r22 * (hz - U1) + ftd - drag * rd + m0 * g) * inv_m
    sq_cr = sf * qr + cf * rr
    out[oo + 6] = pr + st / ct * sq_cr  # eq. 2
    out[oo + 7] = cf * qr - sf * rr
    out[oo + 8] = sq_cr / ct
    out[oo + 9] = ((Iyy - Izz) * qr * rr - Ir * qr * rotor_sum + U2 + ax_ + mx) / Ixx  # eq. 9
    out[oo + 10] = ((Izz - Ixx) * pr * rr + Ir * pr * rotor_sum + U3 + ay_ + my) / Iyy
    out[oo + 11] = ((Ixx - Iyy) * pr * qr + U4 + az_ + mz) / Izz
    return True


#: The rotors' positions in the body frame (FRD) per unit arm: 1 front, 2 right, 3 rear, 4 left.
ROTOR_AXES = ((1.0, 0.0), (0.0, 1.0), (-1.0, 0.0), (0.0, -1.0))


@jit_inline
def rotor_aero(ub: float, vb: float, wb: float, p: float, q: float, r: float, w1: float,
               w2: float, w3: float, w4: float, L: float, k_d: float, k_z: float,
               k_flap: float) -> tuple[float, float, float, float, float, float]:
    """The rotors' H-force (N) and moment (N m), body frame (FRD), in the relative wind.

    As RotorPy's multirotor: rotor i at r_i sees the local airspeed v_i = v_b + omega x r_i
    (v_b = ``(ub, vb, wb)``, the body's velocity relative to the air, and omega = (p, q, r));
    its H-force is -Omega_i K v_i with K = diag(k_d, k_d, k_z), acting at the hub
    (moment r_i x H_i); and its blade-flapping moment k_flap Omega_i (e3 x v_i) tilts the vehicle
    away from the relative wind (the disc flaps back from the air it meets, nose up when flying
    forward).
    """
    fx = fy = fz = mx = my = mz = 0.0
    for i in range(4):
        w = (w1, w2, w3, w4)[i]
        rx, ry = ROTOR_AXES[i][0] * L, ROTOR_AXES[i][1] * L
        vx, vy, vz = ub - r * ry, vb + r * rx, wb + p * ry - q * rx  # v_b + omega x r (rz = 0)
        hx, hy, hz = -w * k_d * vx, -w * k_d * vy, -w * k_z * vz
        fx, fy, fz = fx + hx, fy + hy, fz + hz
        mx += ry * hz + k_flap * w * -vy  # r x H (rz = 0), then k_flap w (e3 x v)
        my += -rx * hz + k_flap * w * vx
        mz += rx * hy - ry * hx
    return fx, fy, fz, mx, my, mz


@jit_inline
def attachment_moment(fn: float, fe: float, fd: float, cf: float, sf: float, ct: float,
                      st: float, cp: float, sp: float, rx: float, ry: float,
                      rz: float) -> tuple[float, float, float]:
    """The moment (N m, body FRD) of a force (N, NED) at ``r`` (m, body FRD) from the centre of
    gravity: r x (R^T F), R = R_world_body (Z-Y-X Euler angles, given by their cosines and
    sines)."""
    bx = ct * cp * fn + ct * sp * fe - st * fd
    by = (sf * st * cp - cf * sp) * fn + (sf * st * sp + cf * cp) * fe + sf * ct * fd
    bz = (cf * st * cp + sf * sp) * fn + (cf * st * sp - sf * cp) * fe + cf * ct * fd
    return ry * bz - rz * by, rz * bx - rx * bz, rx * by - ry * bx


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


__all__ = ["MIX", "ROTOR_AXES", "attachment_moment", "body_wrench", "derivative",
           "gain_coefficients", "hover_speed_radps", "linear_gains", "mix", "rotor_aero"]
