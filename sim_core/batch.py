"""Batch flights: N members, each an adaptive flight and its fixed-gain twin, reduced to metrics.

:func:`fly_metrics` is the public entry of the sweeps: member ``i`` flies ``configs[i]`` with
``seeds[i]`` as an adaptive flight and a fixed-gain twin (``twin_control = fixed``) on identical
disturbances, and only the figures of merit come back, one row per (member, control).
"""

from __future__ import annotations

import functools
import logging
import math
from collections.abc import Sequence
from dataclasses import replace

import numpy as np

from .params import CHANNELS, SimConfig
from .simulation import Flight, Simulation
from .summary import TRANSIENT_S, summarize
from .telemetry import (
    FAULT_ATTITUDE,
    FAULT_NAN,
    FAULT_SATURATION,
    FLIGHT_INDEX,
    TWIN_PREFIX,
)
from .wind import (
    ALT_BUCKET_M,
    ALT_TOLERANCE_M,
    FT_M,
    H_MAX_FT,
    H_MIN_FT,
    _coefficients,
    airspeed_for_turbulence,
)

log = logging.getLogger(__name__)

N_FLIGHT_FIELDS = len(FLIGHT_INDEX)

#: The two rows of a member, in order: the adaptive flight, then its fixed-gain twin.
CONTROLS: tuple[str, str] = ("adaptive", "fixed")
#: Sample spacing of a kept trace, in steps (0.2 s at the 50 Hz sample time).
TRACE_EVERY: int = 10
#: Signals of a kept trace, per flight (the twin's carry the ``twin_`` prefix).
TRACE_SIGNALS: tuple[str, ...] = (*CHANNELS, *(f"{c}_ref" for c in CHANNELS),
                                  *(f"M_{c}" for c in CHANNELS),
                                  *(f"M_ideal_{c}" for c in CHANNELS), "mass_kg", "fault")


def metric_names() -> tuple[str, ...]:
    """The float and integer columns of :func:`fly_metrics`, after ``member`` and ``control``."""
    per_channel = tuple(f"{m}_{ch}" for m in ("rms_error", "median_M_rel_error")
                        for ch in CHANNELS)
    return (*per_channel, "fault_frames", "saturated_frames", "diverged", "final_mass_kg")


def member_config(config: SimConfig) -> SimConfig:
    """``config`` with its twin switched on and flying the fixed model gain."""
    return replace(config, twin=True, twin_params=replace(config.twin_params, control="fixed"))


def _check(configs: Sequence[SimConfig], seeds: Sequence[int], duration_s: float,
           keep_traces: int) -> int:
    """Validate the arguments; return the number of steps."""
    if len(configs) != len(seeds):
        raise ValueError("seeds: must have one seed per config")
    if not isinstance(duration_s, int | float) or not math.isfinite(duration_s) or duration_s <= 0:
        raise ValueError("duration_s: must be a positive finite number")
    if isinstance(keep_traces, bool) or not isinstance(keep_traces, int) or keep_traces < 0:
        raise ValueError("keep_traces: must be a non-negative integer")
    for s in seeds:
        if isinstance(s, bool) or not isinstance(s, int | np.integer) or s < 0:
            raise ValueError("seeds: must be non-negative integers")
    steps = {round(duration_s / c.sample_time_s) for c in configs}
    if len(steps) > 1:
        raise ValueError("configs: all members must share one sample time")
    n_steps = steps.pop() if steps else 1
    if n_steps < 1:
        raise ValueError("duration_s: must be at least one sample time")
    return n_steps


