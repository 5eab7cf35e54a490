"""The lessons: each declared once, with its claims as data checked on the flight.

A lesson is a preset flown from t = 0 with one seed for a set duration, the lines a class watches,
the steps a teacher follows in the dashboard, questions for the class, and claims. A claim is a
metric of the flight (:data:`METRICS`), a comparison and a threshold; its text quotes the spread
the metric takes over seeds 0-9 (``scripts/measure_lessons.py`` prints it, and
tests/sim_core/test_lessons.py flies every seed and checks both the claim and the quoted spread).
The page's "what to watch" text (:data:`sim_core.scenarios.WATCH`), the summary card
(:func:`sim_core.summary.summarize_lesson`) and docs/teaching.md are all made from these
declarations.

Metrics read the telemetry columns of a whole flight (a mapping from field name to a 1-D array,
``t_s`` included, the twin's fields prefixed ``twin_``). Windows are ``t0_s < t_s <= t1_s``, the
convention of :func:`sim_core.summary.summarize` (whose ``rms_error`` leaves out
``t_s <= TRANSIENT_S``): a metric called with its defaults gives the summary's number.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Mapping
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from .params import CHANNELS, QuadParams
from .summary import TRANSIENT_S, M_rel_error, rms, tracking_error
from .telemetry import CHANNEL_UNITS, FAULT_BITS, TWIN_PREFIX

#: The two flights of a run: the adaptive flight and its comparison flight (the twin).
FLIGHTS: dict[str, str] = {"flight": "", "twin": TWIN_PREFIX}
#: The comparisons a claim may make.
OPS: dict[str, Callable[[float, float], bool]] = {
    "<": lambda a, b: a < b, "<=": lambda a, b: a <= b,
    ">": lambda a, b: a > b, ">=": lambda a, b: a >= b,
}
#: The seeds every claim's spread is measured over.
SEEDS: tuple[int, ...] = tuple(range(10))
#: Gravity (m/s^2), the plants' constant: the tension metric's rho g h.
_G_MPS2: float = QuadParams().g_mps2


# ------------------------------------------------------------------------------------------------
# Metrics
# ------------------------------------------------------------------------------------------------

def _is_number(value: Any) -> bool:
    return isinstance(value, int | float) and not isinstance(value, bool) and math.isfinite(value)


#: What each kind of argument accepts, and the reason a bad value is refused.
_ARG_CHECKS: dict[str, tuple[Callable[[Any], bool], str]] = {
    "channel": (lambda v: v in CHANNELS, "must be one of " + ", ".join(CHANNELS)),
    "flight": (lambda v: v in FLIGHTS, "must be one of " + ", ".join(FLIGHTS)),
    "bit": (lambda v: v in FAULT_BITS, "must be one of " + ", ".join(FAULT_BITS)),
    "t0_s": (_is_number, "must be a finite number of seconds"),
    "t1_s": (_is_number, "must be a finite number of seconds"),
}


@dataclass(frozen=True)
class Metric:
    """One figure of a flight: ``metric(columns, args) -> float`` (NaN when undefined).

    Attributes
    ----------
    name : str
        Its key in :data:`METRICS`.
    unit : str
        Unit of the value; ``"channel"`` means the channel's own unit (rad or m).
    meaning : str
        One sentence: what it measures.
    required : tuple of str
        Arguments it needs.
    optional : Mapping[str, Any]
        Arguments it may take, with their defaults.
    compute : callable
        ``compute(columns, args)`` with ``args`` checked and completed by the defaults.
    """

    name: str
    unit: str
    meaning: str
    required: tuple[str, ...]
    optional: Mapping[str, Any]
    compute: Callable[[Mapping[str, np.ndarray], Mapping[str, Any]], float] = field(repr=False)

    def check(self, args: Mapping[str, Any]) -> dict[str, Any]:
        """``args`` completed by the defaults.

        Raises
        ------
        ValueError
            Naming the metric and the argument, never echoing a value: an unknown or missing
            argument, a value of the wrong kind, or a window with ``t0_s >= t1_s``.
        """
        if not isinstance(args, Mapping):
            raise ValueError(f"{self.name}: args must be a mapping")
        allowed = (*self.required, *self.optional)
        for key in args:
            if key not in allowed:
                raise ValueError(f"{self.name}: unknown argument; it takes "
                                 + ", ".join(allowed))
        for key in self.required:
            if key not in args:
                raise ValueError(f"{self.name}: missing argument {key}")
        out = {**self.optional, **args}
        for key, value in out.items():
            ok, reason = _ARG_CHECKS[key]
            if value is not None and not ok(value):
                raise ValueError(f"{self.name}: {key} {reason}")
        if _is_number(out.get("t0_s")) and _is_number(out.get("t1_s")) \
                and out["t0_s"] >= out["t1_s"]:
            raise ValueError(f"{self.name}: t0_s must be before t1_s")
        return out

    def unit_for(self, args: Mapping[str, Any]) -> str:
        """The unit of the value for these arguments."""
        return CHANNEL_UNITS[args["channel"]] if self.unit == "channel" else self.unit

    def __call__(self, columns: Mapping[str, np.ndarray], args: Mapping[str, Any]) -> float:
        return float(self.compute(columns, self.check(args)))


def _window(columns: Mapping[str, np.ndarray], args: Mapping[str, Any]) -> np.ndarray:
    """Frames with ``t0_s < t_s <= t1_s`` (an absent bound is open)."""
    t = np.asarray(columns["t_s"], dtype=float)
    mask = np.ones(t.shape, dtype=bool)
    if args.get("t0_s") is not None:
        mask &= t > args["t0_s"]
    if args.get("t1_s") is not None:
        mask &= t <= args["t1_s"]
    return mask


def _col(columns: Mapping[str, np.ndarray], args: Mapping[str, Any], name: str) -> np.ndarray:
    return np.asarray(columns[FLIGHTS[args["flight"]] + name], dtype=float)


def _median(values: np.ndarray) -> float:
    """Median of the finite values; NaN if there are none (an empty window or a lost flight)."""
    values = values[np.isfinite(values)]
    return float(np.median(values)) if values.size else math.nan


def _rms_error(columns: Mapping[str, np.ndarray], args: Mapping[str, Any]) -> float:
    e = tracking_error(columns, args["channel"], FLIGHTS[args["flight"]])
    value = rms(e[_window(columns, args)])
    return math.nan if value is None else value


def _rms_ratio(columns: Mapping[str, np.ndarray], args: Mapping[str, Any]) -> float:
    twin = _rms_error(columns, {**args, "flight": "twin"})
    flight = _rms_error(columns, {**args, "flight": "flight"})
    return twin / flight if flight > 0 else math.nan


def _M_rel_error(columns: Mapping[str, np.ndarray], args: Mapping[str, Any]) -> float:
    rel = M_rel_error(columns, args["channel"], FLIGHTS[args["flight"]])
    return 100.0 * _median(rel[_window(columns, args)])


def _M_rel_error_max(columns: Mapping[str, np.ndarray], args: Mapping[str, Any]) -> float:
    rel = M_rel_error(columns, args["channel"], FLIGHTS[args["flight"]])[_window(columns, args)]
    return 100.0 * float(np.max(rel)) if rel.size and np.isfinite(rel).all() else math.nan


def _b_sum_ratio(columns: Mapping[str, np.ndarray], args: Mapping[str, Any]) -> float:
    ch = args["channel"]
    b = _col(columns, args, f"b1_{ch}") + _col(columns, args, f"b2_{ch}")
    with np.errstate(divide="ignore", invalid="ignore"):
        ratio = b / (2.0 * _col(columns, args, f"b1_model_{ch}"))
    return _median(ratio[_window(columns, args)])


def _a_sum(columns: Mapping[str, np.ndarray], args: Mapping[str, Any]) -> float:
    ch = args["channel"]
    a = 1.0 + _col(columns, args, f"a1_{ch}") + _col(columns, args, f"a2_{ch}")
    return _median(a[_window(columns, args)])


def _fault_frames(columns: Mapping[str, np.ndarray], args: Mapping[str, Any]) -> float:
    fault = _col(columns, args, "fault")[_window(columns, args)]
    bits = np.where(np.isfinite(fault), fault, 0.0).astype(np.int64)
    return float(np.count_nonzero(bits & FAULT_BITS[args["bit"]]))


def _first_fault_t_s(columns: Mapping[str, np.ndarray], args: Mapping[str, Any]) -> float:
    fault = _col(columns, args, "fault")
    bits = np.where(np.isfinite(fault), fault, 0.0).astype(np.int64)
    hits = np.flatnonzero(((bits & FAULT_BITS[args["bit"]]) != 0) & _window(columns, args))
    return float(np.asarray(columns["t_s"], dtype=float)[hits[0]]) if hits.size else math.nan


def _band_share(columns: Mapping[str, np.ndarray], args: Mapping[str, Any]) -> float:
    hit = _col(columns, args, f"band_hit_{args['channel']}")[_window(columns, args)]
    return 100.0 * float(np.mean(hit > 0.5)) if hit.size else math.nan


def _final_mass_kg(columns: Mapping[str, np.ndarray], args: Mapping[str, Any]) -> float:
    mass = _col(columns, args, "mass_kg")
    return float(mass[-1]) if mass.size else math.nan


def _b1_share(columns: Mapping[str, np.ndarray], args: Mapping[str, Any]) -> float:
    ch = args["channel"]
    b1 = _col(columns, args, f"b1_{ch}")
    with np.errstate(divide="ignore", invalid="ignore"):
        share = b1 / (b1 + _col(columns, args, f"b2_{ch}"))
    return _median(share[_window(columns, args)])


def _tension_ratio(columns: Mapping[str, np.ndarray], args: Mapping[str, Any]) -> float:
    mask = _window(columns, args)
    tension = _col(columns, args, "tether_force_N")[mask]
    weight = _G_MPS2 * _col(columns, args, "tether_density_kg_per_m")[mask] \
        * _col(columns, args, "z_m")[mask]
    if not tension.size or not np.isfinite(tension).all() or not np.isfinite(weight).all():
        return math.nan
    return float(np.mean(tension) / np.mean(weight)) if np.mean(weight) > 0 else math.nan


def _downwind_m(columns: Mapping[str, np.ndarray], args: Mapping[str, Any]) -> float:
    mask = _window(columns, args)
    wind = np.array([np.mean(_col(columns, args, f"wind_{a}_mps")[mask]) for a in "xy"]) \
        if mask.any() else np.full(2, math.nan)
    speed = float(np.hypot(*wind))
    if not math.isfinite(speed) or speed == 0.0:
        return math.nan
    x, y = _col(columns, args, "x_m"), _col(columns, args, "y_m")
    along = ((x - x[0]) * wind[0] + (y - y[0]) * wind[1]) / speed
    return float(np.mean(along[mask]))


_WINDOW = {"t0_s": None, "t1_s": None}
_METRICS: tuple[Metric, ...] = (
    Metric("rms_error", "channel",
           "RMS of ch - ch_ref over the window (by default after the start-up transient, "
           "as the summary's rms_error)",
           ("channel",), {"flight": "flight", "t0_s": TRANSIENT_S, "t1_s": None}, _rms_error),
    Metric("rms_ratio", "",
           "the twin's RMS tracking error over the flight's, same channel and window",
           ("channel",), {"t0_s": TRANSIENT_S, "t1_s": None}, _rms_ratio),
    Metric("M_rel_error", "%", "median of |M / M* - 1| over the window, in per cent",
           ("channel",), {"flight": "flight", **_WINDOW}, _M_rel_error),
    Metric("M_rel_error_max", "%", "largest |M / M* - 1| over the window, in per cent",
           ("channel",), {"flight": "flight", **_WINDOW}, _M_rel_error_max),
    Metric("b_sum_ratio", "",
           "median of the identified b-sum over its model's, (b1 + b2) / (2 b1_model)",
           ("channel",), {"flight": "flight", **_WINDOW}, _b_sum_ratio),
    Metric("a_sum", "",
           "median of 1 + a1 + a2 over the window: 0 for the double integrator (a1 = -2, "
           "a2 = 1), the denominator of the identified model's static gain",
           ("channel",), {"flight": "flight", **_WINDOW}, _a_sum),
    Metric("fault_frames", "frames", "frames with the fault bit set in the window",
           ("bit",), {"flight": "flight", **_WINDOW}, _fault_frames),
    Metric("first_fault_t_s", "s", "time of the first frame with the fault bit set (NaN: none)",
           ("bit",), {"flight": "flight", **_WINDOW}, _first_fault_t_s),
    Metric("band_share", "%", "share of the window's frames in which the safety band sets M",
           ("channel",), {"flight": "flight", **_WINDOW}, _band_share),
    Metric("final_mass_kg", "kg", "the mass carried in the last frame",
           (), {"flight": "flight"}, _final_mass_kg),
    Metric("b1_share", "",
           "median of b1 / (b1 + b2) over the window: 1/2 for the double integrator "
           "(b1 = b2), lower when the input acts later than it says",
           ("channel",), {"flight": "flight", **_WINDOW}, _b1_share),
    Metric("tension_ratio", "",
           "mean tether tension at the quad over the window, over the mean weight of a vertical "
           "tether to the quad's height, rho g h: 1 for the paper's law (eq. 24)",
           (), {"flight": "flight", **_WINDOW}, _tension_ratio),
    Metric("downwind_m", "m",
           "mean distance of the quad from its take-off point (the first frame) along the "
           "window's mean horizontal wind",
           (), {"flight": "flight", **_WINDOW}, _downwind_m),
)
#: Every metric a claim may use, by name: ``METRICS[name](columns, args) -> float``.
METRICS: dict[str, Metric] = {m.name: m for m in _METRICS}


# ------------------------------------------------------------------------------------------------
# Claims and lessons
# ------------------------------------------------------------------------------------------------

@dataclass(frozen=True)
class Claim:
    """One checkable sentence about a lesson's flight.

    ``text`` is the sentence the page shows; it quotes the threshold and the spread the metric
    takes over seeds 0-9 (``spread``, the measured minimum and maximum, in ``unit``, quoted
    with ``digits`` decimals).
    """

    text: str
    metric: str
    args: Mapping[str, Any]
    op: str
    value: float
    unit: str
    spread: tuple[float, float] | None = None
    digits: int = 0  # decimals of the quoted spread

    def measure(self, columns: Mapping[str, np.ndarray]) -> float:
        """The metric on this flight (NaN where undefined)."""
        return METRICS[self.metric](columns, self.args)

    def holds(self, measured: float) -> bool:
        """Whether ``measured`` satisfies the comparison (never for NaN)."""
        return math.isfinite(measured) and OPS[self.op](measured, self.value)


def claim(sentence: str, metric: str, args: Mapping[str, Any], op: str, value: float,
          spread: tuple[float, float], digits: int = 0) -> Claim:
    """A claim whose text ends with its measured spread, both numbers given once.

    ``sentence`` may hold ``{value}``: the threshold with ``digits`` decimals and the unit. The
    text ends with ``" (lo-hi unit, seeds 0-9)."``, the spread at the same precision.
    """
    m = METRICS[metric]
    unit = m.unit_for(m.check(args))

    def fmt(x: float) -> str:
        return f"{x:.{digits}f}" + (f" {unit}" if unit else "")

    lo, hi = spread
    text = f"{sentence.format(value=fmt(value))} ({format_spread(lo, hi, digits, unit)}, " \
           f"seeds {SEEDS[0]}-{SEEDS[-1]})."
    return Claim(text, metric, dict(args), op, float(value), unit, (float(lo), float(hi)),
                 digits)


def format_spread(lo: float, hi: float, digits: int, unit: str) -> str:
    """``"1.5-5.2 %"``: a spread as a claim's text quotes it (one number if both round alike;
    ``"-0.0005 to -0.0003"`` where a hyphen would read as a sign)."""
    a, b = f"{lo:.{digits}f}", f"{hi:.{digits}f}"
    span = a if a == b else f"{a}{' to ' if lo < 0 else '-'}{b}"
    return span + (f" {unit}" if unit else "")


@dataclass(frozen=True)
class Lesson:
    """One lesson: a preset flown from t = 0 with one seed for ``duration_s``."""

    name: str
    title: str
    preset: str
    seed: int
    duration_s: float
    watch: tuple[str, ...]
    claims: tuple[Claim, ...]
    steps: tuple[str, ...]
    questions: tuple[str, ...]


def _w(t0_s: float | None = None, t1_s: float | None = None) -> dict[str, float]:
    """A window's arguments (an absent bound is left out)."""
    return {k: v for k, v in (("t0_s", t0_s), ("t1_s", t1_s)) if v is not None}


