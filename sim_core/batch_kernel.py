"""The batch engine's compiled kernel: N flights stepped along a leading flight axis.

Struct-of-arrays: every per-flight parameter, state and metric is a row of a 2-D array (the
column layouts are the ``FP_*``, ``IP_*``, ``SF_*``, ``SI_*``, ``MP_*``, ``ME_*`` and ``AC_*``
constants below), so a batch mixes plants, estimators, model structures, densities, winds and
seeds freely. The estimators are :mod:`sim_core.rls_kernel`'s row functions, the very code
behind :mod:`sim_core.estimator`'s batch functions. This kernel is the engine: the live simulation
(:class:`sim_core.simulation.Simulation`, its flight and twin a batch of two) and the sweeps step
their flights here. The tests hold it to a plain Python reference (tests/sim_core/reference_sim.py)
step by step, bit for bit: scalar loops with every operation in the reference's order.

The random draws are made in numpy by the caller (each member's own Generators, exactly as
:class:`~sim_core.simulation.Simulation` draws them); the filtering (Dryden, dither hold) and
everything else happen here. Compiled with ``cache=True`` and ``nogil=True``.
"""

from __future__ import annotations

import math

import numpy as np
from numba import njit

from .params import ESTIMATORS
from .rls_kernel import (
    N_ROW_PAR,
    ROW_EFRA,
    ROW_KALMAN,
    ROW_NLMS,
    ROW_RLS,
    bound_trace_rows,
    rls_row,
    update_row,
    window_row,
    work_size,
)

# --- per-flight float parameters (fp) --------------------------------------------------------
FP_T = 0
FP_M0, FP_G, FP_FOUR_B, FP_RHO, FP_ANCHOR_X, FP_ANCHOR_Y = 1, 2, 3, 4, 5, 6
FP_GAIN_COEF = 7  # 4: K / Omega per channel (the altitude one also times m)
FP_M_NOM = 11  # 4: 1/K at m0
FP_B0 = 15  # 4: model b1 at m0, the normalisation of b
FP_OMEGA_MIN, FP_OMEGA_MAX, FP_DRAG = 19, 20, 21  # DRAG: 0.5 rho_air C_d A
FP_STATIC = 22  # 13: static_plant_constants (nonlinear plant)
FP_FORGET, FP_TMAX, FP_ALPHA, FP_BETA, FP_DELTA, FP_MU, FP_P0 = 35, 36, 37, 38, 39, 40, 41
FP_KQ = 42  # 4: Kalman Q (first n used)
FP_KR = 46  # 4: Kalman R per channel
FP_BAND, FP_ADAPT_AFTER, FP_SLEW = 50, 51, 52
FP_PID = 53  # 8: f00 f01 f10 f11 g0 g1 w^2 2 zeta w
FP_KP, FP_KI, FP_KD, FP_KA, FP_ILIM = 61, 62, 63, 64, 65
FP_PF = 66  # 5: prefilter b0 b1 b2 a1 a2
FP_TMIN = 71  # trace floor of bound_trace (tmax 1e-14)
FP_TWO = 72  # the number 2.0 (see the tether length)
N_FP = 73

# --- per-flight int parameters (ip) ----------------------------------------------------------
IP_PLANT, IP_KIND, IP_N, IP_GAIN_SRC, IP_ADAPTIVE, IP_PREFILTER = 0, 1, 2, 3, 4, 5
IP_HOLD, IP_NSUB, IP_WINDOW, IP_MEMBER, IP_IDENTIFY = 6, 7, 8, 9, 10
N_IP = 11
KINDS: tuple[str, ...] = ESTIMATORS  # IP_KIND is the index of the estimator in this tuple
K_RLS, K_FORGET, K_EFRA, K_KALMAN, K_WINDOW, K_NLMS = (
    KINDS.index(k) for k in ("rls", "forgetting", "efra", "kalman", "window", "nlms"))

# --- per-flight float state (sf) -------------------------------------------------------------
SF_Y, SF_YDOT, SF_HORIZ = 0, 4, 8  # 4 each: linear plant
SF_X = 12  # 12: nonlinear plant
SF_M = 24  # 4
SF_XREG = 28  # 16: regressors X[c, j] at 28 + 4 c + j
SF_Z1, SF_Z2 = 44, 52  # 8 each: prefilter states of (y, u) rows, 4 channels each
SF_ULAST, SF_OMEGA = 60, 64  # 4 each
SF_INT, SF_EF, SF_EDOT, SF_EDDOT, SF_EPREV = 68, 72, 76, 80, 84  # 4 each: PID-A
SF_RES = 88  # 4: a-priori residual
SF_PRIOR = 92  # 16: window prior theta_n[c, j] at 92 + 4 c + j
N_SF = 108

# --- per-flight int state (si) ---------------------------------------------------------------
SI_FREEZE, SI_CLIPPED, SI_BAND = 0, 4, 8  # 4 each
SI_PF_STARTED, SI_PID_STARTED = 12, 13
SI_POS = 14  # 4: window write slot per channel
N_SI = 18

# --- per-member environment parameters (mp) and state (me) -----------------------------------
MP_T = 0
MP_REFS = 1  # 14: roll amp freq phase offset, pitch amp freq phase offset, yaw amp freq phase
#              setpoint, alt target, climb time
MP_MX, MP_MY, MP_COS, MP_SIN = 15, 16, 17, 18
MP_GUST_A, MP_GUST_START, MP_GUST_LEN = 19, 20, 21
MP_TURB, MP_TABLE = 22, 23  # turbulence on (0/1), index of its coefficient table
MP_HMIN, MP_HMAX, MP_TOL, MP_BUCKET = 24, 25, 26, 27
N_MP = 28
ME_XU, ME_XV1, ME_XV2, ME_XW1, ME_XW2, ME_ALT_REF, ME_BUCKET = 0, 1, 2, 3, 4, 5, 6
N_ME = 7

