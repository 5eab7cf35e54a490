"""The one definition of every figure: the live page's charts and report.html's figures.

Each :class:`Figure` says what it shows as plain data: its panels (stacked subplots sharing the x
axis), per panel the traces as telemetry field names with their legend labels, the model lines,
and the axis titles. Units and display scales are not written here: they come from the telemetry
schema (:mod:`sim_core.telemetry`), with radians shown in degrees (:data:`DISPLAY_UNITS`). The page
fetches the definitions from ``GET /api/figures`` (these dataclasses as JSON) and :mod:`app.report`
draws the same ones with plotly's Python API.

Trace labels may hold ``{twin}`` and ``{flight}``: what the comparison flight and the flight fly
(``twin (adaptive, kalman, arx4)``), filled in by each renderer. A trace whose field has the
``twin_`` prefix is drawn only when the run has a twin; :func:`figures` leaves it out otherwise.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, replace
from typing import Any, Literal

from sim_core.params import CHANNELS
from sim_core.telemetry import TIME_FIELD, TWIN_PREFIX, schema

#: Schema units shown in another unit on the axes: (display unit, factor from the schema's unit).
DISPLAY_UNITS: dict[str, tuple[str, float]] = {"rad": ("deg", 180.0 / math.pi)}
#: How a dimensionless schema unit reads on an axis.
DIMENSIONLESS = {"1": "-"}

#: Colours: adaptive flight blue, the twin orange (drawn wide and under the flight, so it shows
#: where the two coincide), references black and dashed, models grey and dashed.
COLOURS: dict[str, str] = {
    "flight": "#1f5fbf", "twin": "#f2a541", "ref": "#222222", "model": "#777777",
    "c1": "#1f5fbf", "c2": "#2e9e44", "c3": "#c23b22", "c4": "#8a4fbf", "limit": "#d62728",
}
CHANNEL_TITLES: dict[str, str] = {"roll": "roll", "pitch": "pitch", "yaw": "yaw", "alt": "altitude"}
CHANNEL_COLOURS: dict[str, str] = {"roll": COLOURS["c1"], "pitch": COLOURS["c2"],
                                   "yaw": COLOURS["c3"], "alt": COLOURS["c4"]}
#: The linearised model's denominator, eq. 22: A(z^-1) = (1 - z^-1)^2, so a1 = -2 and a2 = 1.
MODEL_A: dict[str, float] = {"a1": -2.0, "a2": 1.0}

_UNITS: dict[str, str] = {f.name: f.unit for f in schema(twin=True)}

Dash = Literal["solid", "dash", "dot"]


@dataclass(frozen=True)
class Trace:
    """One line: a telemetry field against time (or against ``x_field``), in display units."""

    field: str
    label: str
    colour: str
    dash: Dash = "solid"
    width_px: float = 1.5
    x_field: str | None = None
    right: bool = False
    """On the panel's right-hand axis."""
    unit: str = ""
    """The display unit, from the schema (filled in by :func:`trace`)."""
    scale: float = 1.0
    """Schema unit to display unit (180/pi for radians)."""
    x_scale: float = 1.0

    @property
    def twin(self) -> bool:
        """True when the trace shows the twin (only drawn when the run has one)."""
        return self.field.startswith(TWIN_PREFIX)


@dataclass(frozen=True)
class ModelLine:
    """A horizontal line at a model's constant value (e.g. a1 = -2 of eq. 22)."""

    value: float
    label: str
    colour: str


@dataclass(frozen=True)
class Panel:
    """One subplot: traces on a left axis and, optionally, on a right-hand one."""

    y_title: str
    """The left axis title with its unit, e.g. ``"roll (deg)"``."""
    traces: tuple[Trace, ...]
    right_title: str | None = None
    model_lines: tuple[ModelLine, ...] = ()
    log: bool = False
    exponent: bool = False
    """Tick labels in exponent form (values around 1e-4)."""
    settled: bool = False
    """The report's y-range shows the settled estimates, not the first transient."""


@dataclass(frozen=True)
class Limit:
    """A horizontal line at a parameter's value (the rotor-speed limit), on the first panel."""

    param: str
    label: str
    colour: str = COLOURS["limit"]


@dataclass(frozen=True)
class Figure:
    """One figure: a chart of the live page and a figure of report.html."""

    id: str
    group: str
    """Where the page puts it: flight, gain, health, ident or vehicle."""
    title: str
    paper: str
    """Which of the paper's figures it is (``"Figs. 3-4"``), or ``""``."""
    caption: str
    panels: tuple[Panel, ...]
    x_title: str = f"t ({TIME_FIELD.unit})"
    """The x axis title with its unit: time, or the quantity plotted against (Fig. 17)."""
    limit: Limit | None = None

    @property
    def fields(self) -> set[str]:
        """Every telemetry field the figure names (y and x), including the time axis."""
        out = set() if any(t.x_field for p in self.panels for t in p.traces) else {TIME_FIELD.name}
        for p in self.panels:
            for t in p.traces:
                out.add(t.field)
                if t.x_field:
                    out.add(t.x_field)
        return out


