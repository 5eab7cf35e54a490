"""Figures of merit of one recorded run, computed from its telemetry columns.

The summary is what a reader of the paper would check first: how closely each channel follows its
reference (eqs. 25-28), how close the identified ARX parameters end up to the linearised model's
zero-order-hold values (a1 = -2, a2 = 1, b1 = b2 = K T^2/2, eqs. 3-6 and 22), and how well the
adaptive gain M = (T^2/2) / b1_hat tracks its ideal value M* = 1/K as the tether's weight grows
(eq. 24).

Every number in the result is a finite ``float`` or ``None`` (undefined, e.g. a diverged run whose
columns hold NaN), so the dictionary always serialises with ``json.dumps(..., allow_nan=False)``.
"""

from __future__ import annotations

import logging
import math
from collections.abc import Mapping
from typing import Any

import numpy as np

from .params import CHANNELS, SimConfig
from .telemetry import FAULT_BITS, TWIN_PREFIX

log = logging.getLogger(__name__)

#: Time before which tracking errors are not counted: the start-up transient of the PID-A loops.
TRANSIENT_S: float = 5.0

#: The linearised model's denominator: y(k) = 2 y(k-1) - y(k-2) + ... (paper-notes, derived facts).
MODEL_A1: float = -2.0
MODEL_A2: float = 1.0


def _finite_or_none(value: float) -> float | None:
    """Return ``value`` as a plain float, or ``None`` when it is NaN or infinite."""
    value = float(value)
    return value if math.isfinite(value) else None


def _last(column: np.ndarray) -> float | None:
    """The final sample of a column, ``None`` if the column is empty or the sample is not finite."""
    if column.size == 0:
        return None
    return _finite_or_none(column[-1])


def rms(values: np.ndarray) -> float | None:
    """Root mean square of ``values``.

    Parameters
    ----------
    values : numpy.ndarray
        Samples; any NaN makes the result undefined.

    Returns
    -------
    float or None
        ``sqrt(mean(values**2))``, or ``None`` for an empty array or non-finite samples.
    """
    values = np.asarray(values, dtype=float)
    if values.size == 0:
        return None
    return _finite_or_none(np.sqrt(np.mean(np.square(values))))


def tracking_error(columns: Mapping[str, np.ndarray], ch: str, prefix: str = "") -> np.ndarray:
    """``ch - ch_ref`` of one flight (``prefix`` is ``""`` or the twin's ``"twin_"``), rad or m."""
    return (np.asarray(columns[prefix + ch], dtype=float)
            - np.asarray(columns[f"{prefix}{ch}_ref"], dtype=float))


def M_rel_error(columns: Mapping[str, np.ndarray], ch: str, prefix: str = "") -> np.ndarray:
    """``|M / M* - 1|`` of one flight's channel, frame by frame (NaN where undefined)."""
    M = np.asarray(columns[f"{prefix}M_{ch}"], dtype=float)
    M_ideal = np.asarray(columns[f"{prefix}M_ideal_{ch}"], dtype=float)
    with np.errstate(divide="ignore", invalid="ignore"):
        return np.abs(M / M_ideal - 1.0)


def _channel_block(
    columns: Mapping[str, np.ndarray], prefix: str, ch: str, after_transient: np.ndarray
) -> dict[str, Any]:
    """Figures of merit of one channel (``prefix`` is ``""`` or the twin's ``"twin_"``)."""

    def col(name: str) -> np.ndarray:
        return np.asarray(columns[prefix + name], dtype=float)

    error = tracking_error(columns, ch, prefix)
    M = col(f"M_{ch}")
    rel = M_rel_error(columns, ch, prefix)
    rel = rel[np.isfinite(rel)]
    b1_model = _last(col(f"b1_model_{ch}"))
    return {
        "rms_error": rms(error[after_transient]),
        "final_identified": {p: _last(col(f"{p}_{ch}")) for p in ("a1", "a2", "b1", "b2")},
        "final_model": {"a1": MODEL_A1, "a2": MODEL_A2, "b1": b1_model, "b2": b1_model},
        "median_M_rel_error": _finite_or_none(np.median(rel)) if rel.size else None,
        "final_M": _last(M),
        "final_M_ideal": _last(col(f"M_ideal_{ch}")),
    }