# --- per-flight metric accumulators (ac) -----------------------------------------------------
AC_SUMSQ = 0  # 4: sum of squared tracking error after the transient
AC_COUNT, AC_FAULT, AC_SAT, AC_DIVERGED, AC_MASS = 4, 5, 6, 7, 8
N_AC = 9

# --- a recorded frame's slots (rec); the caller maps them onto telemetry's field order --------
R_MASS, R_LENGTH, R_RHO, R_FORCE, R_FAULT = 0, 1, 2, 3, 4
R_OMEGA = 5  # 4
R_GEOM = 9  # 9: x y z vx vy vz wind_x wind_y wind_z
R_CH = 18  # 15 per channel, in this order:
#: The telemetry fields of slots R_MASS .. R_GEOM + 8, in slot order.
FLIGHT_SLOTS: tuple[str, ...] = (
    "mass_kg", "tether_length_m", "tether_density_kg_per_m", "tether_force_N", "fault",
    *(f"omega_{i}_radps" for i in range(1, 5)),
    "x_m", "y_m", "z_m", "vx_mps", "vy_mps", "vz_mps", "wind_x_mps", "wind_y_mps", "wind_z_mps")
CH_SLOTS: tuple[str, ...] = ("y", "ref", "meas", "u", "a1", "a2", "b1", "b2", "b1_model", "M",
                             "M_ideal", "trace_P", "residual", "band_hit", "frozen")
N_REC = R_CH + 4 * len(CH_SLOTS)

FAULT_NAN, FAULT_SATURATION, FAULT_GROUND, FAULT_ATTITUDE, FAULT_BAND = 1, 2, 4, 8, 16
HALF_PI = math.pi / 2
TWO_PI = 2.0 * math.pi


def _pymax(a: float, b: float) -> float:
    """Python's ``max(a, b)``: ``b`` only if ``b > a`` (so a NaN ``a`` survives)."""
    return b if b > a else a


def _pymin(a: float, b: float) -> float:
    """Python's ``min(a, b)``: ``b`` only if ``b < a``."""
    return b if b < a else a


pymax = njit(cache=True, nogil=True, error_model="numpy")(_pymax)
pymin = njit(cache=True, nogil=True, error_model="numpy")(_pymin)


@njit(cache=True, nogil=True, error_model="numpy")
def environment_block(k0: int, n: int, mp: np.ndarray, me: np.ndarray, tables: np.ndarray,
                      normals: np.ndarray, dither: np.ndarray, refs_out: np.ndarray,
                      wind_out: np.ndarray) -> None:
    """References (with dither) and wind of every member for steps k0 .. k0 + n - 1.

    ``normals`` (M, n, 5) are each member's wind draws (unused without turbulence), ``dither``
    (M, n, 4) the PRBS values; writes ``refs_out`` (M, n, 4) and ``wind_out`` (M, n, 3).
    """
    for m in range(mp.shape[0]):
        p = mp[m]
        T = p[MP_T]
        turb = p[MP_TURB] != 0.0
        table = int(p[MP_TABLE])
        xu, xv1, xv2 = me[m, ME_XU], me[m, ME_XV1], me[m, ME_XV2]
        xw1, xw2 = me[m, ME_XW1], me[m, ME_XW2]
        alt_ref = me[m, ME_ALT_REF]
        bucket = int(me[m, ME_BUCKET])
        hmin, hmax, tol = p[MP_HMIN], p[MP_HMAX], p[MP_TOL]
        for j in range(n):
            t = (k0 + j) * T
            r = p[MP_REFS:MP_REFS + 14]
            roll = r[0] * math.sin(r[1] * t + r[2])
            pitch = r[4] * math.sin(r[5] * t + r[6])
            yaw = r[11] + r[8] * math.sin(r[9] * t + r[10])
            alt = r[12] * pymin(t / r[13], 1.0)
            refs_out[m, j, 0] = roll + r[3] + dither[m, j, 0]
            refs_out[m, j, 1] = pitch + r[7] + dither[m, j, 1]
            refs_out[m, j, 2] = yaw + dither[m, j, 2]
            refs_out[m, j, 3] = alt + dither[m, j, 3]
            turb_x = turb_y = tw = 0.0
            if turb:
                h = pymax(alt, 0.0)  # the wind sees the reference altitude, before the dither
                if not (abs(h - alt_ref) <= tol):
                    clamped = pymin(pymax(h, hmin), hmax)
                    if not (abs(clamped - alt_ref) <= tol):
                        bucket = int(np.rint(clamped / p[MP_BUCKET]))
                        alt_ref = bucket * p[MP_BUCKET]
                cf = tables[table, bucket]
                tu = cf[2] * xu
                tv = cf[10] * xv1 + cf[11] * xv2
                tw = cf[19] * xw1 + cf[20] * xw2
                n0, n1, n2 = normals[m, j, 0], normals[m, j, 1], normals[m, j, 2]
                n3, n4 = normals[m, j, 3], normals[m, j, 4]
                xu_new = cf[0] * xu + cf[1] * n0
                xv1_new = cf[3] * xv1 + cf[4] * xv2 + cf[7] * n1
                xv2_new = cf[5] * xv1 + cf[6] * xv2 + (cf[8] * n1 + cf[9] * n2)
                xw1_new = cf[12] * xw1 + cf[13] * xw2 + cf[16] * n3
                xw2_new = cf[14] * xw1 + cf[15] * xw2 + (cf[17] * n3 + cf[18] * n4)
                xu, xv1, xv2, xw1, xw2 = xu_new, xv1_new, xv2_new, xw1_new, xw2_new
                c, s = p[MP_COS], p[MP_SIN]
                turb_x = tu * c - tv * s
                turb_y = tu * s + tv * c
            A, start, length = p[MP_GUST_A], p[MP_GUST_START], p[MP_GUST_LEN]
            if length <= 0.0 or t < start or t > start + length:
                g = 0.0
            else:
                g = 0.5 * A * (1.0 - math.cos(TWO_PI * (t - start) / length))
            wind_out[m, j, 0] = p[MP_MX] + turb_x + g * p[MP_COS]
            wind_out[m, j, 1] = p[MP_MY] + turb_y + g * p[MP_SIN]
            wind_out[m, j, 2] = tw
        me[m, ME_XU], me[m, ME_XV1], me[m, ME_XV2] = xu, xv1, xv2
        me[m, ME_XW1], me[m, ME_XW2] = xw1, xw2
        me[m, ME_ALT_REF] = alt_ref
        me[m, ME_BUCKET] = bucket