def display_unit(unit: str) -> tuple[str, float]:
    """A schema unit as shown on an axis, and the factor from the schema's unit to it."""
    if unit in DISPLAY_UNITS:
        return DISPLAY_UNITS[unit]
    return DIMENSIONLESS.get(unit, unit), 1.0


def _unit(field: str) -> str:
    try:
        return _UNITS[field]
    except KeyError:
        raise ValueError(f"{field}: not a telemetry field of the schema") from None


def trace(field: str, label: str, colour: str, *, dash: Dash = "solid", width_px: float = 1.5,
          x_field: str | None = None, right: bool = False) -> Trace:
    """A :class:`Trace` with its display unit and scales taken from the schema.

    Raises
    ------
    ValueError
        ``"<field>: not a telemetry field of the schema"`` for a name the schema lacks.
    """
    unit, scale = display_unit(_unit(field))
    x_scale = display_unit(_unit(x_field))[1] if x_field else 1.0
    return Trace(field, label, colour, dash, width_px, x_field, right, unit, scale, x_scale)


def field_title(quantity: str, field: str) -> str:
    """``"<quantity> (<display unit of field>)"``."""
    return f"{quantity} ({display_unit(_unit(field))[0]})"


def axis_title(quantity: str, traces: tuple[Trace, ...]) -> str:
    """``"<quantity> (<unit>)"`` with the one display unit of ``traces``.

    Raises
    ------
    ValueError
        When the traces of one axis have different units.
    """
    units = {t.unit for t in traces}
    if len(units) != 1:
        raise ValueError(f"{quantity}: the traces of one axis need one unit, not {sorted(units)}")
    return f"{quantity} ({units.pop()})"


def panel(quantity: str, traces: list[Trace], *, right_quantity: str | None = None,
          **kwargs: Any) -> Panel:
    """A :class:`Panel` whose axis titles carry the units of its traces."""
    left = tuple(t for t in traces if not t.right)
    right = tuple(t for t in traces if t.right)
    return Panel(axis_title(quantity, left), (*left, *right),
                 axis_title(right_quantity or quantity, right) if right else None, **kwargs)


def _response(ch: str, number: int) -> Figure:
    name = CHANNEL_TITLES[ch]
    return Figure(
        f"chart-{ch}", "flight", f"{name.capitalize()} and its reference", f"Fig. {number}",
        f"Fig. {number}. Time history of the expected {name} and the input.",
        (panel(name, [
            trace(TWIN_PREFIX + ch, "{twin}", COLOURS["twin"], width_px=3.5),
            trace(ch, "{flight}", COLOURS["flight"]),
            trace(f"{ch}_ref", "reference", COLOURS["ref"], dash="dash", width_px=1.2),
        ]),))


def _ident(ch: str, number: int) -> Figure:
    name = CHANNEL_TITLES[ch]
    return Figure(
        f"chart-id-{ch}", "ident", f"{name.capitalize()}: identified ARX parameters",
        f"Figs. {number}-{number + 1}",
        f"Figs. {number}-{number + 1}. Time history of a1 and a2 (Fig. {number}, top) and of b1 "
        f"and b2 (Fig. {number + 1}, bottom) for {name}.",
        (
            panel("a1, a2", [trace(f"a1_{ch}", "a1", COLOURS["c1"]),
                             trace(f"a2_{ch}", "a2", COLOURS["c2"])],
                  model_lines=tuple(ModelLine(v, f"{k} model = {v:g}", COLOURS[f"c{i}"])
                                    for i, (k, v) in enumerate(MODEL_A.items(), start=1)),
                  settled=True),
            panel("b1, b2", [trace(f"b1_{ch}", "b1", COLOURS["c1"]),
                             trace(f"b2_{ch}", "b2", COLOURS["c2"]),
                             trace(f"b1_model_{ch}", "b1 = b2 model (K T²/2)", COLOURS["model"],
                                   dash="dash")],
                  exponent=True, settled=True),
        ))