_ROLL, _PITCH, _YAW, _ALT = ({"channel": ch} for ch in CHANNELS)
_TWIN = {"flight": "twin"}

PAPER = Lesson(
    name="paper",
    title="The paper's case: eqs. 25-28 on the linearised plants (Figs. 3-17)",
    preset="paper", seed=0, duration_s=80.0,
    watch=(
        "M follows M* on roll and pitch while the tether doubles the mass: a few per cent off "
        "at the median, more at times.",
        "In the climb arx4's b-sum runs a little below its model (M sits above M*); yaw and "
        "altitude are excited by noise only: their b-sum drifts high and their M below M*.",
        "The fixed twin tracks roll better here: twice the mass leaves its gain only √2 too "
        "high, inside its margin (heavy-tether shows where that ends).",
        "The saturation flag in the first 0.1 s is the start: pitch's reference begins at its "
        "1 rad peak. Flown on past 80 s, yaw's M drifts on, to about half of M* by 300 s.",
    ),
    claims=(
        claim("Roll M stays near M*: the median |M/M* - 1| after 5 s is below {value}",
              "M_rel_error", {**_ROLL, **_w(5.0)}, "<", 8.0, (1.52, 5.21), 1),
        claim("Pitch M stays near M*: the median |M/M* - 1| after 5 s is below {value}",
              "M_rel_error", {**_PITCH, **_w(5.0)}, "<", 8.0, (1.51, 5.76), 1),
        claim("The largest roll M error after 5 s stays below {value}",
              "M_rel_error_max", {**_ROLL, **_w(5.0)}, "<", 20.0, (7.21, 15.22), 1),
        claim("In the climb (10-30 s) arx4's roll b-sum runs below its model: "
              "(b1 + b2)/(2 b1_model) below {value}",
              "b_sum_ratio", {**_ROLL, **_w(10.0, 30.0)}, "<", 0.985, (0.9126, 0.9702), 3),
        claim("Altitude, excited by noise only: its arx4 b-sum over 60-80 s sits above {value} "
              "times its model, so its M sits below M*",
              "b_sum_ratio", {**_ALT, **_w(60.0)}, ">", 1.2, (1.336, 1.362), 2),
        claim("Yaw, excited by noise only: the median |M/M* - 1| over 60-80 s exceeds {value}",
              "M_rel_error", {**_YAW, **_w(60.0)}, ">", 10.0, (15.92, 22.66), 1),
        claim("The safety band never sets M during the lesson",
              "fault_frames", {"bit": "band"}, "<=", 0.0, (0.0, 0.0)),
        claim("The motors saturate only in the first second (the start), never after it",
              "fault_frames", {"bit": "saturation", **_w(1.0)}, "<=", 0.0, (0.0, 0.0)),
        claim("The fixed twin's roll RMS error is below {value} times the adaptive flight's",
              "rms_ratio", _ROLL, "<", 0.9, (0.802, 0.833), 2),
        claim("The tether doubles the mass: the final mass exceeds {value}",
              "final_mass_kg", {}, ">", 3.9, (4.0, 4.0), 1),
    ),
    steps=(
        "Press \"Run lesson\" with the paper lesson selected; the flight starts at t = 0 and "
        "pauses at 80 s.",
        "Watch the roll and pitch M charts: M follows the dashed M* down as the mass grows; the "
        "M/M* error trace stays near the ±5 % band and leaves it at times.",
        "Open the identification figure: the roll b-sum (b1 + b2) against its model, and "
        "1 + a1 + a2 beside it. Switch the chart window to the whole flight to see the climb "
        "and the start of the hold.",
        "Compare the adaptive roll error with the fixed twin's in the roll chart and on the "
        "summary card at the end.",
        "After the end, press start again to fly on past 80 s and watch yaw's M drift on, to "
        "about half of M* by 300 s; the band, on the M* of the masses the quad can carry, "
        "still leaves it alone.",
    ),
    questions=(
        "The fixed twin tracks roll better than the adaptive flight. Why does a gain that is "
        "too high help here, and what would make it fail?",
        "Yaw and altitude have no varying reference. Why do their estimates drift, and in "
        "which direction does M go?",
        "Why does the arx4 b-sum sit below its model in the climb and above it in the hold?",
    ),
)

