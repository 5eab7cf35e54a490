"""The plain Python models behind the reference flight (tests only).

The engine computes all of this in its compiled modules (:mod:`sim_core.engine`): the mixer,
the rigid-body dynamics and their RK4, PID-A and the adaptive gain, the linear plant, the
references, the identification prefilter, the wind (Dryden filter and gust) and the tether.
These are the same models written plainly, one function or class per concern, so that the tests
can check them against closed forms and published constants, and
:mod:`reference_sim` can fly with them: the engine must agree with them within the tolerance
its tests state. ``quad_dynamics`` and ``mix_with_priority`` here are the plain references of
:func:`sim_core.quadrotor.derivative` and :func:`sim_core.quadrotor.mix`.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Sequence
from typing import NamedTuple

import numpy as np

from sim_core.controller import derivative_filter, pid_coefficients
from sim_core.estimator import prefilter_coefficients
from sim_core.layout import DRAWS_PER_STEP
from sim_core.params import PIDAGains, QuadParams, References, WindParams
from sim_core.quadrotor import MIX
from sim_core.wind import (
    ALT_BUCKET_M,
    ALT_TOLERANCE_M,
    FT_M,
    H_MAX_FT,
    H_MIN_FT,
    TURBULENCE_LEVELS,
    W20_KT,
    _coefficients,
    _Coeffs,
    airspeed_for_turbulence,
)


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
    k_d: float = 0.0  # rotor drag, in plane (RotorPy's k_d)
    k_z: float = 0.0  # rotor drag, along the axis
    k_flap: float = 0.0  # blade flapping
    wind_n_mps: float = 0.0
    wind_e_mps: float = 0.0
    wind_d_mps: float = 0.0
    # The cable, held over the step: its force on the quad (NED), the mass the translation is
    # integrated with and the attachment point (body FRD).
    cable: bool = False
    cable_n_N: float = 0.0
    cable_e_N: float = 0.0
    cable_d_N: float = 0.0
    cable_mass_kg: float = 0.0
    attach_x_m: float = 0.0
    attach_y_m: float = 0.0
    attach_z_m: float = 0.0



def static_plant_constants(
    quad: QuadParams, rho_kg_per_m: float, anchor_ne_m: tuple[float, float]
) -> tuple[float, ...]:
    """The parts of :class:`PlantConstants` that change only with the parameters (all but wind)."""
    return (
        quad.mass0_kg, quad.g_mps2, quad.thrust_coeff_N_s2, quad.torque_coeff_N_m_s2,
        quad.arm_length_m, quad.Ixx_kg_m2, quad.Iyy_kg_m2, quad.Izz_kg_m2, quad.Ir_kg_m2,
        rho_kg_per_m, anchor_ne_m[0], anchor_ne_m[1],
        0.5 * quad.air_density_kg_per_m3 * quad.drag_area_m2,
        quad.rotor_drag_kg_per_rad, quad.rotor_drag_z_kg_per_rad, quad.flap_coeff_kg_m_per_rad,
    )


def plant_constants(
    quad: QuadParams, rho_kg_per_m: float, anchor_ne_m: tuple[float, float],
    wind_ned_mps: Sequence[float],
) -> PlantConstants:
    """Bundle the parameters of :func:`quad_dynamics` for one control step."""
    return with_wind(static_plant_constants(quad, rho_kg_per_m, anchor_ne_m), wind_ned_mps)


def with_wind(static: tuple[float, ...], wind_ned_mps: Sequence[float],
              **cable: float) -> PlantConstants:
    """:class:`PlantConstants` from :func:`static_plant_constants`, this step's wind (NED) and,
    with the cable, its force and mass (``cable=True``, ``cable_n_N``, ...)."""
    w_n, w_e, w_d = wind_ned_mps
    return PlantConstants(*static, wind_n_mps=float(w_n), wind_e_mps=float(w_e),
                          wind_d_mps=float(w_d), **cable)


#: f(t, x, u, p) -> xdot, on plain float sequences.
Dynamics = Callable[[float, Sequence[float], Sequence[float], object], list[float]]


# MIX as nested tuples of floats: the priority mixer runs every step, on plain floats.
_MIX_ROWS = tuple(tuple(float(v) for v in row) for row in MIX)


_PRIORITY_GROUPS = ((0, 1), (3,), (2,))


def mix_with_priority(
    omega_trim: float, u: np.ndarray, lo: float, hi: float
) -> tuple[np.ndarray, np.ndarray]:
    """The plain mixer behind :func:`sim_core.quadrotor.mix_with_priority` (see it for the
    contract): roll and pitch first, then altitude, then yaw."""
    uc = u.tolist()
    r, p, y, a = uc
    # The common case first: every rotor inside its limits, nothing to arbitrate.
    w1 = omega_trim + 0.5 * p + 0.25 * y + 0.25 * a
    w2 = omega_trim - 0.5 * r - 0.25 * y + 0.25 * a
    w3 = omega_trim - 0.5 * p + 0.25 * y + 0.25 * a
    w4 = omega_trim + 0.5 * r - 0.25 * y + 0.25 * a
    if lo <= min(w1, w2, w3, w4) and max(w1, w2, w3, w4) <= hi:
        return np.array([w1, w2, w3, w4]), u
    # The collective gives way first: move it (sacrificing altitude) just enough that roll and
    # pitch fit, so a trim at or beyond the motor limit (a tether too heavy) keeps attitude
    # authority instead of leaving every rotor pinned at the limit.
    att = [row[0] * r + row[1] * p for row in _MIX_ROWS]
    lo_b, hi_b = lo - min(att), hi - max(att)
    collective = min(max(omega_trim, lo_b), hi_b) if lo_b <= hi_b else 0.5 * (lo + hi)
    base = [collective] * 4
    scale = [1.0, 1.0, 1.0, 1.0]
    for cols in _PRIORITY_GROUPS:
        v = [sum(row[c] * uc[c] for c in cols) for row in _MIX_ROWS]
        a = 1.0
        for b_i, v_i in zip(base, v, strict=True):
            if v_i > 0.0:
                a = min(a, (hi - b_i) / v_i)
            elif v_i < 0.0:
                a = min(a, (lo - b_i) / v_i)
        a = max(a, 0.0)
        for c in cols:
            scale[c] = a
        base = [min(max(b_i + a * v_i, lo), hi) for b_i, v_i in zip(base, v, strict=True)]
    if scale == [1.0, 1.0, 1.0, 1.0] and collective == omega_trim:
        return np.array(base), u
    applied = u * np.array(scale)
    # A moved collective is altitude input given up (+-u/4 on each rotor): it is applied too.
    applied[3] += 4.0 * (collective - omega_trim)
    return np.array(base), applied


def quad_dynamics(
    t: float, x: Sequence[float], omega_radps: Sequence[float], p: PlantConstants
) -> list[float]:
    """The plain dynamics behind :func:`sim_core.quadrotor.derivative` (see it for the
    contract, frames and units); raises where Python's trigonometry or division does."""
    n, e, dn, vn, ve, vd, phi, theta, psi, pr, qr, rr = x
    w1, w2, w3, w4 = omega_radps
    m0, g, b, d, L, Ixx, Iyy, Izz, Ir = p[:9]
    s1, s2, s3, s4 = w1 * w1, w2 * w2, w3 * w3, w4 * w4
    U1 = b * (s1 + s2 + s3 + s4)  # eq. 8
    U2 = L * b * (s4 - s2)
    U3 = L * b * (s1 - s3)
    U4 = d * (s1 + s3 - s2 - s4)
    rotor_sum = w2 + w4 - w1 - w3

    cf, sf = math.cos(phi), math.sin(phi)
    ct, st = math.cos(theta), math.sin(theta)
    cp, sp = math.cos(psi), math.sin(psi)
    if ct == 0.0:
        raise ZeroDivisionError("pitch at +-90 degrees")
    R = [[ct * cp, sf * st * cp - cf * sp, cf * st * cp + sf * sp],
         [ct * sp, sf * st * sp + cf * cp, cf * st * sp - sf * cp],
         [-st, sf * ct, cf * ct]]  # R_world_body, Z-Y-X

    if p.cable:
        mass = p.cable_mass_kg
        ftn, fte, ftd = p.cable_n_N, p.cable_e_N, p.cable_d_N
        fb = [R[0][i] * ftn + R[1][i] * fte + R[2][i] * ftd for i in range(3)]  # R^T F
        r = (p.attach_x_m, p.attach_y_m, p.attach_z_m)
        m_att = (r[1] * fb[2] - r[2] * fb[1], r[2] * fb[0] - r[0] * fb[2],
                 r[0] * fb[1] - r[1] * fb[0])
    else:
        dx, dy, dz = n - p.anchor_n_m, e - p.anchor_e_m, dn
        length = math.sqrt(dx * dx + dy * dy + dz * dz)
        mass = m0 + p.rho_kg_per_m * length
        if length > 1e-9:
            pull = -p.rho_kg_per_m * g  # tether weight rho g l along (dx, dy, dz) / l
            ftn, fte, ftd = pull * dx, pull * dy, pull * dz
        else:
            ftn = fte = ftd = 0.0
        m_att = (0.0, 0.0, 0.0)

    rn, re, rd = vn - p.wind_n_mps, ve - p.wind_e_mps, vd - p.wind_d_mps
    drag = p.half_rho_air_cda * math.sqrt(rn * rn + re * re + rd * rd)
    vb = [R[0][i] * rn + R[1][i] * re + R[2][i] * rd for i in range(3)]  # air-relative, body
    # Each rotor's H-force -Omega K v_i and flapping moment k_flap Omega (e3 x v_i) at its local
    # airspeed v_i = v_b + omega x r_i (RotorPy's multirotor, the flapping nose up into the wind).
    H = [0.0, 0.0, 0.0]
    M_aero = [0.0, 0.0, 0.0]
    for w, (ax, ay) in zip((w1, w2, w3, w4), ((1, 0), (0, 1), (-1, 0), (0, -1)), strict=True):
        rx, ry = ax * L, ay * L
        v = (vb[0] - rr * ry, vb[1] + rr * rx, vb[2] + pr * ry - qr * rx)
        h = (-w * p.k_d * v[0], -w * p.k_d * v[1], -w * p.k_z * v[2])
        H = [H[0] + h[0], H[1] + h[1], H[2] + h[2]]
        M_aero[0] += ry * h[2] - p.k_flap * w * v[1]
        M_aero[1] += -rx * h[2] + p.k_flap * w * v[0]
        M_aero[2] += rx * h[1] - ry * h[0]

    F_body = (H[0], H[1], H[2] - U1)  # thrust -U1 along body z, and the H-force
    F = [R[i][0] * F_body[0] + R[i][1] * F_body[1] + R[i][2] * F_body[2] for i in range(3)]
    inv_m = 1.0 / mass
    an = (F[0] + ftn - drag * rn) * inv_m
    ae = (F[1] + fte - drag * re) * inv_m
    ad = (F[2] + ftd - drag * rd + m0 * g) * inv_m

    sq_cr = sf * qr + cf * rr
    phi_dot = pr + st / ct * sq_cr  # eq. 2
    theta_dot = cf * qr - sf * rr
    psi_dot = sq_cr / ct

    p_dot = ((Iyy - Izz) * qr * rr - Ir * qr * rotor_sum + U2 + M_aero[0] + m_att[0]) / Ixx
    q_dot = ((Izz - Ixx) * pr * rr + Ir * pr * rotor_sum + U3 + M_aero[1] + m_att[1]) / Iyy
    r_dot = ((Ixx - Iyy) * pr * qr + U4 + M_aero[2] + m_att[2]) / Izz
    return [vn, ve, vd, an, ae, ad, phi_dot, theta_dot, psi_dot, p_dot, q_dot, r_dot]