def fault_counts(fault: np.ndarray) -> dict[str, int]:
    """Number of frames with each fault bit set.

    Parameters
    ----------
    fault : numpy.ndarray
        The ``fault`` column (bit flags stored as floats); NaN entries count as no fault.

    Returns
    -------
    dict of str to int
        One count per name of :data:`sim_core.telemetry.FAULT_BITS`.
    """
    fault = np.asarray(fault, dtype=float)
    bits = np.where(np.isfinite(fault), fault, 0.0).astype(np.int64)
    return {name: int(np.count_nonzero(bits & bit)) for name, bit in FAULT_BITS.items()}


def _flight_block(
    columns: Mapping[str, np.ndarray], prefix: str, after_transient: np.ndarray
) -> dict[str, Any]:
    """Per-channel blocks plus final mass and fault counts of one flight (main or twin)."""
    out: dict[str, Any] = {
        ch: _channel_block(columns, prefix, ch, after_transient) for ch in CHANNELS
    }
    out["final_mass_kg"] = _last(np.asarray(columns[prefix + "mass_kg"], dtype=float))
    out["fault_counts"] = fault_counts(columns[prefix + "fault"])
    return out


def summarize(
    columns: Mapping[str, np.ndarray], config: SimConfig, *, transient_s: float = TRANSIENT_S
) -> dict[str, Any]:
    """Summarise one run.

    Parameters
    ----------
    columns : Mapping[str, numpy.ndarray]
        Telemetry columns keyed by the names of :mod:`sim_core.telemetry`, all of one length.
    config : SimConfig
        The configuration of the run (its sample time sets ``duration_s``).
    transient_s : float, optional
        Samples with ``t_s <= transient_s`` are left out of the tracking errors (default 5 s).

    Returns
    -------
    dict
        ``{"roll" | "pitch" | "yaw" | "alt": {"rms_error", "final_identified", "final_model",
        "median_M_rel_error", "final_M", "final_M_ideal"}, "final_mass_kg", "duration_s",
        "fault_counts", ["fixed"]}``. ``rms_error`` is the RMS of ``ch - ch_ref`` (rad or m)
        after the transient; ``final_model`` holds the linearised model's ZOH values at the final
        mass; ``median_M_rel_error`` is the median over the run of ``|M / M* - 1|``;
        ``fault_counts`` counts the frames with each bit of the ``fault`` column set. When the
        fixed-gain twin's ``twin_`` columns are present, ``"fixed"`` holds the same per-channel
        blocks (and its own ``final_mass_kg`` and ``fault_counts``) for the twin. Every number is
        a finite float, an int, or ``None`` when undefined.
    """
    t_s = np.asarray(columns["t_s"], dtype=float)
    after_transient = t_s > transient_s
    duration = float(t_s[-1] - t_s[0]) + config.sample_time_s if t_s.size else 0.0
    out = _flight_block(columns, "", after_transient)
    out["duration_s"] = _finite_or_none(duration)
    if TWIN_PREFIX + "mass_kg" in columns:
        out["fixed"] = _flight_block(columns, TWIN_PREFIX, after_transient)
    log.debug("summarised %d frames (%.2f s)", t_s.size, duration)
    return out


def summarize_lesson(
    columns: Mapping[str, np.ndarray], config: SimConfig, lesson: Any
) -> dict[str, Any]:
    """:func:`summarize` of a lesson's flight plus its claims checked on that flight.

    Parameters
    ----------
    columns : Mapping[str, numpy.ndarray]
        The whole flight's telemetry columns, the twin's included (``twin_`` prefix).
    config : SimConfig
        The configuration flown.
    lesson : sim_core.lessons.Lesson or str
        The lesson (or its name) whose claims are checked.

    Returns
    -------
    dict
        The :func:`summarize` block and ``"claims"``: :func:`sim_core.lessons.evaluate`'s list
        (each claim's text, metric, measured value, comparison, threshold, unit and ``holds``).
        The CLI's ``summary.json`` and the lab's ``/api/lessons/current`` both come from here.
    """
    from . import lessons  # lessons builds on this module's definitions: imported on use

    if isinstance(lesson, str):
        lesson = lessons.get(lesson)
    return {**summarize(columns, config), "claims": lessons.evaluate(lesson, columns)}