HEAVY_TETHER = Lesson(
    name="heavy-tether",
    title="A heavy tether: the fixed gain loses the loop, adaptive M holds",
    preset="heavy-tether", seed=0, duration_s=80.0,
    watch=(
        "The tether is ten times the paper's: the mass grows elevenfold, to 22 kg at 10 m.",
        "The fixed twin's loop gain grows with √(m/m0) until, at about 21 kg, it loses the "
        "loop: the twin's attitude-fault marker.",
        "The adaptive M shrinks with the mass and the flight holds its attitude to the end.",
    ),
    claims=(
        claim("Adaptive roll RMS error stays below {value}",
              "rms_error", _ROLL, "<", 0.035, (0.0301, 0.0304), 3),
        claim("The adaptive flight never loses its attitude",
              "fault_frames", {"bit": "attitude"}, "<=", 0.0, (0.0, 0.0)),
        claim("The fixed twin loses its attitude in more than {value}",
              "fault_frames", {"bit": "attitude", **_TWIN}, ">", 100.0, (357.0, 566.0)),
        claim("The fixed twin's first attitude fault comes before {value}, late in the climb",
              "first_fault_t_s", {"bit": "attitude", **_TWIN}, "<", 70.0, (60.44, 63.28), 1),
        claim("The fixed twin's roll RMS error exceeds {value} times the adaptive flight's",
              "rms_ratio", _ROLL, ">", 10.0, (20.0, 27.8)),
        claim("Adaptive roll M follows M* at the end: median |M/M* - 1| over 60-80 s below "
              "{value}", "M_rel_error", {**_ROLL, **_w(60.0)}, "<", 3.0, (0.69, 0.95), 1),
        claim("The band never sets the adaptive M",
              "fault_frames", {"bit": "band"}, "<=", 0.0, (0.0, 0.0)),
        claim("The mass grows elevenfold: the final mass exceeds {value}",
              "final_mass_kg", {}, ">", 21.5, (22.0, 22.0), 1),
    ),
    steps=(
        "Select heavy-tether and press \"Run lesson\".",
        "Watch the roll chart with the 20 s window: the twin's roll grows oscillatory late in "
        "the climb until the twin's first-fault marker.",
        "Watch the roll M chart: the adaptive M falls toward a third of its start value and "
        "stays on M*.",
        "Open the control view during the climb: the fixed loop's poles move toward the unit "
        "circle as the mass grows, the adaptive loop's stay where they were designed.",
        "Afterwards, lower the motor limit ω_max slider (Plant) and run again: the notice says "
        "how high the quad can still climb.",
    ),
    questions=(
        "The fixed gain was tuned at m0. Why does a heavier quad make the fixed loop less "
        "stable rather than sluggish?",
        "At what mass does the fixed twin fail, and how does that compare with its gain margin?",
        "What would the adaptive flight need to keep working if the tether were heavier still?",
    ),
)