def rk4_step(
    f: Dynamics, t: float, x: Sequence[float], u: Sequence[float], p: object, h: float
) -> list[float]:
    """One classical Runge-Kutta step of ``xdot = f(t, x, u, p)`` with ``u`` held constant.

    Works on plain float sequences: for a 12-state quad that is several times faster than numpy
    arrays of that size.
    """
    k1 = f(t, x, u, p)
    x2 = [xi + 0.5 * h * ki for xi, ki in zip(x, k1, strict=False)]
    k2 = f(t + 0.5 * h, x2, u, p)
    x3 = [xi + 0.5 * h * ki for xi, ki in zip(x, k2, strict=False)]
    k3 = f(t + 0.5 * h, x3, u, p)
    x4 = [xi + h * ki for xi, ki in zip(x, k3, strict=False)]
    k4 = f(t + h, x4, u, p)
    return [
        xi + h / 6.0 * (a + 2.0 * b + 2.0 * c + d)
        for xi, a, b, c, d in zip(x, k1, k2, k3, k4, strict=False)
    ]


def integrate(
    f: Dynamics, t: float, x: Sequence[float], u: Sequence[float], p: object, h: float, n: int
) -> list[float]:
    """``n`` RK4 steps of size ``h`` from ``(t, x)``; returns the state at ``t + n h``."""
    xs = list(x)
    for i in range(n):
        xs = rk4_step(f, t + i * h, xs, u, p, h)
    return xs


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
    M_min: np.ndarray,
    M_max: np.ndarray,
    T_s: float,
    slew_per_s: float = np.inf,
) -> np.ndarray:
    """M = (T^2/2) / b_hat, kept inside [M_min, M_max].

    A non-positive or non-finite b_hat would flip or blow up the loop: the previous M is kept.
    M may change by at most a fraction ``slew_per_s`` of itself per second, so one bad sample
    cannot kick the loop gain.
    """
    half_T2 = 0.5 * T_s * T_s
    slew = slew_per_s * T_s
    out = []
    for b, M_prev, lo, hi in zip(b_hat.tolist(), M_previous.tolist(), M_min.tolist(),
                                 M_max.tolist(), strict=True):
        M = half_T2 / b if 0.0 < b < math.inf else M_prev  # also False for NaN
        if not math.isfinite(M):
            M = M_prev
        if slew < math.inf:
            step = slew * abs(M_prev)
            M = min(max(M, M_prev - step), M_prev + step)
        out.append(min(max(M, lo), hi))
    return np.array(out)


