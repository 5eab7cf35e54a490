"""Batch flights: N members, each an adaptive flight and its fixed-gain twin, reduced to metrics.

:func:`fly_metrics` is the public entry of the sweeps: member ``i`` flies ``configs[i]`` with
``seeds[i]`` as an adaptive flight and a fixed-gain twin (``twin_control = fixed``) on identical
disturbances, and only the figures of merit come back, one row per (member, control).
"""

from __future__ import annotations

import logging
import math
from collections.abc import Sequence
from dataclasses import replace

import numpy as np

from . import engine
from .layout import AC, ACCUMULATORS, FRAME, IP
from .params import CHANNELS, SimConfig
from .rows import (
    dither_amplitudes,
    environment_state,
    log_compile_once,
    member_params,
    noise_amplitudes,
    random_streams,
    stack_flights,
    wind_tables,
)
from .summary import TRANSIENT_S
from .telemetry import FLIGHT_INDEX

log = logging.getLogger(__name__)

N_FLIGHT_FIELDS = FRAME.size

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

class _MemberDraws:
    """One member's random streams, drawn in blocks exactly as :class:`Simulation` draws them."""

    def __init__(self, config: SimConfig, seed: int) -> None:
        self.amps = dither_amplitudes(config)
        # Without turbulence the wind draws nothing, and without amplitude the dither adds
        # zeros: their streams need not be made.
        self.noise, self.wind, self.dither = random_streams(
            seed, (True, config.wind.turbulence != "none", bool(self.amps.any())))
        self.period = max(1, round(config.dither.period_s / config.sample_time_s))
        self.sign = np.zeros(4)
        self.scale = noise_amplitudes(config)

    def fill(self, k0: int, n: int, noise: np.ndarray, normals: np.ndarray,
             dither: np.ndarray) -> None:
        """Draws of steps k0 .. k0 + n - 1 into the member's rows of the block arrays."""
        # uniform(-1, 1) in place: numpy's uniform is low + (high - low) * random(), the same
        # operations.
        u = noise[:n]
        self.noise.random(out=u)
        u *= 2.0
        u -= 1.0
        u *= self.scale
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
    log_compile_once()
    n_members = len(configs)
    out = _empty_columns(2 * n_members)
    n_rec_steps = -(-n_steps // record_every) if record else 0
    frames = np.full((record, 2, n_rec_steps, N_FLIGHT_FIELDS), np.nan)
    medians = np.empty((0, 4))
    for a in range(0, n_members, chunk_members):
        b = min(a + chunk_members, n_members)
        # A study flies few distinct configs over many seeds: each distinct one (by identity)
        # is made ready once per chunk, not once per member.
        tables: dict[tuple[str, float, float], int] = {}
        ready: dict[int, tuple[SimConfig, SimConfig, np.ndarray]] = {}
        for c in configs[a:b]:
            if id(c) not in ready:
                mc = member_config(c)
                ready[id(c)] = (mc, mc.twin_config(), member_params(mc, tables))
        cfgs, twins, rows = zip(*(ready[id(c)] for c in configs[a:b]), strict=True)
        M, F = b - a, 2 * (b - a)
        fl = stack_flights([f for pair in zip(cfgs, twins, strict=True) for f in pair],
                           identify=True if identify_fixed else None)
        fp, ip, sf, si, theta, P, bx, by = fl
        ip[:, IP.member] = np.arange(F) // 2
        mp = np.stack(rows)
        table_arr = wind_tables(tables)
        me = environment_state(M)
        draws = [_MemberDraws(c, s) for c, s in zip(cfgs, seeds[a:b], strict=True)]
        ac = np.zeros((F, ACCUMULATORS.size))
        ac[:, AC.mass_kg] = np.nan  # until a frame says otherwise
        hist = np.empty((F, n_steps, 4))
        n_rec = max(0, min(record - a, M)) * 2
        rec = np.full((max(n_rec, 1), n_rec_steps if n_rec else 1, FRAME.size), np.nan)
        B = min(block_steps, max(n_steps, 1))
        noise, normals = np.zeros((M, B, 4)), np.zeros((M, B, 5))
        dither = np.zeros((M, B, 4))
        refs, wind = np.empty((M, B, 4)), np.empty((M, B, 3))
        work = np.zeros(engine.BUFFERS.size)
        for k0 in range(0, n_steps, B):
            n = min(B, n_steps - k0)
            for m, d in enumerate(draws):
                d.fill(k0, n, noise[m], normals[m], dither[m])
            engine.fly_block(k0, n, mp, me, table_arr, normals, dither, refs, wind, fp, ip, sf, si,
                             theta, P, bx, by, noise, ac, hist, TRANSIENT_S, rec,
                             record_every if n_rec else 0, 0, work)
        med = np.empty((F, 4))
        engine.medians(hist, n_steps, med)
        medians = np.vstack([medians, med])
        del hist
        _fill_engine_rows(out, 2 * a, ac)
        if n_rec:
            frames[a:a + n_rec // 2] = rec[:n_rec].reshape(n_rec // 2, 2, n_rec_steps, FRAME.size)
    for c, ch in enumerate(CHANNELS):
        out[f"median_M_rel_error_{ch}"][:] = medians[:, c]
    return out, frames


def _fill_engine_rows(out: dict[str, np.ndarray], start: int, ac: np.ndarray) -> None:
    """Metric columns of a chunk's flights from the kernel's accumulators."""
    rows = slice(start, start + ac.shape[0])
    count = ac[:, AC.count]
    with np.errstate(divide="ignore", invalid="ignore"):
        for c, ch in enumerate(CHANNELS):
            rms = np.sqrt(ac[:, AC.sumsq + c] / count)
            out[f"rms_error_{ch}"][rows] = np.where(np.isfinite(rms), rms, np.nan)
    out["fault_frames"][rows] = ac[:, AC.fault_frames].astype(np.int64)
    out["saturated_frames"][rows] = ac[:, AC.saturated_frames].astype(np.int64)
    out["diverged"][rows] = ac[:, AC.diverged] != 0.0
    mass = ac[:, AC.mass_kg]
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
           "member_config", "metric_names"]