NO_FORGETTING = Lesson(
    name="no-forgetting",
    title="The paper's λ = 1: the estimate averages the whole flight and M lags",
    preset="no-forgetting", seed=0, duration_s=80.0,
    watch=(
        "With λ = 1 the estimate averages the whole flight: M lags M* more and more as the "
        "mass grows.",
        "The twin forgets (λ = 0.995, a memory of about 4 s) and keeps M near M*.",
        "A lagging M is too high a gain: here it tracks tighter, at the cost of margin.",
    ),
    claims=(
        claim("Roll M lags: the median |M/M* - 1| over 20-30 s exceeds {value}",
              "M_rel_error", {**_ROLL, **_w(20.0, 30.0)}, ">", 10.0, (16.64, 19.61), 1),
        claim("Roll M lags more over 40-50 s: the median |M/M* - 1| exceeds {value}",
              "M_rel_error", {**_ROLL, **_w(40.0, 50.0)}, ">", 25.0, (32.845, 36.27), 1),
        claim("Roll M lags most over 55-80 s: the median |M/M* - 1| exceeds {value}",
              "M_rel_error", {**_ROLL, **_w(55.0)}, ">", 45.0, (52.92, 56.08), 1),
        claim("Pitch M lags too: the median |M/M* - 1| over 55-80 s exceeds {value}",
              "M_rel_error", {**_PITCH, **_w(55.0)}, ">", 30.0, (39.11, 40.83), 1),
        claim("The forgetting twin's roll M: median |M/M* - 1| over 55-80 s below {value}",
              "M_rel_error", {**_ROLL, **_TWIN, **_w(55.0)}, "<", 10.0, (0.92, 5.38), 1),
        claim("The forgetting twin's pitch M: median |M/M* - 1| over 55-80 s below {value}",
              "M_rel_error", {**_PITCH, **_TWIN, **_w(55.0)}, "<", 10.0, (1.01, 6.23), 1),
        claim("The lagging flight tracks roll tighter: the twin's RMS error exceeds {value} "
              "times the flight's", "rms_ratio", _ROLL, ">", 1.1, (1.23, 1.288), 2),
    ),
    steps=(
        "Select no-forgetting and press \"Run lesson\".",
        "Watch the roll M chart with the whole-flight window: the flight's M falls ever "
        "further behind M*, the twin's follows it; the M/M* error trace grows past ±5 %.",
        "Compare the trace of P in the health chart: without forgetting it shrinks and the "
        "estimator stops listening.",
        "Afterwards, move the forgetting λ slider to 0.995 (Identification), set the estimator "
        "to forgetting and watch M catch up.",
    ),
    questions=(
        "Why does an estimator with λ = 1 fall behind a slowly changing plant, and why more and "
        "more?",
        "A memory of T/(1 - λ) seconds: what does λ = 0.995 trade against λ = 0.98?",
        "The lagging M tracks roll tighter. Why is that not a reason to prefer it?",
    ),
)