def step_channels(
    y: np.ndarray, ydot: np.ndarray, accel: np.ndarray, T_s: float
) -> tuple[np.ndarray, np.ndarray]:
    """Advance double integrators by one step with the acceleration held (exact ZOH).

    Parameters
    ----------
    y, ydot, accel : numpy.ndarray, shape (n,)
        Outputs, their rates, and the accelerations K u + disturbance held over the step.
    """
    return y + T_s * ydot + (0.5 * T_s * T_s) * accel, ydot + T_s * accel


def step_pinned_altitude(h: float, v: float, a0: float, kappa: float,
                         T_s: float) -> tuple[float, float]:
    """h'' = a0 - kappa (h - h0) over one step from (h0, v): the harmonic oscillator's exact
    solution, the linear plant's altitude while the motor limits pin the collective."""
    w = math.sqrt(kappa)
    # 1 - cos(wT) as 2 sin^2(wT/2): the difference of two numbers near 1 loses digits.
    half = math.sin(0.5 * w * T_s)
    one_minus_cos = 2.0 * half * half
    return (h + v * math.sin(w * T_s) / w + a0 * one_minus_cos / kappa,
            v * math.cos(w * T_s) + a0 * math.sin(w * T_s) / w)


def horizontal_accel_ned(phi: float, theta: float, psi: float, g_mps2: float) -> tuple[float, float]:
    """Small-tilt horizontal acceleration (north, east) of a hovering quad, from eq. 1 linearised.

    Thrust m g along the tilted body axis: a = -g (theta cos psi + phi sin psi, theta sin psi -
    phi cos psi). Used only so the linear plant has a position to draw.
    """
    c, s = math.cos(psi), math.sin(psi)
    return -g_mps2 * (theta * c + phi * s), -g_mps2 * (theta * s - phi * c)


