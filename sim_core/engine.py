"""The engine: N flights stepped through the compiled loop, one line per concern.

Each step of a flight measures its outputs, identifies (:mod:`sim_core.estimator_rows`), adapts
M and runs PID-A (:mod:`sim_core.controller`), mixes (:mod:`sim_core.quadrotor`), advances the
plant (:mod:`sim_core.linear_plant`, or :mod:`sim_core.quadrotor` through
:mod:`sim_core.integrators`), then counts its faults and metrics and records its frame. The
environment (:mod:`sim_core.references`, :mod:`sim_core.wind`) is stepped per member, ahead of
the flights that share it. Every row is one of :mod:`sim_core.layout`'s declarations, so a
batch mixes plants, estimators, model structures, densities, winds and seeds freely. The live
simulation (:class:`sim_core.simulation.Simulation`, its flight and twin a batch of two) and the
sweeps (:mod:`sim_core.batch`) step their flights here.

The random draws are made in numpy by the caller (each member's own Generators); the filtering
(Dryden, dither hold) and everything else happen here. A plain Python flight
(tests/sim_core/reference_sim.py) is the oracle the tests hold this loop to.
"""

from __future__ import annotations

import math

import numpy as np

from ._jit import borrowed, fixed_tuple, jit, jit_inline
from .cable import CABLE_WORK, CW, attached_mass_kg, cable_step
from .controller import adaptive_M, pid_a
from .estimator_rows import (
    bound,
    estimate,
    physical,
    prefilter,
    prefilter_start,
    regression,
    work_size,
)
from .integrators import rk4
from .layout import (
    AC,
    ACCUMULATORS,
    CABLE_PARAMS,
    DRAWS_PER_STEP,
    FLIGHT_CODES,
    FLIGHT_PARAMS,
    FLIGHT_STATE,
    FP,
    FR,
    FRAME_CH,
    IP,
    LC,
    LD,
    LS,
    MAX_CABLE_NODES,
    MP,
    PI,
    PLANT_INPUT,
    SF,
    SI,
    Layout,
)
from .linear_plant import linear_step, pinned_stiffness
from .quadrotor import mix
from .references import references
from .telemetry import FAULT_ATTITUDE, FAULT_BAND, FAULT_GROUND, FAULT_NAN, FAULT_SATURATION
from .tether import carried_mass_kg, straight_length_m
from .wind import wind_step

#: A flight's scalars within a step, by name (the flags are 0 or 1). The vectors that compiled
#: functions take as arrays (the gains K, the inputs, the rotor speeds, the estimator's and the
#: integrator's scratch) are views of their own, taken once per call from :data:`BUFFERS`.
SCRATCH = Layout("scratch", [
    ("y_true", 4), ("y_meas", 4), ("y_id", 4), ("u_id", 4), ("theta_phys", 16), ("active", 4),
    ("clipped", 4), ("band_hit", 4), ("geometry", 6),
    ("tether_N", 1),  # the tether's pull on the quad at the start of the step
    ("invalid", 1),  # 1 when the rotors are too far from the trim for the linear model
])
W, N_SCRATCH = SCRATCH.at, SCRATCH.size
N_FP, N_IP = FLIGHT_PARAMS.size, FLIGHT_CODES.size
N_PI, N_CW, N_CP = PLANT_INPUT.size, CABLE_WORK.size, CABLE_PARAMS.size
HALF_PI = math.pi / 2
#: The most flights a live simulation steps (the flight and its twin).
LIVE_FLIGHTS = 2

#: The step's working arrays, in one buffer the caller makes once and passes to every call
#: (made in every call, they cost a live step a microsecond): the scalars ``w``
#: (:data:`SCRATCH`), the gains K, the commanded and realised inputs, the rotor speeds, the
#: plant's environment, the estimator's regressor, gain and work, the integrator's stages, the
#: cable's attachment state, and the cable's work rows (shared by the flights: each starts from
#: its own tensions).
BUFFERS = Layout("buffers", [
    ("w", N_SCRATCH), ("K", 4), ("u_cmd", 4), ("omega", 4), ("u", 4), ("env", N_PI),
    ("xr", 4), ("gain", 4), ("work", work_size.py_func(4)), ("ws", 5 * FLIGHT_STATE.sizes.x),
    ("att", 9), ("cwork", (MAX_CABLE_NODES + 1) * N_CW),
])
#: The live step's own arrays after :data:`BUFFERS`: one step's draws, dither, references, wind,
#: and the metrics (the accumulators and the |M/M* - 1| history) the live simulation does not
#: keep.
LIVE_BUFFERS = Layout("live_buffers", [
    ("normals", DRAWS_PER_STEP), ("noise", 4), ("dither", 4), ("refs", 4), ("wind", 3),
    ("hist", 4 * LIVE_FLIGHTS), ("ac", ACCUMULATORS.size * LIVE_FLIGHTS),
])
B, BS, LB = BUFFERS.at, BUFFERS.sizes, LIVE_BUFFERS.at
N_BUF, N_LIVE_BUF, N_AC = BUFFERS.size, LIVE_BUFFERS.size, ACCUMULATORS.size