EXCITATION = Lesson(
    name="excitation",
    title="Persistent excitation: a PRBS dither on every reference",
    preset="excitation", seed=0, duration_s=80.0,
    watch=(
        "The dither keeps exciting yaw and altitude, so their M follows M* too (in the paper "
        "lesson they drift with the noise).",
        "The dither's steps saturate a motor now and then: short saturation flags, no fault.",
        "Set the dither to 0 and watch yaw's and altitude's estimates drift again.",
    ),
    claims=(
        claim("Yaw M follows M*: the median |M/M* - 1| after 10 s is below {value}",
              "M_rel_error", {**_YAW, **_w(10.0)}, "<", 5.0, (0.94, 2.58), 1),
        claim("Altitude M follows M*: the median |M/M* - 1| after 10 s is below {value}",
              "M_rel_error", {**_ALT, **_w(10.0)}, "<", 10.0, (4.42, 6.052), 1),
        claim("Altitude's b-sum over 60-80 s stays below {value} times its model",
              "b_sum_ratio", {**_ALT, **_w(60.0)}, "<", 1.12, (1.018, 1.064), 2),
        claim("Roll M stays near M*: the median |M/M* - 1| after 5 s is below {value}",
              "M_rel_error", {**_ROLL, **_w(5.0)}, "<", 6.0, (1.44, 3.73), 1),
        claim("The dither saturates the motors in fewer than {value} after the first second",
              "fault_frames", {"bit": "saturation", **_w(1.0)}, "<", 100.0, (29.0, 54.0)),
        claim("The band never sets M",
              "fault_frames", {"bit": "band"}, "<=", 0.0, (0.0, 0.0)),
    ),
    steps=(
        "Select excitation and press \"Run lesson\".",
        "Watch the yaw and altitude M charts: M stays on M*, inside the ±5 % band most of the "
        "time.",
        "Open the identification figure for altitude: its b-sum stays on its model line.",
        "Afterwards, set the dither sliders (Excitation) to 0, reset, and run again: yaw and "
        "altitude M drift as in the paper lesson.",
    ),
    questions=(
        "What does the estimator need from the signals to tell b1 + b2 apart from the noise?",
        "A dither costs tracking accuracy. How would you choose its amplitude and clock?",
    ),
)

ESTIMATOR_RACE = Lesson(
    name="estimator-race",
    title="Two estimators race: forgetting RLS against a Kalman filter",
    preset="estimator-race", seed=0, duration_s=80.0,
    watch=(
        "Same noise, same wind: forgetting RLS (flight) against a Kalman filter with "
        "random-walk parameters (twin).",
        "On roll and pitch the Kalman twin's M stays closer to M*.",
        "On yaw, excited by noise only, both drift below M*, and the Kalman twin's M further "
        "than the RLS flight's.",
    ),
    claims=(
        claim("Forgetting RLS: roll's median |M/M* - 1| after 5 s is below {value}",
              "M_rel_error", {**_ROLL, **_w(5.0)}, "<", 8.0, (1.52, 5.21), 1),
        claim("Kalman: roll's median |M/M* - 1| after 5 s is below {value}",
              "M_rel_error", {**_ROLL, **_TWIN, **_w(5.0)}, "<", 4.0, (0.92, 2.14), 1),
        claim("Kalman: roll's largest M error after 5 s stays below {value}",
              "M_rel_error_max", {**_ROLL, **_TWIN, **_w(5.0)}, "<", 10.0, (3.69, 7.3), 1),
        claim("Forgetting RLS: yaw's median |M/M* - 1| after 10 s is below {value}",
              "M_rel_error", {**_YAW, **_w(10.0)}, "<", 20.0, (12.91, 19.42), 1),
        claim("Kalman: yaw's median |M/M* - 1| after 10 s exceeds {value}",
              "M_rel_error", {**_YAW, **_TWIN, **_w(10.0)}, ">", 20.0, (21.72, 45.81), 1),
        claim("The Kalman twin never loses its attitude either",
              "fault_frames", {"bit": "attitude", **_TWIN}, "<=", 0.0, (0.0, 0.0)),
    ),
    steps=(
        "Select estimator-race and press \"Run lesson\".",
        "Watch the roll M chart: both M traces follow M*; the twin's (Kalman) is steadier.",
        "Watch the health chart: the trace of P of each estimator.",
        "Watch the yaw M chart with the whole-flight window: both M traces drift below M*, the "
        "twin's (Kalman) further.",
        "Afterwards, change the twin estimator (Comparison) to window or efra and run again.",
    ),
    questions=(
        "The Kalman filter assumes the parameters walk randomly. What does its q (b) setting "
        "say about how fast the mass may change?",
        "Why does the better estimator on roll do worse on yaw?",
    ),
)

