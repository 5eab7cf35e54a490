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

Some traces are *derived*: computed from schema fields by a :class:`Derived` rule (the b-sum
``b1 + b2``, ``1 + a1 + a2``, the relative gain error ``M/M* - 1`` in percent). Their ``field`` is
a name of their own, not a schema field; :func:`values` computes them from telemetry columns (the
page computes them the same way, static/store.js). :func:`figures` includes them only when asked
(``derived=True``): a renderer that reads each trace's ``field`` from the columns directly draws
the others unchanged. Figures may also declare a shaded band around a trace (``M* +- 5 %``), event
markers (the first rise of a flag field: the twin's first fault, the band binding, identification
freezing) and notes (a caption line shown where it applies, e.g. only with the arx4 structure).

:func:`plotly_figures` draws every figure, derived traces included, as plotly Figures for
notebooks (through :func:`app.report.draw_figure`).
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from dataclasses import dataclass, replace
from typing import TYPE_CHECKING, Any, Literal

import numpy as np

from sim_core.params import CHANNELS
from sim_core.telemetry import (
    FAULT_ATTITUDE,
    FAULT_GROUND,
    FAULT_NAN,
    TIME_FIELD,
    TWIN_PREFIX,
    schema,
)

if TYPE_CHECKING:
    import plotly.graph_objects as go

#: Schema units shown in another unit on the axes: (display unit, factor from the schema's unit).
DISPLAY_UNITS: dict[str, tuple[str, float]] = {"rad": ("deg", 180.0 / math.pi)}
#: How a dimensionless schema unit reads on an axis.
DIMENSIONLESS = {"1": "-"}
#: The tolerance the lessons' text states for M against M* (the shaded band of the gain charts).
M_TOLERANCE = 0.05

#: Colours: adaptive flight blue, the twin orange (drawn wide and under the flight, so it shows
#: where the two coincide), references black and dashed, models grey and dashed.
COLOURS: dict[str, str] = {
    "flight": "#1f5fbf", "twin": "#f2a541", "ref": "#222222", "model": "#777777",
    "c1": "#1f5fbf", "c2": "#2e9e44", "c3": "#c23b22", "c4": "#8a4fbf", "limit": "#d62728",
    "fault": "#c5221f", "band": "#b06f00", "frozen": "#6b6f76",
}
CHANNEL_TITLES: dict[str, str] = {"roll": "roll", "pitch": "pitch", "yaw": "yaw", "alt": "altitude"}
CHANNEL_COLOURS: dict[str, str] = {"roll": COLOURS["c1"], "pitch": COLOURS["c2"],
                                   "yaw": COLOURS["c3"], "alt": COLOURS["c4"]}
#: The linearised model's denominator, eq. 22: A(z^-1) = (1 - z^-1)^2, so a1 = -2 and a2 = 1.
MODEL_A: dict[str, float] = {"a1": -2.0, "a2": 1.0}

_UNITS: dict[str, str] = {f.name: f.unit for f in schema(twin=True)}

Dash = Literal["solid", "dash", "dot"]


@dataclass(frozen=True)
class Derived:
    """How a derived trace is computed from schema fields (in the schema's units).

    ``op = "sum"``: ``offset + sum(weight * field)`` (weights default to 1);
    ``op = "rel_error"``: ``100 (a / b - 1)`` in percent, for ``fields = (a, b)``.
    """

    op: Literal["sum", "rel_error"]
    fields: tuple[str, ...]
    weights: tuple[float, ...] = ()
    offset: float = 0.0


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
    derived: Derived | None = None
    """How the trace is computed from schema fields; None: ``field`` is a schema field."""

    @property
    def twin(self) -> bool:
        """True when the trace shows the twin (only drawn when the run has one)."""
        return self.field.startswith(TWIN_PREFIX)

    @property
    def sources(self) -> tuple[str, ...]:
        """The schema fields the trace is made of (its own field, or its derived rule's)."""
        out = self.derived.fields if self.derived else (self.field,)
        return (*out, self.x_field) if self.x_field else out


@dataclass(frozen=True)
class ModelLine:
    """A horizontal line at a model's constant value (e.g. a1 = -2 of eq. 22)."""

    value: float
    label: str
    colour: str


@dataclass(frozen=True)
class Band:
    """A shaded band ``field * (1 +- rel)`` on a panel (M* +- 5 %), in the field's display unit."""

    field: str
    rel: float
    label: str
    colour: str