# Inlined into fly_block: every compiled function that calls the loop links and optimises all
# of it again, about 3 s of the cold compile each.
@jit_inline
def environment_block(k0: int, n: int, mp: np.ndarray, me: np.ndarray, tables: np.ndarray,
                      normals: np.ndarray, dither: np.ndarray, refs_out: np.ndarray,
                      wind_out: np.ndarray) -> None:
    """References (with dither) and wind of every member for steps k0 .. k0 + n - 1.

    ``normals`` (M, n, 5) are each member's wind draws (unused without turbulence), ``dither``
    (M, n, 4) the PRBS values; writes ``refs_out`` (M, n, 4) and ``wind_out`` (M, n, 3).
    """
    mp, me, tables, normals = borrowed(mp), borrowed(me), borrowed(tables), borrowed(normals)
    dither, refs_out, wind_out = borrowed(dither), borrowed(refs_out), borrowed(wind_out)
    for m in range(mp.shape[0]):
        p, st, refs, winds, draws = mp[m], me[m], refs_out[m], wind_out[m], normals[m]
        table = tables[int(p[MP.table])]
        for j in range(n):
            t = (k0 + j) * p[MP.T_s]
            references(p, t, refs, j)
            h = max(refs[j, 3], 0.0)  # the wind sees the reference altitude, undithered
            for c in range(4):
                refs[j, c] += dither[m, j, c]
            wind_step(p, st, table, t, h, draws, winds, j)


@jit_inline  # into fly_block, as environment_block
def flights_block(k0: int, n: int, fp: np.ndarray, ip: np.ndarray, sf: np.ndarray,
                  si: np.ndarray, theta: np.ndarray, P: np.ndarray, bx: np.ndarray,
                  by: np.ndarray, refs: np.ndarray, noise: np.ndarray, wind: np.ndarray,
                  ac: np.ndarray, hist: np.ndarray, transient_s: float, rec: np.ndarray,
                  rec_every: int, k_base: int, buf: np.ndarray) -> None:
    """Step every flight through steps k0 .. k0 + n - 1.

    Parameters
    ----------
    fp, ip : (F, FLIGHT_PARAMS.size) float, (F, FLIGHT_CODES.size) int
        Per-flight parameters; ``ip[f, IP.member]`` is the row of the member's environment in
        ``refs`` (M, n, 4), ``noise`` (M, n, 4, already scaled) and ``wind`` (M, n, 3).
    sf, si, theta, P, bx, by : state
        (F, FLIGHT_STATE.size), (F, FLIGHT_FLAGS.size), (F, 4, 4), (F, 4, 4, 4), window buffers
        (F, 4, L, 4), (F, 4, L).
    ac, hist : metrics
        Accumulators (F, ACCUMULATORS.size); ``hist`` (F, steps, 4) takes |M/M* - 1| at each
        step k, in ``hist[f, k - k_base]``.
    rec, rec_every, k_base : frames
        The first ``rec.shape[0]`` flights write their frame (:data:`sim_core.layout.FRAME`)
        every ``rec_every`` steps to ``rec[f, (k - k_base) // rec_every]``; ``rec_every = 0``
        records nothing. A batch passes ``k_base = 0`` with arrays for the whole run; the live
        simulation steps one step at a time with ``k_base = k0``.
    buf : numpy.ndarray, shape (>= BUFFERS.size,)
        The working arrays (:data:`BUFFERS`); zeros the first time.
    """
    n_rec = rec.shape[0] if rec_every > 0 else 0
    # Uncounted views (:func:`sim_core._jit.borrowed`) of what the caller owns for the call.
    fp, ip, sf, si, theta, P = (borrowed(fp), borrowed(ip), borrowed(sf), borrowed(si),
                                borrowed(theta), borrowed(P))
    bx, by, refs, noise, wind = (borrowed(bx), borrowed(by), borrowed(refs), borrowed(noise),
                                 borrowed(wind))
    ac, hist, rec, buf = borrowed(ac), borrowed(hist), borrowed(rec), borrowed(buf)
    w = buf[B.w:B.w + BS.w]
    bufs = (buf[B.K:B.K + BS.K], buf[B.u_cmd:B.u_cmd + BS.u_cmd],
            buf[B.omega:B.omega + BS.omega], buf[B.u:B.u + BS.u], buf[B.env:B.env + BS.env],
            buf[B.xr:B.xr + BS.xr], buf[B.gain:B.gain + BS.gain],
            buf[B.work:B.work + BS.work], buf[B.ws:B.ws + BS.ws], buf[B.att:B.att + BS.att],
            buf[B.cwork:B.cwork + BS.cwork])
    for f in range(fp.shape[0]):
        m = ip[f, IP.member]
        _fly(k0, n, fp[f], ip[f], sf[f], si[f], theta[f], P[f], bx[f], by[f], refs[m], noise[m],
             wind[m], ac[f], hist[f], transient_s, rec[f] if f < n_rec else rec[0],
             rec_every if f < n_rec else 0, k_base, w, bufs)