MODEL_STRUCTURE = Lesson(
    name="model-structure",
    title="Model structure: the paper's arx4 against known-a over a long hold",
    preset="model-structure", seed=0, duration_s=300.0,
    watch=(
        "The climb ends at 30 s; then a long hold at 10 m.",
        "arx4 fits four parameters: in the hold its b-sum settles 20-30 % high and its M as "
        "far below M*, while 1 + a1 + a2 leaves 0.",
        "known-a (twin) fixes a1 = -2, a2 = 1 by physics: its b-sum and M stay on the model.",
        "arx4's yaw M drifts the same way, further: about 40 % below M* in the hold. The band, "
        "on the M* of the masses the quad can carry, never sets it.",
    ),
    claims=(
        claim("arx4's roll b-sum over 150-300 s exceeds {value} times its model",
              "b_sum_ratio", {**_ROLL, **_w(150.0)}, ">", 1.15, (1.208, 1.299), 2),
        claim("arx4's pitch b-sum over 150-300 s exceeds {value} times its model",
              "b_sum_ratio", {**_PITCH, **_w(150.0)}, ">", 1.15, (1.207, 1.283), 2),
        claim("arx4's roll 1 + a1 + a2 over 150-300 s sits below {value}",
              "a_sum", {**_ROLL, **_w(150.0)}, "<", -0.0001, (-0.00048, -0.00033), 4),
        claim("arx4's roll M: the median |M/M* - 1| over 150-300 s exceeds {value}",
              "M_rel_error", {**_ROLL, **_w(150.0)}, ">", 12.0, (17.2, 22.99), 1),
        claim("known-a's roll b-sum over 150-300 s stays below {value} times its model",
              "b_sum_ratio", {**_ROLL, **_TWIN, **_w(150.0)}, "<", 1.01, (1.0009, 1.0013), 3),
        claim("known-a's roll M: the median |M/M* - 1| over 150-300 s is below {value}",
              "M_rel_error", {**_ROLL, **_TWIN, **_w(150.0)}, "<", 1.0, (0.103, 0.137), 2),
        claim("known-a's pitch M: the median |M/M* - 1| over 150-300 s is below {value}",
              "M_rel_error", {**_PITCH, **_TWIN, **_w(150.0)}, "<", 4.0, (1.8, 2.14), 1),
        claim("With M on M*, known-a tracks roll better: its RMS error over 150-300 s is below "
              "{value} times arx4's", "rms_ratio", {**_ROLL, **_w(150.0)}, "<", 0.9,
              (0.772, 0.816), 2),
        claim("arx4's yaw M: the median |M/M* - 1| over 150-300 s exceeds {value}",
              "M_rel_error", {**_YAW, **_w(150.0)}, ">", 30.0, (40.88, 43.91), 1),
        claim("The band never sets arx4's M",
              "fault_frames", {"bit": "band"}, "<=", 0.0, (0.0, 0.0)),
        claim("The band never sets known-a's M",
              "fault_frames", {"bit": "band", **_TWIN}, "<=", 0.0, (0.0, 0.0)),
    ),
    steps=(
        "Select model-structure, set the speed to ×10 and press \"Run lesson\" (300 s of "
        "flight).",
        "Open the identification figure for roll: the arx4 b-sum (b1 + b2) leaves its model "
        "line in the hold, and 1 + a1 + a2 beside it leaves 0; known-a's stays on it.",
        "Watch the roll M chart with the whole-flight window: arx4's M/M* error settles about "
        "20 % low, outside the ±5 % band; known-a's stays inside.",
        "Watch the yaw M chart: arx4's M drifts further still, about 40 % below M*, with no "
        "band flag.",
        "Afterwards, set the flight's model structure to known-a (Identification) and watch "
        "its M return to M*.",
    ),
    questions=(
        "The double integrator has a1 = -2, a2 = 1. What does the arx4 fit gain by moving them, "
        "and why does the b-sum move with 1 + a1 + a2?",
        "Why does the bias appear in the hold, when the quad barely moves, and not in the climb?",
        "When is it right to fix parameters by physics instead of identifying them?",
    ),
)

NONLINEAR_CLIMB = Lesson(
    name="nonlinear-climb",
    title="The full nonlinear 6-DOF model: identification that holds without the band",
    preset="nonlinear-climb", seed=0, duration_s=300.0,
    watch=(
        "The full 6-DOF model climbs to 10 m with 0.1 rad roll and pitch references and a small "
        "PRBS dither (0.25°, 5 mm, 0.5 s) on every channel.",
        "At take-off the rotors leave the trim far behind: the validity gate keeps those samples "
        "from the estimator (the \"identification frozen\" markers).",
        "In the climb roll and pitch M lag the falling M* by more than 10 %; in the hold at "
        "10 m M settles near M* on every channel. The band never sets M.",
    ),
    claims=(
        claim("Roll RMS error over 5-80 s, the windy-climb lesson's span, stays below {value}",
              "rms_error", {**_ROLL, **_w(t1_s=80.0)}, "<", 0.006, (0.00559, 0.00581), 4),
        claim("In the climb (5-65 s) roll M lags M*: the median |M/M* - 1| exceeds {value}",
              "M_rel_error", {**_ROLL, **_w(5.0, 65.0)}, ">", 10.0, (16.11, 21.56), 1),
        claim("In the climb pitch M lags M* too: the median |M/M* - 1| over 5-65 s exceeds "
              "{value}", "M_rel_error", {**_PITCH, **_w(5.0, 65.0)}, ">", 10.0, (15.34, 26.97), 1),
        claim("In the hold (150-300 s) roll M follows M*: the median |M/M* - 1| is below {value}",
              "M_rel_error", {**_ROLL, **_w(150.0)}, "<", 10.0, (1.97, 7.79), 1),
        claim("In the hold pitch M follows M*: the median |M/M* - 1| over 150-300 s is below "
              "{value}", "M_rel_error", {**_PITCH, **_w(150.0)}, "<", 5.0, (1.48, 2.86), 1),
        claim("In the hold yaw M, excited by the dither alone, stays near M*: the median "
              "|M/M* - 1| over 150-300 s is below {value}",
              "M_rel_error", {**_YAW, **_w(150.0)}, "<", 15.0, (3.81, 10.01), 1),
        claim("In the hold altitude M follows M*: the median |M/M* - 1| over 150-300 s is below "
              "{value}", "M_rel_error", {**_ALT, **_w(150.0)}, "<", 5.0, (2.59, 3.74), 1),
        claim("The band never sets M",
              "fault_frames", {"bit": "band"}, "<=", 0.0, (0.0, 0.0)),
        claim("The adaptive flight never loses its attitude",
              "fault_frames", {"bit": "attitude"}, "<=", 0.0, (0.0, 0.0)),
    ),
    steps=(
        "Select nonlinear-climb, set the speed to ×10 and press \"Run lesson\" (300 s of "
        "flight).",
        "Watch the roll and pitch M charts in the first seconds: the \"identification frozen\" "
        "markers while the rotors are far from the trim at take-off.",
        "Watch the roll and pitch M charts with the whole-flight window: M lags the dashed M* in "
        "the climb and settles on it in the hold.",
        "Open the identification figure for yaw and altitude: in the hold their b-sums stay near "
        "their model lines, because the dither keeps them informed.",
        "Afterwards, set the dither sliders (Excitation) to 0, reset and run again: in the hold "
        "pitch, yaw and altitude M drift a quarter to nearly half off M*.",
    ),
    questions=(
        "At take-off the yaw step drives the rotors far from the trim. Which terms of the 6-DOF "
        "model does the SISO double integrator leave out there, and why does it hold once the "
        "quad is up?",
        "In the hold the references barely change. What informs the estimator, and what does "
        "the dither cost?",
        "Why does M lag M* in the climb and catch up in the hold?",
    ),
)