@njit(cache=True, nogil=True, error_model="numpy")
def _dynamics(src: np.ndarray, so: int, w: np.ndarray, sp: np.ndarray, wn: float, we: float,
              wd: float, out: np.ndarray, oo: int) -> bool:
    """The rigid-body dynamics (:func:`sim_core.quadrotor.quad_dynamics` calls them) of the
    state ``src[so:so + 12]`` into ``out[oo:oo + 12]``; False for an infinite attitude or a pitch
    of +-90 degrees, where there is no derivative."""
    phi, theta, psi = src[so + 6], src[so + 7], src[so + 8]
    if math.isinf(phi) or math.isinf(theta) or math.isinf(psi):
        return False  # math.cos(inf) raises ValueError in Python
    m0, g, b, d, L = sp[0], sp[1], sp[2], sp[3], sp[4]
    Ixx, Iyy, Izz, Ir, rho = sp[5], sp[6], sp[7], sp[8], sp[9]
    anchor_n, anchor_e, half_rho_cda = sp[10], sp[11], sp[12]
    pr, qr, rr = src[so + 9], src[so + 10], src[so + 11]
    w1, w2, w3, w4 = w[0], w[1], w[2], w[3]
    s1, s2, s3, s4 = w1 * w1, w2 * w2, w3 * w3, w4 * w4
    U1 = b * (s1 + s2 + s3 + s4)
    U2 = L * b * (s4 - s2)
    U3 = L * b * (s1 - s3)
    U4 = d * (s1 + s3 - s2 - s4)
    rotor_sum = w2 + w4 - w1 - w3
    cf, sf = math.cos(phi), math.sin(phi)
    ct, st = math.cos(theta), math.sin(theta)
    cp, sp_ = math.cos(psi), math.sin(psi)
    if ct == 0.0:
        return False  # ZeroDivisionError in Python
    dx, dy, dz = src[so] - anchor_n, src[so + 1] - anchor_e, src[so + 2]
    length = math.sqrt(dx * dx + dy * dy + dz * dz)
    mass = m0 + rho * length
    if length > 1e-9:
        pull = -rho * g
        ftn, fte, ftd = pull * dx, pull * dy, pull * dz
    else:
        ftn = fte = ftd = 0.0
    vn, ve, vd = src[so + 3], src[so + 4], src[so + 5]
    rvn, rve, rvd = wn - vn, we - ve, wd - vd
    drag = half_rho_cda * math.sqrt(rvn * rvn + rve * rve + rvd * rvd)
    inv_m = 1.0 / mass
    out[oo], out[oo + 1], out[oo + 2] = vn, ve, vd
    out[oo + 3] = (-U1 * (cf * st * cp + sf * sp_) + ftn + drag * rvn) * inv_m
    out[oo + 4] = (-U1 * (cf * st * sp_ - sf * cp) + fte + drag * rve) * inv_m
    out[oo + 5] = (-U1 * (cf * ct) + ftd + drag * rvd + m0 * g) * inv_m
    sq_cr = sf * qr + cf * rr
    out[oo + 6] = pr + st / ct * sq_cr
    out[oo + 7] = cf * qr - sf * rr
    out[oo + 8] = sq_cr / ct
    out[oo + 9] = ((Iyy - Izz) * qr * rr - Ir * qr * rotor_sum + U2) / Ixx
    out[oo + 10] = ((Izz - Ixx) * pr * rr + Ir * pr * rotor_sum + U3) / Iyy
    out[oo + 11] = ((Ixx - Iyy) * pr * qr + U4) / Izz
    return True


@njit(cache=True, nogil=True, error_model="numpy")
def _rk4(x: np.ndarray, w: np.ndarray, sp: np.ndarray, wn: float, we: float, wd: float,
         h: float, n_sub: int, ws: np.ndarray) -> bool:
    """``n_sub`` classical RK4 steps of the dynamics with the rotor speeds held, in place; False
    where the dynamics have no derivative.

    ``ws`` is scratch space of 60 floats: the stages k1..k4 at 0, 12, 24, 36, the stage state
    at 48.
    """
    for _ in range(n_sub):
        # One call site of _dynamics, its offsets known at run time: with four call sites of
        # constant offsets numba compiled a copy per call, and the cold compile took 36-37 s
        # instead of 27-32 s.
        for stage in range(4):
            src, so = (x, 0) if stage == 0 else (ws, 48)
            if not _dynamics(src, so, w, sp, wn, we, wd, ws, 12 * stage):
                return False
            if stage < 3:
                c = 1.0 if stage == 2 else 0.5
                for i in range(12):
                    ws[48 + i] = x[i] + c * h * ws[12 * stage + i]
        for i in range(12):
            x[i] = x[i] + h / 6.0 * (ws[i] + 2.0 * ws[12 + i] + 2.0 * ws[24 + i] + ws[36 + i])
    return True