@dataclass(frozen=True)
class Marker:
    """Vertical lines where a flag field rises: where ``field`` (masked by ``bits`` when non-zero)
    turns non-zero after at least ``quiet_s`` of being zero (or only the first time), from
    ``after_s`` on."""

    field: str
    label: str
    colour: str
    bits: int = 0
    first_only: bool = False
    quiet_s: float = 2.0
    after_s: float = 1.0
    """Rises before this time are not marked: every flight's first reference step saturates a
    rotor, which freezes the identification for a moment (the lessons' text says so)."""


@dataclass(frozen=True)
class Note:
    """A caption line under a figure, shown only while the flat parameter ``param`` equals
    ``value`` (always, with ``param = ""``)."""

    text: str
    param: str = ""
    value: str = ""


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
    band: Band | None = None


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
    markers: tuple[Marker, ...] = ()
    notes: tuple[Note, ...] = ()
    live: bool = False
    """The page's legend shows each trace's newest value (the gain error in percent)."""

    @property
    def fields(self) -> set[str]:
        """Every telemetry field the figure's traces are drawn from (y and x, the sources of
        derived traces), including the time axis."""
        out = set() if any(t.x_field for p in self.panels for t in p.traces) else {TIME_FIELD.name}
        for p in self.panels:
            for t in p.traces:
                out.update(t.sources)
        return out

    @property
    def all_fields(self) -> set[str]:
        """:attr:`fields` and the fields of the figure's bands and markers."""
        out = self.fields | {m.field for m in self.markers}
        return out | {p.band.field for p in self.panels if p.band}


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


def derived_trace(name: str, label: str, colour: str, rule: Derived, *, dash: Dash = "solid",
                  width_px: float = 1.5) -> Trace:
    """A derived :class:`Trace` named ``name``, its display unit from its rule: a sum has the unit
    of its fields (all one unit), a relative error is in percent.

    Raises
    ------
    ValueError
        For a source field the schema lacks, or a sum of fields of different units.
    """
    units = {_unit(f) for f in rule.fields}
    if rule.op == "rel_error":
        unit, scale = "%", 1.0
    elif len(units) == 1:
        unit, scale = display_unit(units.pop())
    else:
        raise ValueError(f"{name}: a sum needs fields of one unit, not {sorted(units)}")
    return Trace(name, label, colour, dash, width_px, None, False, unit, scale, 1.0, rule)


def values(tr: Trace, columns: Mapping[str, np.ndarray]) -> np.ndarray:
    """The trace's samples in the schema's units (before ``tr.scale``): its field's column, or its
    derived rule applied to the source columns."""
    rule = tr.derived
    if rule is None:
        return np.asarray(columns[tr.field], dtype=float)
    cols = [np.asarray(columns[f], dtype=float) for f in rule.fields]
    if rule.op == "rel_error":
        with np.errstate(divide="ignore", invalid="ignore"):
            return 100.0 * (cols[0] / cols[1] - 1.0)
    weights = rule.weights or (1.0,) * len(cols)
    return rule.offset + sum(w * c for w, c in zip(weights, cols, strict=True))


def derived_columns(columns: Mapping[str, np.ndarray]) -> dict[str, np.ndarray]:
    """Every derived trace of :data:`FIGURES` whose sources are in ``columns``, by trace field, in
    the schema's units: merged into the columns, they let a renderer that reads ``columns[field]``
    draw ``figures(..., derived=True)``."""
    out: dict[str, np.ndarray] = {}
    for fig in FIGURES:
        for p in fig.panels:
            for t in p.traces:
                if t.derived and t.field not in out and all(f in columns for f in t.sources):
                    out[t.field] = values(t, columns)
    return out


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


#: The faults a marker calls a fault: not the saturation of a flight's first steps (every
#: flight's first reference step saturates a rotor) nor the band, which has markers of its own.
_FAULTS = FAULT_NAN | FAULT_GROUND | FAULT_ATTITUDE
#: The twin's first fault, marked on the charts that compare it with the flight.
_TWIN_FAULT = Marker(f"{TWIN_PREFIX}fault", "{twin}: first fault", COLOURS["fault"], bits=_FAULTS,
                     first_only=True)
#: The flight's attitude fault, on its response charts.
_ATTITUDE_FAULT = Marker("fault", "attitude fault", COLOURS["fault"], bits=FAULT_ATTITUDE)