def _empty_columns(n_rows: int) -> dict[str, np.ndarray]:
    out: dict[str, np.ndarray] = {
        "member": np.repeat(np.arange(n_rows // 2, dtype=np.int64), 2),
        "control": np.array(CONTROLS * (n_rows // 2), dtype=object),
    }
    for name in metric_names():
        if name == "diverged":
            out[name] = np.zeros(n_rows, dtype=bool)
        elif name.endswith("_frames"):
            out[name] = np.zeros(n_rows, dtype=np.int64)
        else:
            out[name] = np.full(n_rows, np.nan)
    return out


def _fill_row(out: dict[str, np.ndarray], row: int, block: dict, fault: np.ndarray) -> None:
    """One flight's summary block and fault column into row ``row``."""
    for ch in CHANNELS:
        for m in ("rms_error", "median_M_rel_error"):
            v = block[ch][m]
            out[f"{m}_{ch}"][row] = np.nan if v is None else v
    bits = np.where(np.isfinite(fault), fault, 0.0).astype(np.int64)
    out["fault_frames"][row] = np.count_nonzero(bits)
    out["saturated_frames"][row] = np.count_nonzero(bits & FAULT_SATURATION)
    out["diverged"][row] = bool(np.any(bits & (FAULT_NAN | FAULT_ATTITUDE)))
    v = block["final_mass_kg"]
    out["final_mass_kg"][row] = np.nan if v is None else v


def fly_metrics_reference(configs: Sequence[SimConfig], seeds: Sequence[int], n_steps: int,
                   keep_traces: int) -> dict[str, np.ndarray]:
    """The plain reference of :func:`fly_metrics`: one :class:`Simulation` per member, run for
    ``n_steps`` steps and summarised by :func:`~sim_core.summary.summarize` (slow; for tests)."""
    out = _empty_columns(2 * len(configs))
    traces = []
    for i, (config, seed) in enumerate(zip(configs, seeds, strict=True)):
        cfg = member_config(config)
        sim = Simulation(cfg, seed=int(seed))
        data = sim.run(n_steps)
        columns = dict(zip(sim.field_names, data.T, strict=True))
        summary = summarize(columns, cfg)
        _fill_row(out, 2 * i, summary, columns["fault"])
        _fill_row(out, 2 * i + 1, summary["fixed"], columns[TWIN_PREFIX + "fault"])
        if i < keep_traces:
            traces.append(_trace(columns))
    if keep_traces:
        out["traces"] = _pack_traces(traces)
    return out


def _trace(columns: dict[str, np.ndarray]) -> np.ndarray:
    """A down-sampled trace of one member: shape (2, len(TRACE_SIGNALS) + 1, steps)."""
    t = columns["t_s"][::TRACE_EVERY]
    return np.stack([
        np.vstack([t, *(columns[p + s][::TRACE_EVERY] for s in TRACE_SIGNALS)])
        for p in ("", TWIN_PREFIX)])


def _pack_traces(traces: list[np.ndarray]) -> np.ndarray:
    return np.stack(traces) if traces else np.zeros((0, 2, len(TRACE_SIGNALS) + 1, 0))


def fly_metrics(configs: Sequence[SimConfig], seeds: Sequence[int], duration_s: float,
                *, keep_traces: int = 0) -> dict[str, np.ndarray]:
    """Fly N members and return their figures of merit as columns of length 2 N.

    Parameters
    ----------
    configs : sequence of SimConfig
        Member ``i`` flies ``configs[i]``: an adaptive flight and a fixed-gain twin
        (``twin_control = fixed``, whatever the config's own twin settings) on identical
        references, wind, sensor noise and dither. All members share one sample time.
    seeds : sequence of int
        ``seeds[i]`` seeds member ``i`` exactly as ``Simulation(config, seed=seeds[i])``.
    duration_s : float
        Flight time; the run is ``round(duration_s / sample_time_s)`` steps.
    keep_traces : int, optional
        Keep down-sampled traces of the first ``keep_traces`` members (default none).

    Returns
    -------
    dict of str to numpy.ndarray
        Rows are member-major: member ``i``'s adaptive flight at row ``2 i``, its fixed-gain twin
        at ``2 i + 1``. Columns:

        - ``member`` (int64) and ``control`` (object: ``"adaptive"`` or ``"fixed"``);
        - ``rms_error_{ch}`` and ``median_M_rel_error_{ch}`` for ch in roll, pitch, yaw, alt: the
          figures of :func:`sim_core.summary.summarize` (RMS of ``ch - ch_ref`` after the 5 s
          transient; median over the run of ``|M / M* - 1|``), NaN where summarize gives None;
        - ``fault_frames`` (int64): frames with any fault bit set;
        - ``saturated_frames`` (int64): frames with the motor-saturation bit;
        - ``diverged`` (bool): the flight lost the loop, i.e. at least one frame has a NaN state
          or an attitude fault (|roll| or |pitch| beyond pi/2). Saturation, ground contact and
          the M band alone do not count: a heavy tether saturates a flight that still holds;
        - ``final_mass_kg``: the mass carried in the last frame.

        With ``keep_traces = K > 0`` there is one more entry, ``traces``: a float array of shape
        (K', 2, 1 + len(TRACE_SIGNALS), S) with K' = min(K, N), axis 1 the control (adaptive,
        fixed), axis 2 ``t_s`` then :data:`TRACE_SIGNALS` (unprefixed names), and S samples taken
        every :data:`TRACE_EVERY` steps. It is not a column: drop it before making a table.

    Raises
    ------
    ValueError
        Naming the argument: seeds and configs of different lengths, a bad duration, seed or
        ``keep_traces``, members with different sample times.
    """
    n_steps = _check(configs, seeds, duration_s, keep_traces)
    log.debug("flying %d members for %d steps", len(configs), n_steps)
    k = min(keep_traces, len(configs))
    out, frames = _fly_engine(configs, seeds, n_steps, record=k, record_every=TRACE_EVERY)
    if keep_traces:
        t = np.arange(frames.shape[2]) * TRACE_EVERY * (configs[0].sample_time_s if k else 0.0)
        sel = frames[:, :, :, [FLIGHT_INDEX[s] for s in TRACE_SIGNALS]].transpose(0, 1, 3, 2)
        out["traces"] = np.concatenate(
            [np.broadcast_to(t, (k, 2, 1, len(t))), sel], axis=2)
    return out




# ------------------------------------------------------------------------------------------------
# The fast engine: parameters of every flight and member as rows, the compiled kernel steps them.
# ------------------------------------------------------------------------------------------------

#: Members per chunk: a chunk's state and M history are what a batch holds in memory at once
#: (512 flights x 4000 steps x 4 channels of float64 history is 65 MB at 80 s).
CHUNK_MEMBERS: int = 256
#: Steps per block of random draws (numpy) between kernel calls.
BLOCK_STEPS: int = 500

_SLOT_NAMES: tuple[str, ...] = (
    "mass_kg", "tether_length_m", "tether_density_kg_per_m", "tether_force_N", "fault",
    *(f"omega_{i}_radps" for i in range(1, 5)),
    "x_m", "y_m", "z_m", "vx_mps", "vy_mps", "vz_mps", "wind_x_mps", "wind_y_mps", "wind_z_mps")


def _slot_to_field() -> np.ndarray:
    """For each slot of a kernel frame, the offset of its field in telemetry's flight block."""
    names = list(_SLOT_NAMES)
    for ch in CHANNELS:
        for slot in ("y", "ref", "meas", "u", "a1", "a2", "b1", "b2", "b1_model", "M", "M_ideal",
                     "trace_P", "residual", "band_hit", "frozen"):
            names.append({"y": ch, "ref": f"{ch}_ref", "meas": f"{ch}_meas",
                          "u": f"u_{ch}"}.get(slot, f"{slot}_{ch}"))
    return np.array([FLIGHT_INDEX[n] for n in names], dtype=np.int64)


def _kernel():  # the compiled module
    """:mod:`sim_core.batch_kernel`, imported (and compiled or loaded from cache) on first use."""
    from . import batch_kernel

    return batch_kernel


@functools.lru_cache(maxsize=4096)
def _flight_rows(config: SimConfig) -> tuple[np.ndarray, ...]:
    """Parameters and initial state of one flight of ``config``, read off a fresh
    :class:`~sim_core.simulation.Flight` so that every derived constant is the engine's own."""
    bk = _kernel()
    fl = Flight(config)
    q, est, gains = config.quad, config.estimator, config.gains
    fp = np.zeros(bk.N_FP)
    fp[bk.FP_T] = fl.T
    fp[bk.FP_M0], fp[bk.FP_G], fp[bk.FP_FOUR_B] = q.mass0_kg, q.g_mps2, 4.0 * q.thrust_coeff_N_s2
    fp[bk.FP_RHO] = config.tether.density_kg_per_m
    fp[bk.FP_ANCHOR_X], fp[bk.FP_ANCHOR_Y] = config.tether.anchor_x_m, config.tether.anchor_y_m
    fp[bk.FP_GAIN_COEF:bk.FP_GAIN_COEF + 4] = fl._gain_coef
    fp[bk.FP_M_NOM:bk.FP_M_NOM + 4] = fl.M_nominal
    fp[bk.FP_B0:bk.FP_B0 + 4] = fl._b0
    fp[bk.FP_OMEGA_MIN], fp[bk.FP_OMEGA_MAX] = q.omega_min_radps, q.omega_max_radps
    fp[bk.FP_DRAG] = 0.5 * q.air_density_kg_per_m3 * q.drag_area_m2
    fp[bk.FP_STATIC:bk.FP_STATIC + 13] = fl._plant_static
    fp[bk.FP_FORGET], fp[bk.FP_TMAX] = est.forgetting, est.covariance_trace_max
    fp[bk.FP_TMIN] = est.covariance_trace_max * 1e-14
    fp[bk.FP_TWO] = 2.0
    fp[bk.FP_ALPHA], fp[bk.FP_BETA], fp[bk.FP_DELTA] = est.efra_alpha, est.efra_beta, est.efra_delta
    fp[bk.FP_MU], fp[bk.FP_P0] = est.nlms_step, est.p0
    fp[bk.FP_KQ:bk.FP_KQ + len(fl.kalman_Q)] = fl.kalman_Q
    fp[bk.FP_KR:bk.FP_KR + 4] = fl.kalman_R
    fp[bk.FP_BAND], fp[bk.FP_ADAPT_AFTER] = est.M_band, est.adapt_after_s
    fp[bk.FP_SLEW] = est.M_slew_per_s
    fp[bk.FP_PID:bk.FP_PID + 8] = fl.ctrl._coef
    fp[bk.FP_KP], fp[bk.FP_KI], fp[bk.FP_KD] = gains.Kp, gains.Ki, gains.Kd
    fp[bk.FP_KA], fp[bk.FP_ILIM] = gains.Ka, gains.integral_limit
    pf = fl.prefilter
    if pf.enabled:
        fp[bk.FP_PF:bk.FP_PF + 5] = (pf.b0, pf.b1, pf.b2, pf.a1, pf.a2)
    ip = np.zeros(bk.N_IP, dtype=np.int64)
    ip[bk.IP_PLANT] = 0 if config.plant == "linear" else 1
    ip[bk.IP_KIND] = bk.KINDS.index(est.estimator)
    ip[bk.IP_N] = fl._n
    ip[bk.IP_GAIN_SRC] = 0 if est.gain_source == "b1" else 1
    ip[bk.IP_ADAPTIVE] = int(fl.adaptive)
    ip[bk.IP_PREFILTER] = int(pf.enabled)
    ip[bk.IP_HOLD], ip[bk.IP_NSUB] = fl.hold_steps, config.physics_substeps
    ip[bk.IP_WINDOW] = est.window_length if est.estimator == "window" else 0
    sf = np.zeros(bk.N_SF)
    sf[bk.SF_M:bk.SF_M + 4] = fl.M
    prior = np.zeros((4, 4))
    prior[:, :fl._n] = fl._theta_prior
    sf[bk.SF_PRIOR:bk.SF_PRIOR + 16] = prior.ravel()
    theta = np.zeros((4, 4))
    theta[:, :fl._n] = fl.theta_n
    P = np.zeros((4, 4, 4))
    P[:, :fl._n, :fl._n] = fl.P
    return fp, ip, sf, theta, P


@functools.lru_cache(maxsize=64)
def _wind_table(level: str, airspeed_mps: float, dt_s: float) -> np.ndarray:
    """Dryden coefficients at every altitude bucket the wind model can use, (buckets, 21)."""
    n = round(H_MAX_FT * FT_M / ALT_BUCKET_M) + 1
    return np.array([_coefficients(level, b * ALT_BUCKET_M, airspeed_mps, dt_s)
                     for b in range(n)])


def _member_row(config: SimConfig, tables: dict[tuple[str, float, float], int]) -> np.ndarray:
    """Environment parameters of one member; registers its wind table in ``tables``."""
    bk = _kernel()
    r, w = config.refs, config.wind
    mp = np.zeros(bk.N_MP)
    mp[bk.MP_T] = config.sample_time_s
    mp[bk.MP_REFS:bk.MP_REFS + 14] = (
        r.roll_amp_rad, r.roll_freq_radps, r.roll_phase_rad, r.roll_offset_rad,
        r.pitch_amp_rad, r.pitch_freq_radps, r.pitch_phase_rad, r.pitch_offset_rad,
        r.yaw_amp_rad, r.yaw_freq_radps, r.yaw_phase_rad, r.yaw_setpoint_rad,
        r.alt_target_m, r.alt_climb_time_s)
    c, s = math.cos(w.dir_rad), math.sin(w.dir_rad)
    mp[bk.MP_MX], mp[bk.MP_MY], mp[bk.MP_COS], mp[bk.MP_SIN] = w.speed_mps * c, w.speed_mps * s, c, s
    mp[bk.MP_GUST_A], mp[bk.MP_GUST_START] = w.gust_amplitude_mps, w.gust_start_s
    mp[bk.MP_GUST_LEN] = w.gust_length_s
    if w.turbulence != "none":
        key = (w.turbulence, airspeed_for_turbulence(w), config.sample_time_s)
        mp[bk.MP_TURB] = 1.0
        mp[bk.MP_TABLE] = tables.setdefault(key, len(tables))
    mp[bk.MP_HMIN], mp[bk.MP_HMAX] = H_MIN_FT * FT_M, H_MAX_FT * FT_M
    mp[bk.MP_TOL], mp[bk.MP_BUCKET] = ALT_TOLERANCE_M, ALT_BUCKET_M
    return mp


class _MemberDraws:
    """One member's random streams, drawn in blocks exactly as :class:`Simulation` draws them."""

    def __init__(self, config: SimConfig, seed: int) -> None:
        noise_ss, wind_ss, dither_ss = np.random.SeedSequence(int(seed)).spawn(3)
        self.noise = np.random.default_rng(noise_ss)
        self.wind = np.random.default_rng(wind_ss) if config.wind.turbulence != "none" else None
        d = config.dither
        self.amps = np.array([d.amp_rad, d.amp_rad, d.amp_rad, d.alt_m])
        # Without amplitude the dither adds zeros: its stream need not be drawn.
        self.dither = np.random.default_rng(dither_ss) if self.amps.any() else None
        self.period = max(1, round(d.period_s / config.sample_time_s))
        self.sign = np.zeros(4)
        self.scale = np.array([math.radians(config.noise_deg)] * 3 + [config.noise_alt_m])

    def fill(self, k0: int, n: int, noise: np.ndarray, normals: np.ndarray,
             dither: np.ndarray) -> None:
        """Draws of steps k0 .. k0 + n - 1 into the member's rows of the block arrays."""
        noise[:n] = self.noise.uniform(-1.0, 1.0, size=(n, 4)) * self.scale
        if self.wind is not None:
            normals[:n] = self.wind.standard_normal((n, 5))
        if self.dither is not None:
            # A new PRBS sign at every multiple of the period, held in between.
            idx = np.arange(k0, k0 + n) // self.period
            before = (k0 - 1) // self.period  # the draw in force before k0 (-1 at the start)
            draws = self.dither.random((int(idx[-1] - before), 4))
            signs = np.vstack([self.sign[None], np.where(draws < 0.5, -1.0, 1.0)])
            dither[:n] = signs[idx - before] * self.amps
            self.sign = signs[-1]


def _log_compile_once() -> None:
    """Say so when the kernel is about to be compiled or loaded (the first call of a process)."""
    bk = _kernel()
    if not bk.flights_block.signatures:
        log.info("batch engine: preparing the compiled kernel (the first run after an install "
                 "compiles it, up to about 30 s; later runs load it from numba's cache)")


def _fly_engine(configs: Sequence[SimConfig], seeds: Sequence[int], n_steps: int, *,
                record: int = 0, record_every: int = 1, identify_fixed: bool = False,
                chunk_members: int = CHUNK_MEMBERS,
                block_steps: int = BLOCK_STEPS) -> tuple[dict[str, np.ndarray], np.ndarray]:
    """Fly the members through the compiled kernel, chunk by chunk.

    Returns the metric columns and the recorded frames of the first ``record`` members,
    shape (record, 2, ceil(n_steps / record_every), N_FLIGHT_FIELDS) in telemetry's field order.
    ``identify_fixed`` runs the fixed-gain twin's estimator too (its estimates feed no metric,
    only the frames).
    """
    bk = _kernel()
    _log_compile_once()
    n_members = len(configs)
    out = _empty_columns(2 * n_members)
    n_rec_steps = -(-n_steps // record_every) if record else 0
    frames = np.full((record, 2, n_rec_steps, N_FLIGHT_FIELDS), np.nan)
    slot_field = _slot_to_field()
    medians = np.empty((0, 4))
    for a in range(0, n_members, chunk_members):
        b = min(a + chunk_members, n_members)
        cfgs = [member_config(c) for c in configs[a:b]]
        M, F = b - a, 2 * (b - a)
        rows = [_flight_rows(c if i == 0 else c.twin_config()) for c in cfgs for i in (0, 1)]
        fp = np.stack([r[0] for r in rows])
        ip = np.stack([r[1] for r in rows])
        ip[:, bk.IP_MEMBER] = np.arange(F) // 2
        ip[:, bk.IP_IDENTIFY] = 1 if identify_fixed else ip[:, bk.IP_ADAPTIVE]
        sf = np.stack([r[2] for r in rows])
        theta = np.stack([r[3] for r in rows])
        P = np.stack([r[4] for r in rows])
        si = np.zeros((F, bk.N_SI), dtype=np.int64)
        L = max(1, int(ip[:, bk.IP_WINDOW].max()))
        bx = np.zeros((F, 4, L, 4)) if L > 1 else np.zeros((F, 4, 1, 4))
        by = np.zeros((F, 4, L))
        tables: dict[tuple[str, float, float], int] = {}
        mp = np.stack([_member_row(c, tables) for c in cfgs])
        table_arr = (np.stack([_wind_table(*key) for key in tables]) if tables
                     else np.zeros((1, 1, 21)))
        me = np.zeros((M, bk.N_ME))
        me[:, bk.ME_ALT_REF] = np.nan  # forces the first coefficient computation
        draws = [_MemberDraws(c, s) for c, s in zip(cfgs, seeds[a:b], strict=True)]
        ac = np.zeros((F, bk.N_AC))
        ac[:, bk.AC_MASS] = np.nan  # until a frame says otherwise
        hist = np.empty((F, n_steps, 4))
        n_rec = max(0, min(record - a, M)) * 2
        rec = np.full((max(n_rec, 1), n_rec_steps if n_rec else 1, bk.N_REC), np.nan)
        B = min(block_steps, max(n_steps, 1))
        noise, normals = np.zeros((M, B, 4)), np.zeros((M, B, 5))
        dither = np.zeros((M, B, 4))
        refs, wind = np.empty((M, B, 4)), np.empty((M, B, 3))
        for k0 in range(0, n_steps, B):
            n = min(B, n_steps - k0)
            for m, d in enumerate(draws):
                d.fill(k0, n, noise[m], normals[m], dither[m])
            bk.environment_block(k0, n, mp, me, table_arr, normals, dither, refs, wind)
            bk.flights_block(k0, n, fp, ip, sf, si, theta, P, bx, by, refs, noise, wind, ac, hist,
                             TRANSIENT_S, rec, record_every if n_rec else 0)
        med = np.empty((F, 4))
        bk.medians(hist, n_steps, med)
        medians = np.vstack([medians, med])
        del hist
        _fill_engine_rows(out, 2 * a, ac)
        if n_rec:
            frames[a:a + n_rec // 2, :, :, slot_field] = rec[:n_rec].reshape(
                n_rec // 2, 2, n_rec_steps, bk.N_REC)
    for c, ch in enumerate(CHANNELS):
        out[f"median_M_rel_error_{ch}"][:] = medians[:, c]
    return out, frames


def _fill_engine_rows(out: dict[str, np.ndarray], start: int, ac: np.ndarray) -> None:
    """Metric columns of a chunk's flights from the kernel's accumulators."""
    bk = _kernel()
    rows = slice(start, start + ac.shape[0])
    count = ac[:, bk.AC_COUNT]
    with np.errstate(divide="ignore", invalid="ignore"):
        for c, ch in enumerate(CHANNELS):
            rms = np.sqrt(ac[:, bk.AC_SUMSQ + c] / count)
            out[f"rms_error_{ch}"][rows] = np.where(np.isfinite(rms), rms, np.nan)
    out["fault_frames"][rows] = ac[:, bk.AC_FAULT].astype(np.int64)
    out["saturated_frames"][rows] = ac[:, bk.AC_SAT].astype(np.int64)
    out["diverged"][rows] = ac[:, bk.AC_DIVERGED] != 0.0
    mass = ac[:, bk.AC_MASS]
    out["final_mass_kg"][rows] = np.where(np.isfinite(mass), mass, np.nan)


def fly_frames(configs: Sequence[SimConfig], seeds: Sequence[int], n_steps: int,
               *, every: int = 1) -> np.ndarray:
    """Every member's telemetry frames from the batch engine, in :class:`Simulation`'s layout.

    Member ``i`` flies as in :func:`fly_metrics` (adaptive flight and fixed-gain twin). The
    result has shape (N, ceil(n_steps / every), len(field_names(twin=True))): row ``j`` of member
    ``i`` is what ``Simulation(member_config(configs[i]), seed=seeds[i])``'s step ``j * every``
    returns. For tests and plots of small batches: the frames of N members take
    N x n_steps x 157 floats.
    """
    _check(configs, seeds, n_steps * configs[0].sample_time_s if configs else 1.0, 0)
    _, frames = _fly_engine(configs, seeds, n_steps, record=len(configs), record_every=every,
                            identify_fixed=True)
    T = configs[0].sample_time_s if configs else 0.0
    t = (np.arange(frames.shape[2]) * every) * T
    n = len(configs)
    return np.concatenate([np.broadcast_to(t[None, :, None], (n, len(t), 1)),
                           frames[:, 0], frames[:, 1]], axis=2)


__all__ = ["CONTROLS", "TRACE_EVERY", "TRACE_SIGNALS", "fly_frames", "fly_metrics",
           "fly_metrics_reference", "member_config", "metric_names"]