def _gain(pair: tuple[str, str], number: int) -> Figure:
    """Figs. 11-12: one panel per channel, since M's unit differs between angles and altitude."""
    names = " and ".join(CHANNEL_TITLES[ch] for ch in pair)
    panels = []
    for ch in pair:
        colour = CHANNEL_COLOURS[ch]
        panels.append(panel("M", [  # the legend names the channel: a short title fits
            trace(f"M_{ch}", f"M {ch}", colour),
            trace(f"M_ideal_{ch}", f"M* {ch} (ideal, 1/K)", colour, dash="dash", width_px=1.2),
            trace(f"{TWIN_PREFIX}M_{ch}", f"M {ch}, {{twin}}", colour, dash="dot", width_px=1.2),
        ], settled=True))
    return Figure(
        f"chart-M-{''.join(pair)}", "gain",
        f"Adaptive gain M and ideal M*: {', '.join(CHANNEL_TITLES[ch] for ch in pair)}",
        f"Fig. {number}", f"Fig. {number}. Time history of the M value for {names}.",
        tuple(panels))


def _health() -> Figure:
    angles = [ch for ch in CHANNELS if _UNITS[ch] == "rad"]
    return Figure(
        "chart-health", "health", "Estimator health: covariance trace and a-priori residuals", "",
        "Estimator health: trace of the covariance P (log axis) and the a-priori residuals.",
        (
            panel("trace(P)", [
                *(trace(f"trace_P_{ch}", ch, CHANNEL_COLOURS[ch]) for ch in CHANNELS),
                *(trace(f"{TWIN_PREFIX}trace_P_{ch}", f"{ch}, {{twin}}", CHANNEL_COLOURS[ch],
                        dash="dot", width_px=1.2) for ch in CHANNELS),
            ], log=True),
            panel("residual", [
                *(trace(f"residual_{ch}", f"residual {ch}", CHANNEL_COLOURS[ch], width_px=1.2,
                        right=ch not in angles) for ch in CHANNELS),
            ], right_quantity="residual altitude"),
        ))


FIGURES: tuple[Figure, ...] = (
    *(_response(ch, n) for ch, n in zip(CHANNELS, range(13, 17), strict=True)),
    Figure(
        "chart-rollpitch", "flight", "Roll against pitch", "Fig. 17",
        "Fig. 17. Relation between roll and pitch during the change of altitude.",
        (panel("pitch", [
            trace("twin_pitch", "{twin}", COLOURS["twin"], width_px=3.5, x_field="twin_roll"),
            trace("pitch", "{flight}", COLOURS["flight"], x_field="roll"),
            trace("pitch_ref", "reference", COLOURS["ref"], dash="dash", width_px=1.2,
                  x_field="roll_ref"),
        ]),), field_title("roll", "roll")),
    Figure(
        "chart-mass", "flight", "Mass carried and tether length", "eq. 24",
        "Mass carried (m = m0 + rho h, eq. 24) and tether length.",
        (panel("mass", [
            trace("twin_mass_kg", "mass, {twin}", COLOURS["twin"], width_px=3.5),
            trace("mass_kg", "mass, {flight}", COLOURS["flight"]),
            trace("twin_tether_length_m", "tether length, {twin}", COLOURS["c4"], dash="dot",
                  width_px=1.2, right=True),
            trace("tether_length_m", "tether length", COLOURS["c4"], dash="dash", right=True),
        ], right_quantity="tether"),)),
    _gain(("roll", "pitch"), 11),
    _gain(("yaw", "alt"), 12),
    _health(),
    *(_ident(ch, n) for ch, n in zip(CHANNELS, range(3, 11, 2), strict=True)),
    Figure(
        "chart-rotors", "vehicle", "Rotor speeds and the saturation limit", "",
        "Rotor speeds and the saturation limit.",
        (panel("ω", [trace(f"omega_{i}_radps", f"rotor {i}", COLOURS[f"c{i}"], width_px=1.2)
                     for i in range(1, 5)]),),
        limit=Limit("omega_max_radps", "ω max (saturation)")),
    Figure(
        "chart-wind", "vehicle", "Wind at the vehicle", "",
        "Wind at the vehicle: mean + turbulence + gust, world frame.",
        (panel("wind", [trace("wind_x_mps", "x (north)", COLOURS["c1"]),
                        trace("wind_y_mps", "y (west)", COLOURS["c2"]),
                        trace("wind_z_mps", "z (up)", COLOURS["c3"])]),),
    ),
)
"""Every figure, in the page's order within each group."""

def figures(twin: bool = True) -> tuple[Figure, ...]:
    """The figures of a run with (or without) a twin: twin traces left out without one.

    A figure left with no trace at all (one that shows only the twin) is left out too.
    """
    if twin:
        return FIGURES
    out = []
    for fig in FIGURES:
        panels = tuple(replace(p, traces=tuple(t for t in p.traces if not t.twin))
                       for p in fig.panels)
        if any(p.traces for p in panels):
            out.append(replace(fig, panels=tuple(p for p in panels if p.traces)))
    return tuple(out)