def _response(ch: str, number: int) -> Figure:
    name = CHANNEL_TITLES[ch]
    return Figure(
        f"chart-{ch}", "flight", f"{name.capitalize()} and its reference", f"Fig. {number}",
        f"Fig. {number}. Time history of the expected {name} and the input.",
        (panel(name, [
            trace(TWIN_PREFIX + ch, "{twin}", COLOURS["twin"], width_px=3.5),
            trace(ch, "{flight}", COLOURS["flight"]),
            trace(f"{ch}_ref", "reference", COLOURS["ref"], dash="dash", width_px=1.2),
        ]),), markers=(_TWIN_FAULT, _ATTITUDE_FAULT))


#: Why b1 and b2 drift apart while their sum holds (shown under the paper's identification
#: figures).
B_DRIFT_NOTE = ("b1 and b2 apart drift: b1 - b2 is not excited when u(k-1) ≈ u(k-2), so only "
                "their sum is identified (the figure above it).")
#: Where the paper's arx4 structure is biased (shown under the b-sum while the flight flies it).
ARX4_BIAS_NOTE = ("arx4: in a long hold the b-sum sits 25-30 % above its model, and its error "
                  "follows 1 + a1 + a2; known-a (a1, a2 fixed by the physics) has no such bias.")
#: The b-sum figure's reading.
B_SUM_NOTE = ("b1 + b2 is the loop's gain, K T² at the current mass (dashed); 1 + a1 + a2 is 0 "
              "for the double integrator.")


def _ident_sum(ch: str) -> Figure:
    """The identification as it matters to M: the b-sum against its model, and 1 + a1 + a2."""
    name = CHANNEL_TITLES[ch]
    notes = (Note(B_SUM_NOTE), Note(ARX4_BIAS_NOTE, "model_structure", "arx4"))
    return Figure(
        f"chart-idsum-{ch}", "ident", f"{name.capitalize()}: b-sum b1 + b2 and 1 + a1 + a2", "",
        f"{name.capitalize()}: the b-sum b1 + b2 against its model 2 b1 = K T² (top) and "
        f"1 + a1 + a2 (bottom). " + " ".join(n.text for n in notes),
        (
            panel("b1 + b2", [
                derived_trace(f"bsum_{ch}", "b1 + b2", COLOURS["c1"],
                              Derived("sum", (f"b1_{ch}", f"b2_{ch}"))),
                derived_trace(f"bsum_model_{ch}", "model 2 b1 = K T²", COLOURS["model"],
                              Derived("sum", (f"b1_model_{ch}",), (2.0,)), dash="dash"),
            ], exponent=True, settled=True),
            panel("1 + a1 + a2", [
                derived_trace(f"asum_{ch}", "1 + a1 + a2", COLOURS["c2"],
                              Derived("sum", (f"a1_{ch}", f"a2_{ch}"), offset=1.0)),
            ], model_lines=(ModelLine(1.0 + sum(MODEL_A.values()), "model = 0", COLOURS["c2"]),),
                settled=True),
        ),
        markers=(Marker(f"frozen_{ch}", f"{ch} frozen", COLOURS["frozen"]),),
        notes=notes)


def _ident(ch: str, number: int) -> Figure:
    name = CHANNEL_TITLES[ch]
    return Figure(
        f"chart-id-{ch}", "ident", f"{name.capitalize()}: identified ARX parameters",
        f"Figs. {number}-{number + 1}",
        f"Figs. {number}-{number + 1}. Time history of a1 and a2 (Fig. {number}, top) and of b1 "
        f"and b2 (Fig. {number + 1}, bottom) for {name}. {B_DRIFT_NOTE}",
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
        ),
        notes=(Note(B_DRIFT_NOTE),))


def _gain(pair: tuple[str, str], number: int) -> Figure:
    """Figs. 11-12: one panel per channel, since M's unit differs between angles and altitude."""
    names = " and ".join(CHANNEL_TITLES[ch] for ch in pair)
    panels = []
    pct = f"{100 * M_TOLERANCE:g} %"
    for ch in pair:
        colour = CHANNEL_COLOURS[ch]
        panels.append(panel("M", [  # the legend names the channel: a short title fits
            trace(f"M_{ch}", f"M {ch}", colour),
            trace(f"M_ideal_{ch}", f"M* {ch} (ideal, 1/K)", colour, dash="dash", width_px=1.2),
            trace(f"{TWIN_PREFIX}M_{ch}", f"M {ch}, {{twin}}", colour, dash="dot", width_px=1.2),
        ], settled=True, band=Band(f"M_ideal_{ch}", M_TOLERANCE, f"M* ± {pct}", colour)))
    markers = tuple(Marker(f"band_hit_{ch}", f"{ch}: band holds M", COLOURS["band"])
                    for ch in pair)
    markers += tuple(Marker(f"frozen_{ch}", f"{ch} frozen", COLOURS["frozen"]) for ch in pair)
    return Figure(
        f"chart-M-{''.join(pair)}", "gain",
        f"Adaptive gain M and ideal M*: {', '.join(CHANNEL_TITLES[ch] for ch in pair)}",
        f"Fig. {number}", f"Fig. {number}. Time history of the M value for {names}, with M* ± {pct}"
        " shaded.", tuple(panels), markers=(*markers, _TWIN_FAULT))