WINDY_CLIMB = Lesson(
    name="windy-climb",
    title="A windy climb: breeze, turbulence and a gust on the nonlinear model",
    preset="windy-climb", seed=0, duration_s=80.0,
    watch=(
        "A 4 m/s breeze with light turbulence and a 3 m/s gust at 30 s push the quad; the "
        "straight tether tilts with it. The flight and the twin meet the very same wind.",
        "The wind's steady moment (rotor drag and blade flapping) and its gusts bias the SISO "
        "fits: roll, pitch and altitude M run up to the band's edge, and the band holds them "
        "there for much of the flight.",
        "With M that high the adaptive flight holds altitude better than the fixed twin, but "
        "roll less tightly than the twin does, and than in the calm climb.",
    ),
    claims=(
        claim("Roll RMS error exceeds {value} (the calm climb's stays below it)",
              "rms_error", _ROLL, ">", 0.006, (0.00629, 0.00671), 4),
        claim("The band sets roll's M in more than {value} of the frames",
              "band_share", _ROLL, ">", 30.0, (68.7, 95.2)),
        claim("The band sets altitude's M in more than {value} of the frames",
              "band_share", _ALT, ">", 30.0, (43.5, 78.0)),
        claim("The fixed twin's altitude RMS error exceeds {value} times the adaptive flight's",
              "rms_ratio", _ALT, ">", 1.1, (1.1448, 1.258), 2),
        claim("The fixed twin's roll RMS error is below {value} times the adaptive flight's",
              "rms_ratio", _ROLL, "<", 1.0, (0.852, 0.934), 2),
        claim("The fixed twin never loses its attitude",
              "fault_frames", {"bit": "attitude", **_TWIN}, "<=", 0.0, (0.0, 0.0)),
        claim("The adaptive flight never loses its attitude",
              "fault_frames", {"bit": "attitude"}, "<=", 0.0, (0.0, 0.0)),
    ),
    steps=(
        "Select windy-climb and press \"Run lesson\".",
        "Watch the 3D view: the breeze and the turbulence push the quad and tilt the tether; "
        "a 3 m/s gust comes at 30 s.",
        "Watch the roll and altitude M charts: M climbs to the band's edge in the first seconds "
        "and the band flag stays on.",
        "Watch the altitude chart with the 20 s window: the twin's altitude error against the "
        "adaptive flight's.",
        "Afterwards, run the nonlinear-climb lesson: the same climb in calm air.",
    ),
    questions=(
        "A steady wind needs a steady moment from the rotors. Why does a constant input the "
        "model does not explain bias the identified b?",
        "Why does a gain that is too high help the altitude loop in gusts, and what does it cost "
        "roll and pitch?",
    ),
)

WINDY_CABLE = Lesson(
    name="windy-cable",
    title="A cable in the wind: sag, drag and a loaded attitude, adaptive against fixed",
    preset="windy-cable", seed=0, duration_s=80.0,
    watch=(
        "The tether is a lumped-mass cable: in the 8 m/s wind with moderate turbulence it sags, "
        "bows downwind and drags the quad with it.",
        "The cable pulls harder than its weight: in the hold the tension at the quad is well "
        "above ρ g h, which a calm hover gives within 3 %.",
        "The wind loads the attitude through the rotors and through the cable's pull at the "
        "attachment: roll's error is well above its calm value.",
        "The adaptive flight tracks roll better than the fixed twin; its M sits at the band's "
        "edge for most of the flight.",
    ),
    claims=(
        claim("In the hold (65-80 s) the mean tension at the quad exceeds {value} times ρ g h",
              "tension_ratio", _w(65.0), ">", 1.15, (1.233, 2.491), 2),
        claim("In the hold the quad sits downwind of its take-off point: more than {value} on "
              "average", "downwind_m", _w(65.0), ">", 3.0, (3.98, 13.66), 1),
        claim("Roll RMS error in this wind exceeds {value}",
              "rms_error", _ROLL, ">", 0.018, (0.02049, 0.0407), 3),
        claim("The fixed twin's roll RMS error exceeds {value} times the adaptive flight's",
              "rms_ratio", _ROLL, ">", 1.3, (1.409, 1.691), 2),
        claim("The band sets roll's M in more than {value} of the frames",
              "band_share", _ROLL, ">", 80.0, (96.35, 96.5)),
        claim("The adaptive flight never loses its attitude",
              "fault_frames", {"bit": "attitude"}, "<=", 0.0, (0.0, 0.0)),
        claim("The fixed twin never loses its attitude",
              "fault_frames", {"bit": "attitude", **_TWIN}, "<=", 0.0, (0.0, 0.0)),
    ),
    steps=(
        "Select windy-cable and press \"Run lesson\".",
        "Watch the 3D view: the cable's nodes, its sag and bow downwind, and its tension in "
        "colour; near the anchor the slack lies on the ground.",
        "Watch the mass chart: on the cable the mass carried is m0 plus the cable's downward "
        "pull over g, and the tether length is the cable paid out by the winch.",
        "Compare the roll errors of the flight and the fixed twin in the roll chart and on the "
        "summary card at the end.",
        "Afterwards, set the wind speed to 0 and the turbulence to none (Tether & wind) and run "
        "again: the cable hangs near the anchor and the tension drops to about 1.1 ρ g h, the "
        "swing through the references adding the tenth.",
    ),
    questions=(
        "Why does the cable pull harder in the wind than its weight alone?",
        "The quad has no position loop. What holds it against the wind, and at what cost to "
        "the attitude?",
        "Why does a loop gain that is too high reject the wind better, and what does it risk?",
    ),
)