ATT, BASE, SCALE, V = 0, 4, 8, 12  # the mixer's scratch layout

# Rows of sim_core.quadrotor.MIX: rotor speed deviation per unit (roll, pitch, yaw, alt) input.
MIX = np.array([[0.0, 0.5, 0.25, 0.25], [-0.5, 0.0, -0.25, 0.25], [0.0, -0.5, 0.25, 0.25],
                [0.5, 0.0, -0.25, 0.25]])


@njit(cache=True, nogil=True, error_model="numpy")
def _mix(trim: float, u: np.ndarray, lo: float, hi: float, omega: np.ndarray,
         applied: np.ndarray, ws: np.ndarray) -> bool:
    """The priority mixer (:func:`sim_core.quadrotor.mix_with_priority` calls it); returns
    whether ``u`` had to give.

    Writes the rotor speeds to ``omega`` and the realised inputs to ``applied``; ``ws`` is
    scratch space of 16 floats (the attitude parts, base speeds, scales and the group's
    rotor deviations at ATT, BASE, SCALE and V).
    """
    r, p, y, a = u[0], u[1], u[2], u[3]
    w1 = trim + 0.5 * p + 0.25 * y + 0.25 * a
    w2 = trim - 0.5 * r - 0.25 * y + 0.25 * a
    w3 = trim - 0.5 * p + 0.25 * y + 0.25 * a
    w4 = trim + 0.5 * r - 0.25 * y + 0.25 * a
    wmin = pymin(pymin(pymin(w1, w2), w3), w4)
    wmax = pymax(pymax(pymax(w1, w2), w3), w4)
    if lo <= wmin and wmax <= hi:
        omega[0], omega[1], omega[2], omega[3] = w1, w2, w3, w4
        for c in range(4):
            applied[c] = u[c]
        return False
    for i in range(4):
        ws[ATT + i] = MIX[i, 0] * r + MIX[i, 1] * p
    amin = pymin(pymin(pymin(ws[ATT], ws[ATT + 1]), ws[ATT + 2]), ws[ATT + 3])
    amax = pymax(pymax(pymax(ws[ATT], ws[ATT + 1]), ws[ATT + 2]), ws[ATT + 3])
    lo_b, hi_b = lo - amin, hi - amax
    collective = pymin(pymax(trim, lo_b), hi_b) if lo_b <= hi_b else 0.5 * (lo + hi)
    for i in range(4):
        ws[BASE + i] = collective
        ws[SCALE + i] = 1.0
    for group in range(3):
        # Priority: roll and pitch first, then altitude, then yaw.
        for i in range(4):
            if group == 0:
                ws[V + i] = 0 + MIX[i, 0] * u[0] + MIX[i, 1] * u[1]
            elif group == 1:
                ws[V + i] = 0 + MIX[i, 3] * u[3]
            else:
                ws[V + i] = 0 + MIX[i, 2] * u[2]
        g = 1.0
        for i in range(4):
            if ws[V + i] > 0.0:
                g = pymin(g, (hi - ws[BASE + i]) / ws[V + i])
            elif ws[V + i] < 0.0:
                g = pymin(g, (lo - ws[BASE + i]) / ws[V + i])
        g = pymax(g, 0.0)
        if group == 0:
            ws[SCALE] = g
            ws[SCALE + 1] = g
        elif group == 1:
            ws[SCALE + 3] = g
        else:
            ws[SCALE + 2] = g
        for i in range(4):
            ws[BASE + i] = pymin(pymax(ws[BASE + i] + g * ws[V + i], lo), hi)
    for i in range(4):
        omega[i] = ws[BASE + i]
    if (ws[SCALE] == 1.0 and ws[SCALE + 1] == 1.0 and ws[SCALE + 2] == 1.0
            and ws[SCALE + 3] == 1.0
            and collective == trim):
        for c in range(4):
            applied[c] = u[c]
        return False
    for c in range(4):
        applied[c] = u[c] * ws[SCALE + c]
    applied[3] += 4.0 * (collective - trim)
    return True


@njit(cache=True, nogil=True, error_model="numpy")
def _sign(v: float) -> float:
    """numpy's sign: -1, 0, 1, NaN for NaN."""
    if v > 0.0:
        return 1.0
    if v < 0.0:
        return -1.0
    return v  # 0.0 or NaN