def reference_values(t_s: float, refs: References) -> np.ndarray:
    """Roll, pitch, yaw (rad) and altitude (m) references at time ``t_s``, shape (4,).

    With the defaults these are the paper's: sin(2t), sin(t + pi/2), pi/6, and 10 t / 65 up to
    65 s, then holding 10 m (the paper does not say what follows the climb).
    """
    roll = refs.roll_amp_rad * math.sin(refs.roll_freq_radps * t_s + refs.roll_phase_rad)
    pitch = refs.pitch_amp_rad * math.sin(refs.pitch_freq_radps * t_s + refs.pitch_phase_rad)
    yaw = refs.yaw_setpoint_rad + refs.yaw_amp_rad * math.sin(
        refs.yaw_freq_radps * t_s + refs.yaw_phase_rad
    )
    alt = refs.alt_target_m * min(t_s / refs.alt_climb_time_s, 1.0)
    return np.array([roll + refs.roll_offset_rad, pitch + refs.pitch_offset_rad, yaw, alt])


class Prefilter:
    """Second-order Butterworth low-pass applied alike to a channel's output and input data.

    Filtering y and u with the same L(q) leaves the ARX relation A (L y) = B (L u) + L e intact,
    while it removes the high-frequency sensor noise that the second difference in eq. 14 would
    otherwise amplify into a large equation error correlated with the regressors (the bias of
    least squares on noisy closed-loop data). A cutoff of 0 passes the data through unchanged,
    the paper's raw algorithm.

    Parameters
    ----------
    cutoff_radps : float
        Cut-off angular frequency; 0 disables the filter.
    T_s : float
        Sample time.
    shape : tuple of int
        Shape of the signal array filtered at each call.
    """

    def __init__(self, cutoff_radps: float, T_s: float, shape: tuple[int, ...]) -> None:
        self.enabled = cutoff_radps > 0.0
        self.shape = shape
        self.z1 = np.zeros(shape)
        self.z2 = np.zeros(shape)
        self.started = False
        coefficients = prefilter_coefficients(cutoff_radps, T_s)
        if coefficients is not None:
            self.b0, self.b1, self.b2, self.a1, self.a2 = coefficients

    def __call__(self, v: np.ndarray) -> np.ndarray:
        """Filter one sample of every signal (transposed direct form II)."""
        if not self.enabled:
            return v
        if not self.started:
            # Start in steady state at the first sample, so a non-zero start is not a step.
            self.z1 = v * (1.0 - self.b0)
            self.z2 = v * (self.b2 - self.a2)
            self.started = True
        out = self.b0 * v + self.z1
        self.z1 = self.b1 * v - self.a1 * out + self.z2
        self.z2 = self.b2 * v - self.a2 * out
        return out