@jit
def fly_block(k0: int, n: int, mp: np.ndarray, me: np.ndarray, tables: np.ndarray,
              normals: np.ndarray, dither: np.ndarray, refs: np.ndarray, wind: np.ndarray,
              fp: np.ndarray, ip: np.ndarray, sf: np.ndarray, si: np.ndarray, theta: np.ndarray,
              P: np.ndarray, bx: np.ndarray, by: np.ndarray, noise: np.ndarray, ac: np.ndarray,
              hist: np.ndarray, transient_s: float, rec: np.ndarray, rec_every: int,
              k_base: int, buf: np.ndarray) -> None:
    """The environment, then the flights, of steps k0 .. k0 + n - 1: one compiled call (see
    :func:`environment_block` and :func:`flights_block` for the arguments)."""
    environment_block(k0, n, mp, me, tables, normals, dither, refs, wind)
    flights_block(k0, n, fp, ip, sf, si, theta, P, bx, by, refs, noise, wind, ac, hist,
                  transient_s, rec, rec_every, k_base, buf)




@jit
def live_step(k: int, draws: np.ndarray, cursor: np.ndarray, settings: np.ndarray,
              mp: np.ndarray, me: np.ndarray, tables: np.ndarray, fp: np.ndarray, ip: np.ndarray,
              sf: np.ndarray, si: np.ndarray, theta: np.ndarray, P: np.ndarray, bx: np.ndarray,
              by: np.ndarray, transient_s: float, rec: np.ndarray, buf: np.ndarray) -> int:
    """The live simulation's step k: its draws, then :func:`fly_block` of one step, one call.

    Parameters
    ----------
    draws : numpy.ndarray, shape (B, LIVE_DRAWS.size)
        Blocks of each random stream's raw draws (:data:`LIVE_DRAWS`): uniform(-1, 1) sensor
        noise, the wind filter's standard normals and uniform(0, 1) dither draws. The streams
        advance at their own pace (the dither draws only when its sign is due).
    cursor : numpy.ndarray of int64, shape (LIVE_CURSOR.size,)
    settings : numpy.ndarray, shape (LIVE_SETTINGS.size,)
        The noise's and the dither's amplitudes, read at every step, and the dither's signs.
    rec : numpy.ndarray, shape (F, 1, FRAME.size)
        The step's frames.
    buf : numpy.ndarray, shape (BUFFERS.size + LIVE_BUFFERS.size,)
        The working arrays (:data:`BUFFERS`, then :data:`LIVE_BUFFERS`), made once.

    Returns
    -------
    int
        Which streams' blocks are used up, bits 1 (noise), 2 (normals) and 4 (dither): the
        caller draws their next blocks before the next step.
    """
    live = buf[N_BUF:N_BUF + N_LIVE_BUF]
    normals = live[LB.normals:LB.noise].reshape((1, 1, DRAWS_PER_STEP))
    noise = live[LB.noise:LB.dither].reshape((1, 1, 4))
    dither = live[LB.dither:LB.refs].reshape((1, 1, 4))
    refs = live[LB.refs:LB.wind].reshape((1, 1, 4))
    wind = live[LB.wind:LB.hist].reshape((1, 1, 3))
    hist = live[LB.hist:LB.hist + 4 * fp.shape[0]].reshape((fp.shape[0], 1, 4))
    ac = live[LB.ac:LB.ac + N_AC * fp.shape[0]].reshape((fp.shape[0], N_AC))
    row = cursor[LC.normals]
    for i in range(DRAWS_PER_STEP):
        normals[0, 0, i] = draws[row, LD.normals + i]
    row = cursor[LC.noise]
    for c in range(4):
        noise[0, 0, c] = draws[row, LD.noise + c] * settings[LS.noise_scale + c]
    if cursor[LC.dither_left] <= 0:  # a new sign: +-1 with equal odds
        row = cursor[LC.dither]
        for c in range(4):
            settings[LS.dither_sign + c] = -1.0 if draws[row, LD.dither + c] < 0.5 else 1.0
        cursor[LC.dither] += 1
        cursor[LC.dither_left] = cursor[LC.dither_period]
    cursor[LC.dither_left] -= 1
    for c in range(4):
        dither[0, 0, c] = settings[LS.dither_sign + c] * settings[LS.dither_amps + c]
    cursor[LC.noise] += 1
    cursor[LC.normals] += 1
    # One step, recorded: int64s, not the literal 1, which would compile fly_block (and the
    # whole engine in it) a second time, apart from the batch's (int64, int64) entry.
    one = np.int64(1)
    fly_block(k, one, mp, me, tables, normals, dither, refs, wind, fp, ip, sf, si, theta, P, bx,
              by, noise, ac, hist, transient_s, rec, one, k, buf)
    used_up = 0
    for bit, stream in ((1, LC.noise), (2, LC.normals), (4, LC.dither)):
        if cursor[stream] >= draws.shape[0]:
            used_up |= bit
    return used_up