@njit(cache=True, nogil=True, error_model="numpy")
def flights_block(k0: int, n: int, fp: np.ndarray, ip: np.ndarray, sf: np.ndarray,
                  si: np.ndarray, theta: np.ndarray, P: np.ndarray, bx: np.ndarray,
                  by: np.ndarray, refs: np.ndarray, noise: np.ndarray, wind: np.ndarray,
                  ac: np.ndarray, hist: np.ndarray, transient_s: float, rec: np.ndarray,
                  rec_every: int, k_base: int) -> None:
    """Step every flight through steps k0 .. k0 + n - 1.

    Parameters
    ----------
    fp, ip : (F, N_FP) float, (F, N_IP) int
        Per-flight parameters; ``ip[f, IP_MEMBER]`` is the row of the member's environment in
        ``refs`` (M, n, 4), ``noise`` (M, n, 4, already scaled) and ``wind`` (M, n, 3).
    sf, si, theta, P, bx, by : state
        (F, N_SF), (F, N_SI), (F, 4, 4), (F, 4, 4, 4), window buffers (F, 4, L, 4), (F, 4, L).
    ac, hist : metrics
        Accumulators (F, N_AC); ``hist`` (F, steps, 4) takes |M/M* - 1| at each step k, in
        ``hist[f, k - k_base]``.
    rec, rec_every, k_base : frames
        The first ``rec.shape[0]`` flights write their frame every ``rec_every`` steps to
        ``rec[f, (k - k_base) // rec_every]`` (N_REC slots); ``rec_every = 0`` records nothing.
        A batch passes ``k_base = 0`` with arrays for the whole run; the live simulation steps
        one step at a time with ``k_base = k0``.
    """
    n_rec = rec.shape[0] if rec_every > 0 else 0
    for f in range(fp.shape[0]):
        _fly(f, k0, n, fp[f], ip[f], sf[f], si[f], theta[f], P[f], bx[f], by[f],
             refs[ip[f, IP_MEMBER]], noise[ip[f, IP_MEMBER]], wind[ip[f, IP_MEMBER]], ac[f],
             hist[f], transient_s, rec[f] if f < n_rec else rec[0], rec_every if f < n_rec else 0,
             k_base)


