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

from .params import CHANNELS, SimConfig
from .simulation import Simulation
from .summary import summarize
from .telemetry import FAULT_ATTITUDE, FAULT_NAN, FAULT_SATURATION, TWIN_PREFIX

log = logging.getLogger(__name__)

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
    return steps.pop() if steps else 0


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


def _fly_reference(configs: Sequence[SimConfig], seeds: Sequence[int], n_steps: int,
                   keep_traces: int) -> dict[str, np.ndarray]:
    """The plain semantics: one :class:`Simulation` per member, summarised by ``summarize``."""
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
    return _fly_reference(configs, seeds, n_steps, keep_traces)


__all__ = ["CONTROLS", "TRACE_EVERY", "TRACE_SIGNALS", "fly_metrics", "member_config",
           "metric_names"]