def _gain_error() -> Figure:
    """Each channel's M/M* - 1 in percent, the measure of the lessons' claims, within +- 5 %."""
    pct = 100 * M_TOLERANCE
    traces = [derived_trace(f"M_error_{ch}", ch, CHANNEL_COLOURS[ch],
                            Derived("rel_error", (f"M_{ch}", f"M_ideal_{ch}"))) for ch in CHANNELS]
    traces += [derived_trace(f"{TWIN_PREFIX}M_error_{ch}", f"{ch}, {{twin}}", CHANNEL_COLOURS[ch],
                             Derived("rel_error", (f"{TWIN_PREFIX}M_{ch}",
                                                   f"{TWIN_PREFIX}M_ideal_{ch}")),
                             dash="dot", width_px=1.2) for ch in CHANNELS]
    return Figure(
        "chart-M-error", "gain", f"Gain error M/M* − 1 against ± {pct:g} %", "",
        f"The adaptive gain's relative error M/M* - 1 per channel, in percent; dashed: ± {pct:g} %.",
        (panel("M/M* − 1", traces, model_lines=(
            ModelLine(pct, f"+{pct:g} %", COLOURS["model"]),
            ModelLine(-pct, f"−{pct:g} %", COLOURS["model"]))),),
        markers=(_TWIN_FAULT,), live=True)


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
    _gain_error(),
    _health(),
    *(f for ch, n in zip(CHANNELS, range(3, 11, 2), strict=True)
      for f in (_ident_sum(ch), _ident(ch, n))),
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

def figures(twin: bool = True, derived: bool = False) -> tuple[Figure, ...]:
    """The figures of a run with (or without) a twin: twin traces left out without one.

    Derived traces are included only with ``derived=True`` (a renderer then computes them with
    :func:`values`, or reads them from :func:`derived_columns`). A panel left with no trace is
    left out, and so is a figure left with no panel; markers and bands of twin fields go with
    the twin.
    """
    if twin and derived:
        return FIGURES

    def keep(t: Trace) -> bool:
        return (twin or not t.twin) and (derived or t.derived is None)

    out = []
    for fig in FIGURES:
        panels = tuple(replace(p, traces=tuple(t for t in p.traces if keep(t)))
                       for p in fig.panels)
        if any(p.traces for p in panels):
            markers = tuple(m for m in fig.markers if twin or not m.field.startswith(TWIN_PREFIX))
            out.append(replace(fig, panels=tuple(p for p in panels if p.traces), markers=markers))
    return tuple(out)


def plotly_figures(columns: Mapping[str, np.ndarray], *, params: Mapping[str, Any] | None = None,
                   max_points: int | None = None) -> dict[str, go.Figure]:
    """Every figure drawn from telemetry columns as a plotly Figure, by figure id (for notebooks).

    The same drawing as report.html (:func:`app.report.draw_figure`), derived traces included.

    Parameters
    ----------
    columns : Mapping[str, numpy.ndarray]
        Telemetry columns of one flight (schema names, schema units, ``t_s`` included), e.g.
        ``sim_core.recording.fly(...)``; the twin is drawn when its columns are there.
    params : Mapping[str, Any], optional
        The flight's flat parameters: what the flight and the twin fly (legends), limit lines.
    max_points : int, optional
        At most this many samples per trace (default: the report's).

    Returns
    -------
    dict of str to plotly.graph_objects.Figure
        In :data:`FIGURES` order.
    """
    from . import report  # the report imports this module: imported here, when first drawn

    params = dict(params or {})
    c = report.decimate(columns, max_points or report.MAX_POINTS_PER_TRACE)
    c.update(derived_columns(c))
    has_twin = all(f in columns for d in FIGURES for f in d.fields)
    labels = {"twin": f"twin ({report.twin_label(params)})", "flight": report.flight_label(params)}
    return {d.id: report.draw_figure(d, c, labels, params).figure
            for d in figures(has_twin, derived=True)}