def gust_1cos(t_s: float, amplitude_mps: float, start_s: float, length_s: float) -> float:
    """Discrete 1-cosine gust magnitude.

    Parameters
    ----------
    t_s : float
        Time, s.
    amplitude_mps : float
        Peak gust speed A, m/s, reached at the midpoint ``start_s + length_s / 2``.
    start_s : float
        Gust onset, s.
    length_s : float
        Gust duration, s. A non-positive duration means no gust.

    Returns
    -------
    float
        ``A/2 (1 - cos(2 pi (t - start) / length))`` for ``start <= t <= start + length``, else 0;
        m/s.
    """
    if length_s <= 0.0 or t_s < start_s or t_s > start_s + length_s:
        return 0.0
    return 0.5 * amplitude_mps * (1.0 - math.cos(2.0 * math.pi * (t_s - start_s) / length_s))


class Wind:
    """Mean wind + Dryden turbulence + 1-cosine gust, sampled every ``dt_s``.

    Parameters
    ----------
    params : WindParams
        Wind settings; replace them between steps with :meth:`set_params` (or by assigning
        :attr:`params`).
    dt_s : float
        Time between two calls of :meth:`step`, s.
    rng : numpy.random.Generator
        Source of the turbulence white noise; exactly :data:`DRAWS_PER_STEP` standard normals are
        drawn per step.

    Attributes
    ----------
    last_turbulence_mps : numpy.ndarray
        (3,) turbulence part of the last :meth:`step`, world frame, m/s.
    last_gust_mps : numpy.ndarray
        (3,) gust part of the last :meth:`step`, world frame, m/s.

    Notes
    -----
    The filter states are dimensionless with a stationary covariance independent of altitude, speed
    and level (see :func:`dryden_discrete`); sigma only enters the output gain. Keeping the states
    when the coefficients change is therefore the same as scaling sigma-valued states by
    ``sigma_new / sigma_old``, and it also works from ``"none"`` (sigma = 0): the states keep
    evolving, so turbulence switched on mid-flight is stationary at once.
    """

    def __init__(self, params: WindParams, dt_s: float, rng: np.random.Generator) -> None:
        if not (math.isfinite(dt_s) and dt_s > 0.0):
            raise ValueError(f"dt_s: must be finite and > 0, got {dt_s!r}")
        self._dt = float(dt_s)
        self._coeffs: _Coeffs = ()
        # Altitude the coefficients were computed at; NaN forces a computation at the next step.
        self._alt_ref = math.nan
        self._last = (0.0, 0.0, 0.0, 0.0, 0.0)
        self.set_params(params)
        self.reset(rng)

    @property
    def params(self) -> WindParams:
        """Current wind settings; assigning is the same as :meth:`set_params`."""
        return self._params

    @params.setter
    def params(self, params: WindParams) -> None:
        self.set_params(params)

    @property
    def dt_s(self) -> float:
        """Time step the turbulence advances per :meth:`step`, s."""
        return self._dt

    def set_params(self, params: WindParams) -> None:
        """Swap in new wind settings.

        The filter states are kept; the coefficients are recomputed at the next :meth:`step`.

        Raises
        ------
        ValueError
            If ``params.turbulence`` is not a known level.
        """
        if params.turbulence not in W20_KT:
            raise ValueError(
                f"turbulence: must be one of {', '.join(TURBULENCE_LEVELS)}, "
                f"got {params.turbulence!r}"
            )
        self._params = params
        self._cos = math.cos(params.dir_rad)
        self._sin = math.sin(params.dir_rad)
        self._mean = (params.speed_mps * self._cos, params.speed_mps * self._sin)
        self._V = airspeed_for_turbulence(params)
        self._alt_ref = math.nan

    @property
    def last_turbulence_mps(self) -> np.ndarray:
        """(3,) the turbulence part of the last step, world frame, m/s."""
        return np.array(self._last[:3])

    @property
    def last_gust_mps(self) -> np.ndarray:
        """(3,) the gust part of the last step, world frame, m/s."""
        return np.array((self._last[3], self._last[4], 0.0))

    def reset(self, rng: np.random.Generator) -> None:
        """Zero the filter states and take a new random generator.

        Parameters
        ----------
        rng : numpy.random.Generator
            Generator for the turbulence noise from now on.
        """
        self._rng = rng
        self._xu = 0.0
        self._xv1 = self._xv2 = 0.0
        self._xw1 = self._xw2 = 0.0
        self._last = (0.0, 0.0, 0.0, 0.0, 0.0)

    def _update_coefficients(self, altitude_m: float) -> None:
        """Fetch or compute the filter coefficients for the current settings and altitude."""
        # Clamp first: below 10 ft or above 1000 ft the model is flat, so no recompute is needed.
        alt = min(max(altitude_m, H_MIN_FT * FT_M), H_MAX_FT * FT_M)
        bucket = round(alt / ALT_BUCKET_M)
        alt_bucket = bucket * ALT_BUCKET_M
        self._coeffs = _coefficients(self._params.turbulence, alt_bucket, self._V, self._dt)
        # Measured from the altitude the coefficients belong to, so they are never more than
        # ALT_TOLERANCE_M off the (clamped) altitude in use.
        self._alt_ref = alt_bucket

    def step(self, t_s: float, altitude_m: float) -> np.ndarray:
        """Wind velocity at time ``t_s`` and altitude ``altitude_m``, then advance by ``dt_s``.

        Parameters
        ----------
        t_s : float
            Simulation time, s; it only positions the gust (turbulence advances by ``dt_s`` per
            call regardless).
        altitude_m : float
            Height above ground, m; sets the Dryden intensities and scale lengths.

        Returns
        -------
        numpy.ndarray
            (3,) wind velocity in the world frame, m/s: mean + turbulence + gust.
        """
        alt_ref = self._alt_ref
        # A NaN reference fails this comparison, forcing the first computation after set_params.
        if not (abs(altitude_m - alt_ref) <= ALT_TOLERANCE_M):
            clamped = min(max(altitude_m, H_MIN_FT * FT_M), H_MAX_FT * FT_M)
            if not (abs(clamped - alt_ref) <= ALT_TOLERANCE_M):
                self._update_coefficients(altitude_m)
        (pu, lu, cu,
         v00, v01, v10, v11, lv00, lv10, lv11, cv0, cv1,
         w00, w01, w10, w11, lw00, lw10, lw11, cw0, cw1) = self._coeffs

        # Output of the current state, then advance: the wind at t_s depends on noise before t_s.
        xu, xv1, xv2, xw1, xw2 = self._xu, self._xv1, self._xv2, self._xw1, self._xw2
        tu = cu * xu
        tv = cv0 * xv1 + cv1 * xv2
        tw = cw0 * xw1 + cw1 * xw2
        n0, n1, n2, n3, n4 = self._rng.standard_normal(DRAWS_PER_STEP).tolist()
        self._xu = pu * xu + lu * n0
        self._xv1 = v00 * xv1 + v01 * xv2 + lv00 * n1
        self._xv2 = v10 * xv1 + v11 * xv2 + (lv10 * n1 + lv11 * n2)
        self._xw1 = w00 * xw1 + w01 * xw2 + lw00 * n3
        self._xw2 = w10 * xw1 + w11 * xw2 + (lw10 * n3 + lw11 * n4)

        c, s = self._cos, self._sin
        # Wind axes to world: u along (c, s), v along (-s, c), w along z.
        turb_x = tu * c - tv * s
        turb_y = tu * s + tv * c
        p = self._params
        g = gust_1cos(t_s, p.gust_amplitude_mps, p.gust_start_s, p.gust_length_s)
        gust_x = g * c
        gust_y = g * s
        self._last = (turb_x, turb_y, tw, gust_x, gust_y)
        mx, my = self._mean
        return np.array((mx + turb_x + gust_x, my + turb_y + gust_y, tw))


def carried_mass_kg(mass0_kg: float, density_kg_per_m: float, length_m: float) -> float:
    """Eq. 24, m = m0 + rho h: the quad carries the whole paid-out tether."""
    return mass0_kg + density_kg_per_m * max(length_m, 0.0)


def tether_length_m(dx_m: float, dy_m: float, height_m: float) -> float:
    """Straight-line length from the anchor to the quad (the tether never goes slack here)."""
    return math.sqrt(dx_m * dx_m + dy_m * dy_m + max(height_m, 0.0) ** 2)


def tether_force_N(density_kg_per_m: float, length_m: float, g_mps2: float) -> float:
    """Magnitude of the tether's pull on the quad: its whole weight, rho g l."""
    return density_kg_per_m * g_mps2 * length_m