@njit(cache=True, nogil=True, error_model="numpy")
def _fly(f: int, k0: int, n_steps: int, fp: np.ndarray, ip: np.ndarray, sf: np.ndarray,
         si: np.ndarray, theta: np.ndarray, P: np.ndarray, bx: np.ndarray, by: np.ndarray,
         refs_m: np.ndarray, noise_m: np.ndarray, wind_m: np.ndarray, ac: np.ndarray,
         hist: np.ndarray, transient_s: float, rec: np.ndarray, rec_every: int,
         k_base: int) -> None:
    """One flight through ``n_steps`` steps: measure, identify, control, advance the plant."""
    T = fp[FP_T]
    linear = ip[IP_PLANT] == 0
    kind = ip[IP_KIND]
    npar = ip[IP_N]
    adaptive = ip[IP_ADAPTIVE] != 0
    identify = ip[IP_IDENTIFY] != 0
    hold_steps = ip[IP_HOLD]
    m0, g, four_b, rho = fp[FP_M0], fp[FP_G], fp[FP_FOUR_B], fp[FP_RHO]
    lo, hi = fp[FP_OMEGA_MIN], fp[FP_OMEGA_MAX]
    band = fp[FP_BAND]
    tmax = fp[FP_TMAX]
    half_T2 = 0.5 * T * T
    y_true = np.empty(4)
    y_meas = np.empty(4)
    K = np.empty(4)
    y_id = np.empty(4)
    u_id = np.empty(4)
    active = np.zeros(4, dtype=np.bool_)
    xn = np.empty(4)
    gain = np.empty(4)
    th_phys = np.empty((4, 4))
    error = np.empty(4)
    u_cmd = np.empty(4)
    omega = np.empty(4)
    u = np.empty(4)
    clipped = np.zeros(4, dtype=np.bool_)
    band_hit = np.zeros(4, dtype=np.bool_)
    x = sf[SF_X:SF_X + 12]
    work = np.empty(work_size(4))
    # The row method and its parameters (forgetting, trace_max, alpha, beta, delta, mu, eps).
    row_par = np.zeros(N_ROW_PAR)
    row_par[0] = 1.0 if kind == K_RLS else fp[FP_FORGET]
    row_par[1] = np.inf
    row_par[2], row_par[3], row_par[4] = fp[FP_ALPHA], fp[FP_BETA], fp[FP_DELTA]
    row_par[5], row_par[6] = fp[FP_MU], 1e-9
    if kind == K_KALMAN:
        row_kind = ROW_KALMAN
    elif kind == K_EFRA:
        row_kind = ROW_EFRA
    elif kind == K_NLMS:
        row_kind = ROW_NLMS
    else:
        row_kind = ROW_RLS
    ws = np.empty(60)  # RK4 stages, or the mixer's scratch
    kq = fp[FP_KQ:FP_KQ + 4]
    # Constants as locals: the compiler cannot keep them in registers while it must assume that
    # the state arrays written every step alias the parameter array.
    anchor_x, anchor_y, two = fp[FP_ANCHOR_X], fp[FP_ANCHOR_Y], fp[FP_TWO]
    gc0, gc1, gc2, gc3 = fp[FP_GAIN_COEF], fp[FP_GAIN_COEF + 1], fp[FP_GAIN_COEF + 2], \
        fp[FP_GAIN_COEF + 3]
    f00, f01, f10, f11 = fp[FP_PID], fp[FP_PID + 1], fp[FP_PID + 2], fp[FP_PID + 3]
    g0, g1, w2, zw2 = fp[FP_PID + 4], fp[FP_PID + 5], fp[FP_PID + 6], fp[FP_PID + 7]
    lim, Kp, Ki, Kd, Ka = fp[FP_ILIM], fp[FP_KP], fp[FP_KI], fp[FP_KD], fp[FP_KA]
    adapt_after, slew = fp[FP_ADAPT_AFTER], fp[FP_SLEW] * T
    tmin, drag_c = fp[FP_TMIN], fp[FP_DRAG]
    b0v = np.empty(4)
    M_nom_v = np.empty(4)
    for c in range(4):
        b0v[c] = fp[FP_B0 + c]
        M_nom_v[c] = fp[FP_M_NOM + c]
    prior = sf[SF_PRIOR:SF_PRIOR + 16].reshape((4, 4))
    sp = fp[FP_STATIC:FP_STATIC + 13]
    pf = fp[FP_PF:FP_PF + 5]
    for j in range(n_steps):
        k = k0 + j
        # Outputs and geometry at the start of the step.
        if linear:
            for c in range(4):
                y_true[c] = sf[SF_Y + c]
            px, py, pz = sf[SF_HORIZ], -sf[SF_HORIZ + 1], sf[SF_Y + 3]
            vx, vy, vz = sf[SF_HORIZ + 2], -sf[SF_HORIZ + 3], sf[SF_YDOT + 3]
        else:
            y_true[0], y_true[1], y_true[2], y_true[3] = x[6], x[7], x[8], -x[2]
            px, py, pz, vx, vy, vz = x[0], -x[1], -x[2], x[3], -x[4], -x[5]
        dx, dy = px - anchor_x, py - anchor_y
        # Python's h ** 2 is libm's pow(h, 2.0), which may differ from h * h in the last bit:
        # the exponent comes from a parameter so that LLVM calls pow instead of squaring.
        length = math.sqrt(dx * dx + dy * dy + math.pow(pymax(pz, 0.0), two))
        mass = m0 + rho * pymax(pz if linear else length, 0.0)
        omega_h = math.sqrt(mass * g / four_b)
        K[0], K[1], K[2] = gc0 * omega_h, gc1 * omega_h, gc2 * omega_h
        K[3] = gc3 * omega_h / mass
        for c in range(4):
            y_meas[c] = y_true[c] + noise_m[j, c]
        total = 0.0
        for c in range(4):
            total += y_true[c]
        finite = math.isfinite(total)
        if finite and not linear:
            total = 0.0
            for i in range(12):
                total += x[i]
            finite = math.isfinite(total)

        # Identification on the prefiltered data (eq. 15's regressors).
        if finite:
            if ip[IP_PREFILTER] != 0:
                b0, b1, b2, a1, a2 = pf[0], pf[1], pf[2], pf[3], pf[4]
                if si[SI_PF_STARTED] == 0:
                    for c in range(4):
                        v = y_meas[c]
                        sf[SF_Z1 + c] = v * (1.0 - b0)
                        sf[SF_Z2 + c] = v * (b2 - a2)
                        v = sf[SF_ULAST + c]
                        sf[SF_Z1 + 4 + c] = v * (1.0 - b0)
                        sf[SF_Z2 + 4 + c] = v * (b2 - a2)
                    si[SI_PF_STARTED] = 1
                for row in range(2):
                    for c in range(4):
                        v = y_meas[c] if row == 0 else sf[SF_ULAST + c]
                        i = 4 * row + c
                        out = b0 * v + sf[SF_Z1 + i]
                        sf[SF_Z1 + i] = b1 * v - a1 * out + sf[SF_Z2 + i]
                        sf[SF_Z2 + i] = b2 * v - a2 * out
                        if row == 0:
                            y_id[c] = out
                        else:
                            u_id[c] = out
            else:
                for c in range(4):
                    y_id[c] = y_meas[c]
                    u_id[c] = sf[SF_ULAST + c]
        else:
            for c in range(4):
                y_id[c] = y_meas[c]
                u_id[c] = sf[SF_ULAST + c]
        any_active = False
        for c in range(4):
            base = SF_XREG + 4 * c
            sf[base + 3] = sf[base + 2]
            sf[base + 2] = u_id[c]
            active[c] = finite and si[SI_FREEZE + c] == 0 and k >= 2
            any_active = any_active or active[c]
        if any_active and identify:
            for c in range(4):
                base = SF_XREG + 4 * c
                b0c = b0v[c]
                if npar == 4:
                    xn[0] = sf[base] * 1.0
                    xn[1] = sf[base + 1] * 1.0
                    xn[2] = sf[base + 2] * b0c
                    xn[3] = sf[base + 3] * b0c
                    yn = y_id[c]
                else:
                    xn[0] = sf[base + 2] * b0c
                    xn[1] = sf[base + 3] * b0c
                    yn = y_id[c] - 2.0 * sf[base] + sf[base + 1]
                if kind == K_WINDOW:
                    res, pos = window_row(theta, P, c, npar, xn, yn, active[c], bx, by,
                                          ip[IP_WINDOW], si[SI_POS + c], prior[c], fp[FP_P0],
                                          gain, work)
                    si[SI_POS + c] = pos
                elif npar == 4 and row_kind == ROW_RLS:
                    # The paper's case with n a constant: LLVM unrolls the row's loops (1.5x
                    # the throughput for 2 s more of cold compile; every method unrolled so
                    # doubled the compile).
                    res = rls_row(theta, P, c, 4, xn, yn, active[c], row_par[0], row_par[1],
                                  gain, work)
                else:
                    res = update_row(row_kind, theta, P, c, npar, xn, yn, active[c], row_par,
                                     kq, fp[FP_KR + c], gain, work)
                sf[SF_RES + c] = res
            if kind in (K_RLS, K_FORGET, K_KALMAN):
                if npar == 4:  # a constant n again, for the same reason
                    bound_trace_rows(P, 4, tmax, tmin, work)
                else:
                    bound_trace_rows(P, npar, tmax, tmin, work)
        for c in range(4):
            base = SF_XREG + 4 * c
            sf[base + 1] = sf[base]
            sf[base] = y_id[c]
        # Physical (-a1, -a2, b1, b2) from the normalised estimate.
        for c in range(4):
            b0c = b0v[c]
            if npar == 4:
                th_phys[c, 0] = theta[c, 0] * 1.0
                th_phys[c, 1] = theta[c, 1] * 1.0
                th_phys[c, 2] = theta[c, 2] * b0c
                th_phys[c, 3] = theta[c, 3] * b0c
            else:
                th_phys[c, 0] = 2.0
                th_phys[c, 1] = -1.0
                th_phys[c, 2] = theta[c, 0] * b0c
                th_phys[c, 3] = theta[c, 1] * b0c

        # Adaptive gain M, the band as the last resort.
        any_band = False
        if adaptive and k * T >= adapt_after:
            for c in range(4):
                b_hat = (th_phys[c, 2] if ip[IP_GAIN_SRC] == 0
                         else 0.5 * (th_phys[c, 2] + th_phys[c, 3]))
                M_prev = sf[SF_M + c]
                M_nom = M_nom_v[c]
                Mc = half_T2 / b_hat if 0.0 < b_hat < np.inf else M_prev
                if not math.isfinite(Mc):
                    Mc = M_prev
                if slew < np.inf:
                    step = slew * abs(M_prev)
                    Mc = pymin(pymax(Mc, M_prev - step), M_prev + step)
                Mc = pymin(pymax(Mc, M_nom / band), M_nom * band)
                sf[SF_M + c] = Mc
                at_low = M_nom / band * (1 + 1e-12) >= Mc
                at_high = M_nom * band * (1 - 1e-12) <= Mc
                band_hit[c] = (at_low or at_high) and band > 1.0
                any_band = any_band or band_hit[c]
        else:
            for c in range(4):
                sf[SF_M + c] = M_nom_v[c]
                band_hit[c] = False

        # PID-A, eq. 23, u = Gc M, with the anti-windup hold.
        any_clipped = False
        for c in range(4):
            error[c] = refs_m[j, c] - y_meas[c] if finite else 0.0
            any_clipped = any_clipped or si[SI_CLIPPED + c] != 0
        if si[SI_PID_STARTED] == 0:
            for c in range(4):
                sf[SF_EF + c] = error[c]
                sf[SF_EPREV + c] = error[c]
            si[SI_PID_STARTED] = 1
        total = 0.0
        for c in range(4):
            hold = any_clipped and si[SI_CLIPPED + c] != 0 and (
                _sign(error[c]) == _sign(sf[SF_ULAST + c]))
            ei = error[c]
            drive = sf[SF_EPREV + c] + ei
            ef_old, ed_old = sf[SF_EF + c], sf[SF_EDOT + c]
            ef = f00 * ef_old + f01 * ed_old + g0 * drive
            ed = f10 * ef_old + f11 * ed_old + g1 * drive
            edd = w2 * (ei - ef) - zw2 * ed
            integral = sf[SF_INT + c] if hold else sf[SF_INT + c] + T * ei
            integral = pymin(pymax(integral, -lim), lim)
            sf[SF_EF + c], sf[SF_EDOT + c], sf[SF_EDDOT + c] = ef, ed, edd
            sf[SF_INT + c] = integral
            sf[SF_EPREV + c] = ei
            gc = Kp * ei + Ki * integral + Kd * ed + Ka * edd
            u_cmd[c] = gc * sf[SF_M + c]
            total += u_cmd[c]
        if not math.isfinite(total):
            for c in range(4):
                u_cmd[c] = 0.0

        # Mixer and motor limits.
        if linear:
            trim = omega_h  # the hover speed of the true mass, computed above
        else:
            tilt = pymax(math.cos(y_meas[0]) * math.cos(y_meas[1]), 0.5) if finite else 1.0
            m_est = m0 + rho * pymax(y_meas[3] if finite else 0.0, 0.0)
            trim = math.sqrt(m_est * g / four_b) / math.sqrt(tilt)
        gave = _mix(trim, u_cmd, lo, hi, omega, u, ws)
        saturated = gave or not (lo <= trim <= hi)
        if saturated:
            w1, w2_, w3, w4 = omega[0], omega[1], omega[2], omega[3]
            u[0] = w4 - w2_
            u[1] = w1 - w3
            u[2] = (w1 + w3) - (w2_ + w4)
            u[3] = (w1 + w2_ + w3 + w4) - 4.0 * trim
            for c in range(4):
                clipped[c] = abs(u[c] - u_cmd[c]) > 1e-9 * (1.0 + abs(u_cmd[c]))
        else:
            for c in range(4):
                u[c] = u_cmd[c]
                clipped[c] = False

        # Plant.
        ground = False
        wx, wy, wz = wind_m[j, 0], wind_m[j, 1], wind_m[j, 2]
        if linear:
            rx, ry, rz = wx - vx, wy - vy, wz - vz
            drag = drag_c * math.sqrt(rx * rx + ry * ry + rz * rz) / mass
            for c in range(4):
                acc = K[c] * u[c]
                if c == 3:
                    acc += drag * rz
                yc, ydc = sf[SF_Y + c], sf[SF_YDOT + c]
                sf[SF_Y + c] = yc + T * ydc + half_T2 * acc
                sf[SF_YDOT + c] = ydc + T * acc
            cps, sps = math.cos(y_true[2]), math.sin(y_true[2])
            an = -g * (y_true[1] * cps + y_true[0] * sps)
            ae = -g * (y_true[1] * sps - y_true[0] * cps)
            an += drag * rx
            ae -= drag * ry
            nn, ee = sf[SF_HORIZ], sf[SF_HORIZ + 1]
            vn, ve = sf[SF_HORIZ + 2], sf[SF_HORIZ + 3]
            sf[SF_HORIZ] = nn + T * vn + half_T2 * an
            sf[SF_HORIZ + 2] = vn + T * an
            sf[SF_HORIZ + 1] = ee + T * ve + half_T2 * ae
            sf[SF_HORIZ + 3] = ve + T * ae
            if sf[SF_Y + 3] < 0.0:
                sf[SF_Y + 3] = 0.0
                sf[SF_YDOT + 3] = pymax(sf[SF_YDOT + 3], 0.0)
                ground = True
        else:
            n_sub = ip[IP_NSUB]
            if not _rk4(x, omega, sp, wx, -wy, -wz, T / n_sub, n_sub, ws):
                for i in range(12):
                    x[i] = np.nan
            if x[2] > 0.0:
                x[2] = 0.0
                x[5] = pymin(x[5], 0.0)
                ground = True

        fault = 0
        if not finite:
            fault |= FAULT_NAN
        if saturated:
            fault |= FAULT_SATURATION
        if ground:
            fault |= FAULT_GROUND
        if abs(y_true[0]) > HALF_PI or abs(y_true[1]) > HALF_PI:
            fault |= FAULT_ATTITUDE
        if any_band:
            fault |= FAULT_BAND
        for c in range(4):
            fz = si[SI_FREEZE + c]
            si[SI_FREEZE + c] = hold_steps if clipped[c] else max(fz - 1, 0)
            si[SI_CLIPPED + c] = 1 if clipped[c] else 0
            si[SI_BAND + c] = 1 if band_hit[c] else 0
            sf[SF_ULAST + c] = u[c]
            sf[SF_OMEGA + c] = omega[c]
        if ground:
            si[SI_FREEZE + 3] = hold_steps

        # Metrics.
        if k * T > transient_s:
            for c in range(4):
                e = y_true[c] - refs_m[j, c]
                ac[AC_SUMSQ + c] += e * e
            ac[AC_COUNT] += 1.0
        for c in range(4):
            hist[k - k_base, c] = abs(sf[SF_M + c] / (1.0 / K[c]) - 1.0)
        if fault != 0:
            ac[AC_FAULT] += 1.0
        if fault & FAULT_SATURATION:
            ac[AC_SAT] += 1.0
        if fault & (FAULT_NAN | FAULT_ATTITUDE):
            ac[AC_DIVERGED] = 1.0
        ac[AC_MASS] = mass

        if rec_every > 0 and (k - k_base) % rec_every == 0:
            r = rec[(k - k_base) // rec_every]
            r[R_MASS], r[R_LENGTH], r[R_RHO] = mass, length, rho
            r[R_FORCE] = rho * g * length
            r[R_FAULT] = fault
            for c in range(4):
                r[R_OMEGA + c] = omega[c]
            r[R_GEOM], r[R_GEOM + 1], r[R_GEOM + 2] = px, py, pz
            r[R_GEOM + 3], r[R_GEOM + 4], r[R_GEOM + 5] = vx, vy, vz
            r[R_GEOM + 6], r[R_GEOM + 7], r[R_GEOM + 8] = wx, wy, wz
            for c in range(4):
                b = R_CH + 15 * c
                r[b], r[b + 1], r[b + 2], r[b + 3] = y_true[c], refs_m[j, c], y_meas[c], u[c]
                r[b + 4], r[b + 5] = -th_phys[c, 0], -th_phys[c, 1]
                r[b + 6], r[b + 7] = th_phys[c, 2], th_phys[c, 3]
                r[b + 8] = K[c] * (T * T / 2.0)
                r[b + 9], r[b + 10] = sf[SF_M + c], 1.0 / K[c]
                tr = 0.0
                for i in range(npar):
                    tr += P[c, i, i]
                r[b + 11], r[b + 12] = tr, sf[SF_RES + c]
                r[b + 13] = 1.0 if band_hit[c] else 0.0
                r[b + 14] = 0.0 if active[c] else 1.0


@njit(cache=True, nogil=True, error_model="numpy")
def _select(a: np.ndarray, n: int, k: int) -> float:
    """The ``k``-th smallest of the finite ``a[:n]`` (0-based), by Hoare's quickselect.

    ``a[:n]`` is reordered in place so that ``a[:k] <= a[k] <= a[k + 1:n]``.
    """
    lo, hi = 0, n - 1
    while lo < hi:
        pivot = a[(lo + hi) // 2]
        i, j = lo, hi
        while i <= j:
            while a[i] < pivot:
                i += 1
            while a[j] > pivot:
                j -= 1
            if i <= j:
                a[i], a[j] = a[j], a[i]
                i += 1
                j -= 1
        if k <= j:
            hi = j
        elif k >= i:
            lo = i
        else:
            break
    return a[k]


@njit(cache=True, nogil=True, error_model="numpy")
def medians(hist: np.ndarray, n_steps: int, out: np.ndarray) -> None:
    """Median over the finite entries of ``hist[f, :n_steps, c]`` into ``out[f, c]`` (NaN if none).

    numpy's median, to the bit: the middle value, or the mean ``(a + b) / 2`` of the two. (Its
    numba implementation took 2.6 s of the cold compile.)
    """
    buf = np.empty(n_steps)
    for f in range(hist.shape[0]):
        for c in range(hist.shape[2]):
            m = 0
            for k in range(n_steps):
                v = hist[f, k, c]
                if math.isfinite(v):
                    buf[m] = v
                    m += 1
            if m == 0:
                out[f, c] = np.nan
                continue
            upper = _select(buf, m, m // 2)
            if m % 2 == 1:
                out[f, c] = upper
                continue
            lower = buf[0]  # the largest of the m // 2 values below the upper middle
            for k in range(1, m // 2):
                lower = max(lower, buf[k])
            out[f, c] = (lower + upper) / 2.0