MOTOR_LAG = Lesson(
    name="motor-lag",
    title="Motors that lag: known-a, the wrong structure on purpose, against arx4",
    preset="motor-lag", seed=0, duration_s=80.0,
    watch=(
        "The rotors answer a command with a one-sample (20 ms) lag: the plant is no longer the "
        "double integrator.",
        "known-a (the flight) keeps a1 = -2, a2 = 1, so the lag goes into the b's: b1 falls to "
        "about 0 or below, b2 carries the gain, and the b-sum and M stay on the model.",
        "arx4 (the twin) moves 1 + a1 + a2 above 0 to absorb the lag: its b-sum falls below "
        "0.9 of its model and its M rises more than 10 % above M*.",
        "The twin's higher M tracks roll tighter, with less margin.",
    ),
    claims=(
        claim("known-a's roll b1 / (b1 + b2) after 10 s is below {value} (1/2 for the double "
              "integrator)", "b1_share", {**_ROLL, **_w(10.0)}, "<", 0.1, (-0.199, -0.081), 2),
        claim("known-a's roll b-sum after 10 s stays above {value} times its model",
              "b_sum_ratio", {**_ROLL, **_w(10.0)}, ">", 0.95, (0.9765, 0.9777), 3),
        claim("known-a's roll M: the median |M/M* - 1| after 5 s is below {value}",
              "M_rel_error", {**_ROLL, **_w(5.0)}, "<", 4.0, (2.36, 2.45), 1),
        claim("arx4's roll 1 + a1 + a2 after 10 s sits above {value}",
              "a_sum", {**_ROLL, **_TWIN, **_w(10.0)}, ">", 0.0001, (0.00018, 0.000246), 4),
        claim("arx4's roll b-sum after 10 s stays below {value} times its model",
              "b_sum_ratio", {**_ROLL, **_TWIN, **_w(10.0)}, "<", 0.9, (0.833, 0.871), 2),
        claim("arx4's roll M: the median |M/M* - 1| after 5 s exceeds {value}",
              "M_rel_error", {**_ROLL, **_TWIN, **_w(5.0)}, ">", 10.0, (14.44, 19.59), 1),
        claim("The twin's roll RMS error is below {value} times the flight's",
              "rms_ratio", _ROLL, "<", 0.95, (0.865, 0.893), 2),
        claim("The adaptive flight never loses its attitude",
              "fault_frames", {"bit": "attitude"}, "<=", 0.0, (0.0, 0.0)),
        claim("The twin never loses its attitude",
              "fault_frames", {"bit": "attitude", **_TWIN}, "<=", 0.0, (0.0, 0.0)),
    ),
    steps=(
        "Select motor-lag and press \"Run lesson\".",
        "Open the identification figure for roll: the flight's (known-a) b1 near 0 and its "
        "b-sum on the model line; the twin's (arx4) b-sum below it and its 1 + a1 + a2 above 0.",
        "Watch the roll M chart: the flight's M on M*, the twin's above it.",
        "Afterwards, set the motor lag τ (Plant) to 0 and run again: b1 and b2 share the gain "
        "again and arx4's b-sum returns near its model.",
        "Then set τ to 0.05 s: both loops are lost within 5 s.",
    ),
    questions=(
        "Which structure can absorb a lag, and what does it give up to do so?",
        "known-a's b1 falls to about 0. What does that say about when the input acts, and why "
        "does the b-sum still hold the gain?",
        "For a plant with a lag, which M is right: the one that matches the gain, or the one "
        "that tracks tighter?",
    ),
)

_LESSONS: tuple[Lesson, ...] = (PAPER, HEAVY_TETHER, NO_FORGETTING, EXCITATION, ESTIMATOR_RACE,
                                MODEL_STRUCTURE, NONLINEAR_CLIMB, WINDY_CLIMB, WINDY_CABLE,
                                MOTOR_LAG)
#: Every lesson by name.
LESSONS: dict[str, Lesson] = {lesson.name: lesson for lesson in _LESSONS}
NAMES: tuple[str, ...] = tuple(LESSONS)
#: The lesson a fresh server loads.
DEFAULT: str = "paper"


def get(name: str) -> Lesson:
    """The lesson called ``name``; ``KeyError`` naming the choices if there is none."""
    try:
        return LESSONS[name]
    except (KeyError, TypeError):
        raise KeyError(f"unknown lesson; choose one of {', '.join(NAMES)}") from None


def for_preset(preset: str) -> Lesson | None:
    """The lesson that flies ``preset``, or None."""
    return next((lesson for lesson in LESSONS.values() if lesson.preset == preset), None)


def evaluate(lesson: Lesson | str, columns: Mapping[str, np.ndarray]) -> list[dict[str, Any]]:
    """Every claim of ``lesson`` checked on a flight.

    Parameters
    ----------
    lesson : Lesson or str
        The lesson or its name.
    columns : Mapping[str, numpy.ndarray]
        The flight's telemetry columns, ``t_s`` and the twin's ``twin_`` fields included.

    Returns
    -------
    list of dict
        Per claim: ``text``, ``metric``, ``measured`` (a float, None where undefined), ``op``,
        ``value``, ``unit`` and ``holds`` (bool). JSON-able.
    """
    if isinstance(lesson, str):
        lesson = get(lesson)
    out = []
    for c in lesson.claims:
        measured = c.measure(columns)
        out.append({"text": c.text, "metric": c.metric,
                    "measured": measured if math.isfinite(measured) else None,
                    "op": c.op, "value": c.value, "unit": c.unit, "holds": c.holds(measured)})
    return out


def measure(lesson: Lesson | str, seeds: tuple[int, ...] = SEEDS) -> np.ndarray:
    """Every claim's metric on the lesson's flight with each seed, at its own duration.

    Returns
    -------
    numpy.ndarray
        (len(claims), len(seeds)): row ``i`` is claim ``i``'s metric over the seeds, whose
        minimum and maximum the claim's ``spread`` quotes.
    """
    from .recording import fly  # flying needs the simulation, which this module does not

    if isinstance(lesson, str):
        lesson = get(lesson)
    out = np.empty((len(lesson.claims), len(seeds)))
    for j, seed in enumerate(seeds):
        columns = fly(lesson, seed=seed)
        out[:, j] = [c.measure(columns) for c in lesson.claims]
    return out


def lesson_info(lesson: Lesson | str) -> dict[str, Any]:
    """The lesson as JSON-able data (what ``GET /api/lessons`` lists)."""
    if isinstance(lesson, str):
        lesson = get(lesson)
    return {
        "name": lesson.name, "title": lesson.title, "preset": lesson.preset,
        "seed": lesson.seed, "duration_s": lesson.duration_s, "watch": list(lesson.watch),
        "claims": [{"text": c.text, "metric": c.metric, "args": dict(c.args), "op": c.op,
                    "value": c.value, "unit": c.unit} for c in lesson.claims],
        "steps": list(lesson.steps), "questions": list(lesson.questions),
    }


__all__ = ["DEFAULT", "LESSONS", "METRICS", "NAMES", "SEEDS", "Claim", "Lesson", "Metric",
           "claim", "evaluate", "for_preset", "format_spread", "get", "lesson_info", "measure"]