@jit
def _fly(k0: int, n_steps: int, fp: np.ndarray, ip: np.ndarray, sf: np.ndarray, si: np.ndarray,
         theta: np.ndarray, P: np.ndarray, bx: np.ndarray, by: np.ndarray, refs: np.ndarray,
         noise: np.ndarray, wind: np.ndarray, ac: np.ndarray, hist: np.ndarray,
         transient_s: float, rec: np.ndarray, rec_every: int, k_base: int, w: np.ndarray,
         bufs: tuple) -> None:
    """One flight through ``n_steps`` steps, one line per concern."""
    K, u_cmd, omega, u, env, xr, gain, work, ws, att, cwork = bufs
    x = sf[SF.x:SF.x + 12]
    cable = (fp[FP.cable:FP.cable + N_CP], att, cwork)
    # The parameters as tuples: values the compiler keeps in registers, where array elements must
    # be reloaded after every store to the state (the arrays may alias).
    p, q = fixed_tuple(fp, N_FP), fixed_tuple(ip, N_IP)
    for j in range(n_steps):
        k = k0 + j
        finite, mass, length, omega_h = _sense(p, q, sf, x, noise, j, w, K)
        _identify(k, p, fp, q, sf, si, theta, P, bx, by, finite, w, xr, gain, work)
        band = _adapt(k, p, q, sf, w)
        _control(p, sf, si, refs, j, finite, w, u_cmd)
        saturated = _mix(p, q, finite, omega_h, w, u_cmd, omega, u)
        ground = _advance(p, q, sf, x, wind, j, mass, w, K, omega, u, env, ws, cable)
        fault = _faults(finite, saturated, ground, band, w)
        _carry(q, sf, si, ground, w, omega, u)
        _count(k, k - k_base, p, sf, refs, j, fault, mass, transient_s, ac, hist, w, K)
        if rec_every > 0 and (k - k_base) % rec_every == 0:
            _record(rec[(k - k_base) // rec_every], p, q, sf, P, refs, wind, j, mass, length,
                    fault, w, K, omega, u)


@jit_inline
def _sense(fp: np.ndarray, ip: np.ndarray, sf: np.ndarray, x: np.ndarray, noise: np.ndarray,
           j: int, w: np.ndarray, K: np.ndarray) -> tuple[bool, float, float, float]:
    """The outputs, the geometry, the tether, the mass and the gains ``K`` at the start of the
    step, and the measurement; returns (finite, mass, tether length, hover speed).

    The mass is the weight the rotors carry over g: m0 + rho h under the paper's law, with the
    cable m0 and its pull's vertical part.
    """
    y, geo = W.y_true, W.geometry
    g, m0, rho = fp[FP.g_mps2], fp[FP.m0_kg], fp[FP.rho_kg_per_m]
    if ip[IP.plant] == 0:  # held over the anchor (the SISO plants have no horizontal motion)
        for c in range(4):
            w[y + c] = sf[SF.y + c]
        w[geo], w[geo + 1], w[geo + 2] = fp[FP.anchor_x_m], fp[FP.anchor_y_m], sf[SF.y + 3]
        w[geo + 3], w[geo + 4], w[geo + 5] = 0.0, 0.0, sf[SF.ydot + 3]
    else:
        w[y], w[y + 1], w[y + 2], w[y + 3] = x[6], x[7], x[8], -x[2]
        for i in range(6):  # x y z vx vy vz in the world frame (x north, y west, z up)
            w[geo + i] = x[i] if i % 3 == 0 else -x[i]
    if ip[IP.tether_model] == 0:
        length = straight_length_m(w[geo] - fp[FP.anchor_x_m], w[geo + 1] - fp[FP.anchor_y_m],
                                   w[geo + 2])
        mass = carried_mass_kg(m0, rho, length)
        w[W.tether_N] = rho * g * length
    else:
        length = sf[SF.paid_out_m]
        f = SF.tether_force_N
        mass = m0 + max(sf[f + 2], 0.0) / g
        w[W.tether_N] = math.sqrt(sf[f] ** 2 + sf[f + 1] ** 2 + sf[f + 2] ** 2)
    omega_h = math.sqrt(mass * g / (4.0 * fp[FP.thrust_coeff]))
    total = 0.0
    for c in range(4):
        K[c] = fp[FP.gain_coef + c] * omega_h / (mass if c == 3 else 1.0)
        w[W.y_meas + c] = w[y + c] + noise[j, c]
        total += w[y + c]
    if ip[IP.plant] != 0:
        for i in range(12):
            total += x[i]
    return math.isfinite(total), mass, length, omega_h


@jit_inline
def _identify(k: int, p: tuple, fp: np.ndarray, ip: tuple, sf: np.ndarray, si: np.ndarray,
              theta: np.ndarray, P: np.ndarray, bx: np.ndarray, by: np.ndarray, finite: bool,
              w: np.ndarray, xr: np.ndarray, gain: np.ndarray, work: np.ndarray) -> None:
    """Eq. 15's regressors on the prefiltered data, the estimator's update of every active
    channel, and the physical estimate."""
    n, kind = ip[IP.n_params], ip[IP.estimator]
    filtered = finite and ip[IP.prefilter] != 0
    if filtered and si[SI.pf_started] == 0:
        for c in range(4):
            prefilter_start(p, sf, c, w[W.y_meas + c])
            prefilter_start(p, sf, 4 + c, sf[SF.u_last + c])
        si[SI.pf_started] = 1
    any_active = False
    for c in range(4):
        X = SF.regressors + 4 * c  # y(k-1), y(k-2), u(k-1), u(k-2)
        y, u = w[W.y_meas + c], sf[SF.u_last + c]
        w[W.y_id + c] = prefilter(p, sf, c, y) if filtered else y
        w[W.u_id + c] = prefilter(p, sf, 4 + c, u) if filtered else u
        sf[X + 3], sf[X + 2] = sf[X + 2], w[W.u_id + c]
        active = finite and si[SI.freeze + c] == 0 and k >= 2
        w[W.active + c] = active
        any_active = any_active or active
    if any_active and ip[IP.identify] != 0:
        for c in range(4):
            yn = regression(sf, c, n, p[FP.b0 + c], w[W.y_id + c], xr)
            sf[SF.residual + c] = estimate(kind, theta, P, c, n, xr, yn, w[W.active + c] != 0.0,
                                           fp, sf, si, bx, by, ip[IP.window], gain, work)
        bound(kind, P, n, p, work)
    for c in range(4):
        X = SF.regressors + 4 * c
        sf[X + 1], sf[X] = sf[X], w[W.y_id + c]
        physical(theta, c, n, p[FP.b0 + c], w, W.theta_phys + 4 * c)


@jit_inline
def _adapt(k: int, fp: np.ndarray, ip: np.ndarray, sf: np.ndarray, w: np.ndarray) -> bool:
    """The adaptive gain M of every channel from the estimate; returns whether the band set
    any."""
    any_band = False
    adapting = ip[IP.adaptive] != 0 and k * fp[FP.T_s] >= fp[FP.adapt_after_s]
    for c in range(4):
        th = W.theta_phys + 4 * c
        M, hit = sf[SF.M + c], False
        if adapting:
            b_hat = w[th + 2] if ip[IP.gain_source] == 0 else 0.5 * (w[th + 2] + w[th + 3])
            M, hit = adaptive_M(b_hat, M, c, fp)
        sf[SF.M + c] = M if adapting else fp[FP.M_nom + c]
        w[W.band_hit + c] = hit
        any_band = any_band or hit
    return any_band


@jit_inline
def _control(fp: np.ndarray, sf: np.ndarray, si: np.ndarray, refs: np.ndarray, j: int,
             finite: bool, w: np.ndarray, u_cmd: np.ndarray) -> None:
    """PID-A, eq. 23: u = Gc M on every channel, with the anti-windup hold."""
    if si[SI.pid_started] == 0:
        for c in range(4):
            e = refs[j, c] - w[W.y_meas + c] if finite else 0.0
            sf[SF.e_f + c], sf[SF.e_prev + c] = e, e
        si[SI.pid_started] = 1
    total = 0.0
    for c in range(4):
        e = refs[j, c] - w[W.y_meas + c] if finite else 0.0
        hold = si[SI.clipped + c] != 0 and np.sign(e) == np.sign(sf[SF.u_last + c])
        u_cmd[c] = pid_a(sf, fp, c, e, hold) * sf[SF.M + c]
        total += u_cmd[c]
    if not math.isfinite(total):
        u_cmd[:] = 0.0


@jit_inline
def _mix(fp: np.ndarray, ip: np.ndarray, finite: bool, omega_h: float, w: np.ndarray,
         u_cmd: np.ndarray, omega: np.ndarray, u: np.ndarray) -> bool:
    """The rotor speeds within the motor limits; returns whether anything saturated.

    The linear plant trims at the true mass's hover speed; the nonlinear one at the hover speed
    of the mass the measured height implies, tilted.
    """
    lo, hi = fp[FP.omega_min_radps], fp[FP.omega_max_radps]
    if ip[IP.plant] == 0:
        trim = omega_h
    else:
        ym = W.y_meas
        tilt = max(math.cos(w[ym]) * math.cos(w[ym + 1]), 0.5) if finite else 1.0
        m_est = carried_mass_kg(fp[FP.m0_kg], fp[FP.rho_kg_per_m], w[ym + 3] if finite else 0.0)
        trim = math.sqrt(m_est * fp[FP.g_mps2] / (4.0 * fp[FP.thrust_coeff]) / tilt)
    saturated = mix(trim, u_cmd, lo, hi, omega, u) or not (lo <= trim <= hi)
    if saturated:  # the inputs the clipped speeds realise (MIX inverted)
        u[0], u[1] = omega[3] - omega[1], omega[0] - omega[2]
        u[2] = (omega[0] + omega[2]) - (omega[1] + omega[3])
        u[3] = (omega[0] + omega[1] + omega[2] + omega[3]) - 4.0 * trim
    for c in range(4):
        w[W.clipped + c] = saturated and abs(u[c] - u_cmd[c]) > 1e-9 * (1.0 + abs(u_cmd[c]))
    # On the nonlinear plant the SISO models hold near the trim only: farther out the rotors'
    # quadratic thrust and gyroscopic torque rule (the take-off's yaw step drives them from 85 to
    # 1300 rad/s), so those samples are kept from the estimator.
    spread = 0.0
    for i in range(4):
        spread = max(spread, abs(omega[i] - trim))
    w[W.invalid] = ip[IP.plant] != 0 and spread > fp[FP.rotor_spread_max] * trim
    return saturated


@jit_inline
def _advance(fp: np.ndarray, ip: np.ndarray, sf: np.ndarray, x: np.ndarray, wind: np.ndarray,
             j: int, mass: float, w: np.ndarray, K: np.ndarray, omega: np.ndarray,
             u: np.ndarray, env: np.ndarray, ws: np.ndarray, cable: tuple) -> bool:
    """The motors' lag, the cable and the plant over the step with the inputs held; returns
    whether the quad is on the ground."""
    T = fp[FP.T_s]
    if ip[IP.plant] == 0:
        u_motor = ws[0:4]  # the estimator keeps seeing the commands: the lag is the plant's
        _lag(sf, SF.u_lagged, u, u_motor, fp[FP.motor_tau_s], T)
        rel_z = wind[j, 2] - w[W.geometry + 5]
        speed = math.sqrt(wind[j, 0] ** 2 + wind[j, 1] ** 2 + rel_z ** 2)
        kappa = 0.0
        if w[W.clipped + 3] != 0.0:  # the limits pin the collective: the weight is a spring
            omega_h = math.sqrt(mass * fp[FP.g_mps2] / (4.0 * fp[FP.thrust_coeff]))
            kappa = pinned_stiffness(fp[FP.rho_kg_per_m], K[3], u_motor[3], omega_h, mass)
        return linear_step(sf, K, u_motor, T, fp[FP.half_rho_cda] * speed / mass, rel_z, kappa)
    _lag(sf, SF.rotor_radps, omega, omega, fp[FP.motor_tau_s], T)
    env[PI.wind_ned_mps], env[PI.wind_ned_mps + 1] = wind[j, 0], -wind[j, 1]
    env[PI.wind_ned_mps + 2] = -wind[j, 2]
    env[PI.cable] = ip[IP.tether_model]
    if ip[IP.tether_model] != 0:
        _cable(fp, ip, sf, x, omega, env, cable)
    n_sub = ip[IP.substeps]
    if not rk4(x, omega, fp, env, T / n_sub, n_sub, ws):
        x[:] = np.nan
    if x[2] > 0.0:
        x[2], x[5] = 0.0, min(x[5], 0.0)
        return True
    return False


@jit_inline
def _lag(sf: np.ndarray, state: int, u: np.ndarray, out: np.ndarray, tau_s: float,
         T_s: float) -> None:
    """The motors' first-order lag: the mean over the step of the response to the commands ``u``
    (held over the step) into ``out`` (``u`` itself may be it); ``sf[state:state + 4]`` holds
    the response's end value. Instant motors (tau = 0) pass the commands through."""
    if tau_s <= 0.0:
        for i in range(4):
            sf[state + i] = out[i] = u[i]
        return
    decay = math.exp(-T_s / tau_s)
    mean = tau_s / T_s * (1.0 - decay)  # of e^(-t/tau) over the step
    for i in range(4):
        start = sf[state + i] - u[i]
        sf[state + i] = u[i] + start * decay
        out[i] = u[i] + start * mean


@jit_inline
def _cable(fp: np.ndarray, ip: np.ndarray, sf: np.ndarray, x: np.ndarray, omega: np.ndarray,
           env: np.ndarray, cable: tuple) -> None:
    """The cable over the step (:func:`sim_core.cable.cable_step`), the quad's end integrated
    with it: its mean force on the quad and the quad's translational mass into ``env``."""
    # The nodes' rows and the work rows as 2-D views here, on the cable's path only (a reshape
    # is a call, which a flight without a cable need not make).
    cp, att, cwork_flat = cable
    pos = sf[SF.cable_pos:SF.cable_pos + 3 * (MAX_CABLE_NODES + 1)].reshape((-1, 3))
    vel = sf[SF.cable_vel:SF.cable_vel + 3 * (MAX_CABLE_NODES + 1)].reshape((-1, 3))
    cwork = cwork_flat.reshape((MAX_CABLE_NODES + 1, N_CW))
    n = ip[IP.cable_nodes]
    cf, sf_, ct, st = math.cos(x[6]), math.sin(x[6]), math.cos(x[7]), math.sin(x[7])
    cp_, sp = math.cos(x[8]), math.sin(x[8])
    R = ((ct * cp_, sf_ * st * cp_ - cf * sp, cf * st * cp_ + sf_ * sp),
         (ct * sp, sf_ * st * sp + cf * cp_, cf * st * sp - sf_ * cp_),
         (-st, sf_ * ct, cf * ct))
    r = (fp[FP.attach_m], fp[FP.attach_m + 1], fp[FP.attach_m + 2])
    wr = (x[10] * r[2] - x[11] * r[1], x[11] * r[0] - x[9] * r[2], x[9] * r[1] - x[10] * r[0])
    m = attached_mass_kg(fp[FP.m0_kg], n, cp, sf[SF.paid_out_m])
    thrust = fp[FP.thrust_coeff] * (omega[0] ** 2 + omega[1] ** 2 + omega[2] ** 2
                                     + omega[3] ** 2)
    for a in range(3):  # the attachment's position and velocity, and the other forces' pull
        att[a] = x[a] + R[a][0] * r[0] + R[a][1] * r[1] + R[a][2] * r[2]
        att[3 + a] = x[3 + a] + R[a][0] * wr[0] + R[a][1] * wr[1] + R[a][2] * wr[2]
        att[6 + a] = (-R[a][2] * thrust + (fp[FP.m0_kg] * fp[FP.g_mps2] if a == 2 else 0.0)) / m
    for j in range(n):  # the last tensions set the substeps (the work is shared by flights)
        cwork[j, CW.tension_N] = sf[SF.cable_tension_N + j]
    fx, fy, fz, _, paid, _ = cable_step(pos, vel, n, cp, att[0:3], att[3:6],
                                        env[PI.wind_ned_mps:PI.wind_ned_mps + 3], fp[FP.T_s],
                                        2, sf[SF.paid_out_m], m, att[6:9], cwork)
    sf[SF.paid_out_m] = paid
    sf[SF.tether_force_N], sf[SF.tether_force_N + 1], sf[SF.tether_force_N + 2] = fx, fy, fz
    for j in range(n):  # the solver's tensions, for the 3D view
        sf[SF.cable_tension_N + j] = cwork[j, CW.tension_N]
    env[PI.cable_force_ned_N], env[PI.cable_force_ned_N + 1] = fx, fy
    env[PI.cable_force_ned_N + 2], env[PI.mass_kg] = fz, m


@jit_inline
def _faults(finite: bool, saturated: bool, ground: bool, band: bool, w: np.ndarray) -> int:
    """The step's fault bits (:data:`sim_core.telemetry.FAULT_BITS`)."""
    upset = abs(w[W.y_true]) > HALF_PI or abs(w[W.y_true + 1]) > HALF_PI
    return ((0 if finite else FAULT_NAN) | (FAULT_SATURATION if saturated else 0)
            | (FAULT_GROUND if ground else 0) | (FAULT_ATTITUDE if upset else 0)
            | (FAULT_BAND if band else 0))


@jit_inline
def _carry(ip: np.ndarray, sf: np.ndarray, si: np.ndarray, ground: bool, w: np.ndarray,
           omega: np.ndarray, u: np.ndarray) -> None:
    """What the next step needs: the freezes, flags, inputs and rotor speeds."""
    for c in range(4):
        clipped = w[W.clipped + c] != 0.0
        si[SI.freeze + c] = ip[IP.hold_steps] if clipped else max(si[SI.freeze + c] - 1, 0)
        si[SI.clipped + c] = clipped
        si[SI.band + c] = w[W.band_hit + c] != 0.0
        sf[SF.u_last + c] = u[c]
        sf[SF.omega + c] = omega[c]
    if ground:  # touching the ground breaks the altitude model
        si[SI.freeze + 3] = ip[IP.hold_steps]
    if w[W.invalid] != 0.0:  # so does leaving the trim's neighbourhood, every channel's
        for c in range(4):
            si[SI.freeze + c] = ip[IP.hold_steps]


@jit_inline
def _count(k: int, row: int, fp: np.ndarray, sf: np.ndarray, refs: np.ndarray, j: int,
           fault: int, mass: float, transient_s: float, ac: np.ndarray, hist: np.ndarray,
           w: np.ndarray, K: np.ndarray) -> None:
    """The metrics: tracking error after the transient, |M/M* - 1|, faults, the final mass."""
    if k * fp[FP.T_s] > transient_s:
        for c in range(4):
            ac[AC.sumsq + c] += (w[W.y_true + c] - refs[j, c]) ** 2
        ac[AC.count] += 1.0
    for c in range(4):
        hist[row, c] = abs(sf[SF.M + c] * K[c] - 1.0)
    ac[AC.fault_frames] += fault != 0
    ac[AC.saturated_frames] += (fault & FAULT_SATURATION) != 0
    if fault & (FAULT_NAN | FAULT_ATTITUDE):
        ac[AC.diverged] = 1.0
    ac[AC.mass_kg] = mass


@jit
def _record(r: np.ndarray, fp: np.ndarray, ip: np.ndarray, sf: np.ndarray, P: np.ndarray,
            refs: np.ndarray, wind: np.ndarray, j: int, mass: float, length: float, fault: int,
            w: np.ndarray, K: np.ndarray, omega: np.ndarray, u: np.ndarray) -> None:
    """The step's frame, telemetry's flight fields by name."""
    rho = fp[FP.rho_kg_per_m]
    r[FR.mass_kg], r[FR.tether_length_m], r[FR.tether_density_kg_per_m] = mass, length, rho
    r[FR.tether_force_N], r[FR.fault] = w[W.tether_N], fault
    for i in range(4):
        r[FR.omega_1_radps + i] = omega[i]
    for i in range(6):
        r[FR.x_m + i] = w[W.geometry + i]  # x y z vx vy vz
    for i in range(3):
        r[FR.wind_x_mps + i] = wind[j, i]
    T, n = fp[FP.T_s], ip[IP.n_params]
    for c in range(4):
        th = W.theta_phys + 4 * c
        r[FRAME_CH.y[c]], r[FRAME_CH.ref[c]] = w[W.y_true + c], refs[j, c]
        r[FRAME_CH.meas[c]], r[FRAME_CH.u[c]] = w[W.y_meas + c], u[c]
        r[FRAME_CH.a1[c]], r[FRAME_CH.a2[c]] = -w[th], -w[th + 1]
        r[FRAME_CH.b1[c]], r[FRAME_CH.b2[c]] = w[th + 2], w[th + 3]
        r[FRAME_CH.b1_model[c]] = K[c] * (T * T / 2.0)
        r[FRAME_CH.M[c]], r[FRAME_CH.M_ideal[c]] = sf[SF.M + c], 1.0 / K[c]
        trace = 0.0
        for i in range(n):
            trace += P[c, i, i]
        r[FRAME_CH.trace_P[c]], r[FRAME_CH.residual[c]] = trace, sf[SF.residual + c]
        r[FRAME_CH.band_hit[c]] = w[W.band_hit + c]
        r[FRAME_CH.frozen[c]] = 1.0 - w[W.active + c]


@jit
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


@jit
def medians(hist: np.ndarray, n_steps: int, out: np.ndarray) -> None:
    """Median over the finite entries of ``hist[f, :n_steps, c]`` into ``out[f, c]`` (NaN if none).

    numpy's median: the middle value, or the mean ``(a + b) / 2`` of the two. (Its numba
    implementation took 2.6 s of the cold compile.)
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


__all__ = ["BUFFERS", "LIVE_BUFFERS", "SCRATCH", "environment_block", "flights_block", "fly_block",
           "live_step", "medians"]
