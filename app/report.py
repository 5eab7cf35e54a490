"""The offline HTML report of one run: the paper's Figs. 3-17 redrawn from its telemetry.

The report is one self-contained file. plotly.js is inlined once in the page head and every figure
is drawn by it, so the file opens without a network connection and loads nothing from elsewhere.
Angles are stored in radians everywhere in tetherlab; the report converts them to degrees at the
plotting edge and says so on every axis.
"""

from __future__ import annotations

import html
import logging
import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import plotly.graph_objects as go
import plotly.offline
from plotly.subplots import make_subplots

from sim_core.params import CHANNELS
from sim_core.telemetry import TWIN_PREFIX, schema

log = logging.getLogger(__name__)

#: Upper bound on the points drawn per trace; 80 s at 50 Hz is exactly 4000.
MAX_POINTS_PER_TRACE: int = 4000

ANGLE_CHANNELS: frozenset[str] = frozenset({"roll", "pitch", "yaw"})
CHANNEL_TITLES: dict[str, str] = {
    "roll": "roll", "pitch": "pitch", "yaw": "yaw", "alt": "altitude",
}
MODEL_A: dict[str, float] = {"a1": -2.0, "a2": 1.0}  # linearised model: A(z^-1) = (1 - z^-1)^2
FIGURE_HEIGHT_PX: int = 380
TEMPLATE = "plotly_white"
PLOT_CONFIG: dict[str, Any] = {"displaylogo": False, "responsive": True}
FIXED_LABEL = "fixed gain"
"""What the twin flies when nothing says otherwise (the schema's default twin label)."""
COLOURS: tuple[str, ...] = ("#1f77b4", "#d62728", "#2ca02c", "#9467bd", "#ff7f0e", "#8c564b")

_UNITS: dict[str, str] = {f.name: f.unit for f in schema(twin=False)}


@dataclass(frozen=True)
class Figure:
    """One captioned figure of the report."""

    anchor: str
    caption: str
    figure: go.Figure

    @property
    def label(self) -> str:
        """Short name for the table of contents: "Fig. 3", or the caption's first word."""
        if self.caption.startswith("Fig. "):
            return "Fig. " + self.caption.split(".")[1].strip()
        return self.caption.split()[0].rstrip(":.")


def decimate(columns: Mapping[str, np.ndarray], max_points: int = MAX_POINTS_PER_TRACE
             ) -> dict[str, np.ndarray]:
    """Keep every k-th row, with the smallest k that leaves at most ``max_points`` rows.

    A constant stride keeps a uniform time base uniform, so traces can be drawn from ``x0`` and
    ``dx`` instead of carrying their own copy of the time column.

    Parameters
    ----------
    columns : Mapping[str, numpy.ndarray]
        Telemetry columns, all of one length.
    max_points : int, optional
        Maximum number of rows kept.

    Returns
    -------
    dict of str to numpy.ndarray
        The same columns, decimated: ``t_s`` as float64, the rest as float32 (ample for plotting,
        and half the file size).
    """
    n = len(columns["t_s"])
    stride = max(1, math.ceil(n / max_points))
    return {k: np.asarray(v, dtype=float)[::stride].astype(np.float64 if k == "t_s" else np.float32)
            for k, v in columns.items()}


def _x_kwargs(x: np.ndarray) -> dict[str, Any]:
    """Trace x-data: ``x0`` and ``dx`` for a uniformly spaced axis (most of them), else ``x``."""
    x = np.asarray(x, dtype=float)
    if x.size >= 2 and np.all(np.isfinite(x)):
        dx = (x[-1] - x[0]) / (x.size - 1)
        if dx > 0 and np.allclose(np.diff(x), dx, rtol=1e-6, atol=0.0):
            return {"x0": float(x[0]), "dx": float(dx)}
    return {"x": x}


def _display(ch: str, values: np.ndarray) -> np.ndarray:
    """Channel values in display units: degrees for angles, metres for altitude."""
    return np.degrees(values) if ch in ANGLE_CHANNELS else values


def _channel_unit(ch: str) -> str:
    return "deg" if ch in ANGLE_CHANNELS else "m"


def _robust_range(series: Sequence[np.ndarray], t: np.ndarray, *, include: Sequence[float] = (),
                  skip_s: float = 1.0) -> list[float] | None:
    """A y-range that shows the settled estimates rather than the first RLS transient.

    The 1st-99th percentile of every series after ``skip_s`` seconds, stretched to the values in
    ``include`` (the model's) and widened by 10 %; a double-click on the plot still autoscales to
    the whole history.
    """
    late = t > skip_s if np.any(t > skip_s) else np.ones_like(t, dtype=bool)
    values = np.concatenate([np.asarray(s, dtype=float)[late] for s in series])
    values = values[np.isfinite(values)]
    if values.size == 0:
        return None
    lo, hi = np.percentile(values, [1.0, 99.0])
    extra = [v for v in include if math.isfinite(v)]
    lo, hi = min([lo, *extra]), max([hi, *extra])
    span = hi - lo
    if span <= 0:
        span = max(abs(hi), 1e-12)
    return [float(lo - 0.1 * span), float(hi + 0.1 * span)]


def _line(x: np.ndarray, y: np.ndarray, name: str, colour: str, *, dash: str | None = None,
          width: float = 1.5) -> go.Scatter:
    return go.Scatter(**_x_kwargs(x), y=y, name=name, mode="lines",
                      line={"color": colour, "dash": dash, "width": width})


def _layout(fig: go.Figure, *, x_title: str, y_title: str | None = None) -> go.Figure:
    fig.update_layout(template=TEMPLATE, height=FIGURE_HEIGHT_PX,
                      margin={"l": 70, "r": 20, "t": 30, "b": 50},
                      legend={"orientation": "h", "y": 1.12, "x": 0})
    fig.update_xaxes(title_text=x_title)
    if y_title is not None:
        fig.update_yaxes(title_text=y_title)
    return fig


def _identification_figures(c: Mapping[str, np.ndarray]) -> list[Figure]:
    """Figs. 3-10: the identified a1, a2 and b1, b2 against the linearised model, per channel."""
    t = c["t_s"]
    out: list[Figure] = []
    number = 3
    for ch in CHANNELS:
        title = CHANNEL_TITLES[ch]
        fig = go.Figure()
        for i, p in enumerate(("a1", "a2")):
            fig.add_trace(_line(t, c[f"{p}_{ch}"], f"{p} identified", COLOURS[i]))
            ends = t[[0, -1]] if t.size else t
            fig.add_trace(_line(ends, np.full(ends.shape, MODEL_A[p]), f"{p} linearised model",
                                COLOURS[i], dash="dash", width=1.2))
        rng = _robust_range([c[f"a1_{ch}"], c[f"a2_{ch}"]], t, include=list(MODEL_A.values()))
        _layout(fig, x_title="time (s)", y_title="a1, a2 (-)")
        fig.update_yaxes(range=rng)
        out.append(Figure(f"fig{number}", f"Fig. {number}. Time history of a1 and a2 for {title}.",
                          fig))
        number += 1

        fig = go.Figure()
        for i, p in enumerate(("b1", "b2")):
            fig.add_trace(_line(t, c[f"{p}_{ch}"], f"{p} identified", COLOURS[i]))
        fig.add_trace(_line(t, c[f"b1_model_{ch}"], "b1 = b2 linearised model (K T²/2)",
                            COLOURS[2], dash="dash", width=1.2))
        rng = _robust_range([c[f"b1_{ch}"], c[f"b2_{ch}"], c[f"b1_model_{ch}"]], t)
        _layout(fig, x_title="time (s)", y_title=f"b1, b2 ({_UNITS[f'b1_{ch}']})")
        fig.update_yaxes(range=rng)
        out.append(Figure(f"fig{number}", f"Fig. {number}. Time history of b1 and b2 for {title}.",
                          fig))
        number += 1
    return out


def twin_label(params: Mapping[str, Any]) -> str:
    """What the twin flies, from the flat parameters: "fixed gain" or "adaptive, kalman, arx4"
    (the words of the schema's meaning strings, :meth:`sim_core.Simulation.twin_label`)."""
    if params.get("twin_control", "fixed") != "adaptive":
        return FIXED_LABEL
    what = [str(params[k]) for k in ("twin_estimator", "twin_model_structure") if params.get(k)]
    return ", ".join(["adaptive", *what])


def _gain_figures(c: Mapping[str, np.ndarray], twin: bool,
                  label: str = FIXED_LABEL) -> list[Figure]:
    """Figs. 11-12: the adaptive gain M against its ideal M* = 1/K, two channels per figure."""
    t = c["t_s"]
    out: list[Figure] = []
    for number, pair in ((11, ("roll", "pitch")), (12, ("yaw", "alt"))):
        fig = make_subplots(rows=2, cols=1, shared_xaxes=True, vertical_spacing=0.08)
        for row, ch in enumerate(pair, start=1):
            name = CHANNEL_TITLES[ch]
            colours = COLOURS[3 * (row - 1):3 * row]  # distinct per panel: one shared legend
            fig.add_trace(_line(t, c[f"M_{ch}"], f"M {name}", colours[0]), row=row, col=1)
            fig.add_trace(_line(t, c[f"M_ideal_{ch}"], f"M* {name} (ideal, 1/K)", colours[1],
                                dash="dash"), row=row, col=1)
            series = [c[f"M_{ch}"], c[f"M_ideal_{ch}"]]
            if twin:
                fig.add_trace(_line(t, c[f"{TWIN_PREFIX}M_{ch}"], f"M {name}, twin ({label})",
                                    colours[2], dash="dot"), row=row, col=1)
                series.append(c[f"{TWIN_PREFIX}M_{ch}"])
            fig.update_yaxes(title_text=f"M {name} ({_UNITS[f'M_{ch}']})",
                             range=_robust_range(series, t), row=row, col=1)
        _layout(fig, x_title="")
        fig.update_layout(height=2 * FIGURE_HEIGHT_PX - 60)
        fig.update_xaxes(title_text="time (s)", row=2, col=1)
        label = " and ".join(CHANNEL_TITLES[ch] for ch in pair)
        out.append(Figure(f"fig{number}",
                          f"Fig. {number}. Time history of the M value for {label}.", fig))
    return out


def _response_figures(c: Mapping[str, np.ndarray], twin: bool,
                      label: str = FIXED_LABEL) -> list[Figure]:
    """Figs. 13-16: each channel against its reference (and the fixed-gain twin)."""
    t = c["t_s"]
    out: list[Figure] = []
    for number, ch in zip(range(13, 17), CHANNELS, strict=True):
        name = CHANNEL_TITLES[ch]
        fig = go.Figure()
        fig.add_trace(_line(t, _display(ch, c[f"{ch}_ref"]), "reference", "#444444", dash="dash"))
        fig.add_trace(_line(t, _display(ch, c[ch]), f"{name}, adaptive" if twin else name,
                            COLOURS[0]))
        if twin:
            fig.add_trace(_line(t, _display(ch, c[TWIN_PREFIX + ch]), f"{name}, twin ({label})",
                                COLOURS[1], width=1.2))
        _layout(fig, x_title="time (s)", y_title=f"{name} ({_channel_unit(ch)})")
        out.append(Figure(f"fig{number}",
                          f"Fig. {number}. Time history of the expected {name} and the input.",
                          fig))
    return out


def _roll_pitch_figure(c: Mapping[str, np.ndarray], twin: bool,
                       label: str = FIXED_LABEL) -> Figure:
    """Fig. 17: roll against pitch during the climb."""
    fig = go.Figure()
    fig.add_trace(_line(np.degrees(c["pitch_ref"]), np.degrees(c["roll_ref"]), "reference",
                        "#444444", dash="dash", width=1.0))
    fig.add_trace(_line(np.degrees(c["pitch"]), np.degrees(c["roll"]),
                        "adaptive" if twin else "response", COLOURS[0], width=1.0))
    if twin:
        fig.add_trace(_line(np.degrees(c[TWIN_PREFIX + "pitch"]),
                            np.degrees(c[TWIN_PREFIX + "roll"]), f"twin ({label})", COLOURS[1],
                            width=1.0))
    _layout(fig, x_title="pitch (deg)", y_title="roll (deg)")
    fig.update_layout(height=FIGURE_HEIGHT_PX + 120)
    caption = "Fig. 17. Relation between roll and pitch during the change of altitude."
    return Figure("fig17", caption, fig)


def _health_figure(c: Mapping[str, np.ndarray], twin: bool, label: str = FIXED_LABEL) -> Figure:
    """Estimator health: trace(P) per channel (log axis) and the a-priori residuals.

    The caption gives, per channel, the share of frames in which the safety band (not the
    estimate) set M and in which the identification was frozen (saturation, ground contact).
    """
    t = c["t_s"]
    fig = make_subplots(rows=2, cols=1, shared_xaxes=True, vertical_spacing=0.08,
                        specs=[[{}], [{"secondary_y": True}]])
    for i, ch in enumerate(CHANNELS):
        name = CHANNEL_TITLES[ch]
        fig.add_trace(_line(t, c[f"trace_P_{ch}"], f"trace(P) {name}", COLOURS[i]), row=1, col=1)
        if twin:
            fig.add_trace(_line(t, c[f"{TWIN_PREFIX}trace_P_{ch}"],
                                f"trace(P) {name}, twin ({label})", COLOURS[i], dash="dot",
                                width=1.2), row=1, col=1)
        fig.add_trace(_line(t, _display(ch, c[f"residual_{ch}"]),
                            f"residual {name} ({_channel_unit(ch)})", COLOURS[i], width=1.0),
                      row=2, col=1, secondary_y=ch == "alt")
    _layout(fig, x_title="")
    fig.update_layout(height=2 * FIGURE_HEIGHT_PX - 60)
    fig.update_yaxes(type="log", exponentformat="power", title_text="trace(P) (-)", row=1, col=1)
    fig.update_yaxes(title_text="residual, angles (deg)", row=2, col=1, secondary_y=False)
    fig.update_yaxes(title_text="residual, altitude (m)", row=2, col=1, secondary_y=True,
                     showgrid=False)
    fig.update_xaxes(title_text="time (s)", row=2, col=1)
    parts = []
    for ch in CHANNELS:
        band = float(np.nanmean(np.asarray(c[f"band_hit_{ch}"], dtype=float) > 0.5))
        frozen = float(np.nanmean(np.asarray(c[f"frozen_{ch}"], dtype=float) > 0.5))
        parts.append(f"{CHANNEL_TITLES[ch]} {100 * band:.0f} % / {100 * frozen:.0f} %")
    caption = ("Estimator health: trace of the covariance P (log axis) and the a-priori "
               "residuals. Frames with M held by the safety band / identification frozen: "
               + ", ".join(parts) + ".")
    return Figure("health", caption, fig)


def _vehicle_figures(c: Mapping[str, np.ndarray], twin: bool,
                     label: str = FIXED_LABEL) -> list[Figure]:
    """Figures beyond the paper: mass and tether, rotor speeds, wind."""
    t = c["t_s"]
    fig = make_subplots(rows=2, cols=1, shared_xaxes=True, vertical_spacing=0.08)
    fig.add_trace(_line(t, c["mass_kg"], "mass (eq. 24)", COLOURS[0]), row=1, col=1)
    fig.add_trace(_line(t, c["tether_length_m"], "tether length", COLOURS[2]), row=2, col=1)
    if twin:
        fig.add_trace(_line(t, c[TWIN_PREFIX + "mass_kg"], f"mass, twin ({label})", COLOURS[1],
                            dash="dot"), row=1, col=1)
        fig.add_trace(_line(t, c[TWIN_PREFIX + "tether_length_m"],
                            f"tether length, twin ({label})", COLOURS[3], dash="dot"),
                      row=2, col=1)
    _layout(fig, x_title="")
    fig.update_layout(height=2 * FIGURE_HEIGHT_PX - 60)
    fig.update_yaxes(title_text="mass (kg)", row=1, col=1)
    fig.update_yaxes(title_text="tether length (m)", row=2, col=1)
    fig.update_xaxes(title_text="time (s)", row=2, col=1)
    mass = Figure("mass", "Mass carried (m = m0 + rho h) and tether length.", fig)

    fig = go.Figure()
    for i in range(1, 5):
        fig.add_trace(_line(t, c[f"omega_{i}_radps"], f"rotor {i}", COLOURS[i - 1], width=1.0))
    _layout(fig, x_title="time (s)", y_title="rotor speed (rad/s)")
    rotors = Figure("rotors", "Rotor speeds.", fig)

    fig = go.Figure()
    for i, axis in enumerate("xyz"):
        fig.add_trace(_line(t, c[f"wind_{axis}_mps"], f"wind {axis}", COLOURS[i], width=1.0))
    _layout(fig, x_title="time (s)", y_title="wind velocity, world frame (m/s)")
    wind = Figure("wind", "Wind: mean + turbulence + gust (x north, y west, z up).", fig)
    return [mass, rotors, wind]


def build_figures(columns: Mapping[str, np.ndarray], *, twin: str = FIXED_LABEL) -> list[Figure]:
    """All figures of the report, in order, from (already decimated) telemetry columns.

    Parameters
    ----------
    columns : Mapping[str, numpy.ndarray]
        Telemetry columns; the twin is drawn when its ``twin_`` columns are present.
    twin : str, optional
        What the twin flies, for its legends (see :func:`twin_label`).

    Returns
    -------
    list of Figure
        Figs. 3-17 of the paper, the estimator-health figure, then the vehicle figures.
    """
    has_twin = TWIN_PREFIX + "roll" in columns
    return [
        *_identification_figures(columns),
        *_gain_figures(columns, has_twin, twin),
        *_response_figures(columns, has_twin, twin),
        _roll_pitch_figure(columns, has_twin, twin),
        _health_figure(columns, has_twin, twin),
        *_vehicle_figures(columns, has_twin, twin),
    ]


def _fmt(value: Any) -> str:
    """A table cell: numbers to 4 significant figures, ``None`` as a dash, all HTML-escaped."""
    if value is None:
        return "&ndash;"
    if isinstance(value, bool):
        return "yes" if value else "no"
    if isinstance(value, int):
        return str(value)
    if isinstance(value, float):
        return f"{value:.4g}" if math.isfinite(value) else html.escape(str(value))
    return html.escape(str(value))


def _scaled(value: float | None, factor: float) -> float | None:
    return None if value is None else value * factor


def _summary_html(summary: Mapping[str, Any], label: str = FIXED_LABEL) -> str:
    """The summary dictionary of :func:`sim_core.summary.summarize` as HTML tables."""
    fixed = summary.get("fixed")
    head = ["channel", "RMS error after 5 s"]
    if fixed:
        head.append(f"RMS error, twin ({label})")
    head += ["median |M/M* - 1|", "final M", "final M*", "final a1, a2 (model -2, 1)",
             "final b1, b2", "model b1 = b2"]
    rows = []
    for ch in CHANNELS:
        s = summary.get(ch)
        if not s:
            continue
        scale = math.degrees(1.0) if ch in ANGLE_CHANNELS else 1.0
        unit = _channel_unit(ch)
        ident = s["final_identified"]
        cells = [CHANNEL_TITLES[ch], f"{_fmt(_scaled(s['rms_error'], scale))} {unit}"]
        if fixed:
            cells.append(f"{_fmt(_scaled(fixed[ch]['rms_error'], scale))} {unit}")
        cells += [
            _fmt(s["median_M_rel_error"]), _fmt(s["final_M"]), _fmt(s["final_M_ideal"]),
            f"{_fmt(ident['a1'])}, {_fmt(ident['a2'])}",
            f"{_fmt(ident['b1'])}, {_fmt(ident['b2'])}",
            _fmt(s["final_model"]["b1"]),
        ]
        rows.append("<tr>" + "".join(f"<td>{cell}</td>" for cell in cells) + "</tr>")
    table = ("<table class='summary'><thead><tr>"
             + "".join(f"<th>{html.escape(h)}</th>" for h in head)
             + "</tr></thead><tbody>" + "".join(rows) + "</tbody></table>")

    faults = summary.get("fault_counts", {})
    fault_text = ", ".join(f"{html.escape(k)}: {_fmt(v)}" for k, v in faults.items()) or "none"
    facts = [
        ("duration", f"{_fmt(summary.get('duration_s'))} s"),
        ("final mass", f"{_fmt(summary.get('final_mass_kg'))} kg"),
        ("frames with faults", fault_text),
    ]
    if fixed:
        twin_faults = ", ".join(f"{html.escape(k)}: {_fmt(v)}"
                                 for k, v in fixed.get("fault_counts", {}).items())
        facts.append((f"frames with faults, twin ({label})", twin_faults or "none"))
    fact_rows = "".join(f"<tr><th>{html.escape(k)}</th><td>{v}</td></tr>" for k, v in facts)
    return f"<table class='facts'>{fact_rows}</table>{table}"


def _config_html(config_description: Mapping[str, Any]) -> str:
    rows = "".join(f"<tr><th>{html.escape(str(k))}</th><td>{_fmt(v)}</td></tr>"
                   for k, v in config_description.items())
    return f"<table class='config'>{rows}</table>"


_CSS = """
body { font-family: system-ui, sans-serif; margin: 1.5em auto; max-width: 1100px; color: #222; }
h1 { font-size: 1.5em; } h2 { font-size: 1.2em; margin-top: 2em; }
table { border-collapse: collapse; margin: 0.8em 0; font-size: 0.9em; }
th, td { border: 1px solid #ccc; padding: 0.25em 0.6em; text-align: left; }
table.summary td { font-variant-numeric: tabular-nums; }
figure { margin: 1.5em 0; } figcaption { font-weight: 600; margin-top: 0.3em; }
details { margin: 0.8em 0; }
"""


def render_html(columns: Mapping[str, np.ndarray], summary: Mapping[str, Any], *, title: str,
                config_description: Mapping[str, Any],
                max_points: int = MAX_POINTS_PER_TRACE) -> str:
    """The report as one self-contained HTML document.

    Parameters
    ----------
    columns : Mapping[str, numpy.ndarray]
        Telemetry columns of the run (full rate; decimated here).
    summary : Mapping[str, Any]
        The run's :func:`sim_core.summary.summarize` result.
    title : str
        Page title and heading.
    config_description : Mapping[str, Any]
        Name-value pairs describing the run's configuration, shown as a table.
    max_points : int, optional
        Maximum points per trace.

    Returns
    -------
    str
        The HTML text, with plotly.js inlined.
    """
    c = decimate(columns, max_points)
    label = twin_label(config_description)
    figures = build_figures(c, twin=label)
    parts = []
    for f in figures:
        div = f.figure.to_html(full_html=False, include_plotlyjs=False, div_id=f.anchor,
                               config=PLOT_CONFIG)
        parts.append(f"<figure id='{f.anchor}-figure'>{div}"
                     f"<figcaption>{html.escape(f.caption)}</figcaption></figure>")
    toc = " &middot; ".join(f"<a href='#{f.anchor}-figure'>{html.escape(f.label)}</a>"
                            for f in figures)
    esc_title = html.escape(title)
    return (
        "<!DOCTYPE html>\n<html lang='en'>\n<head>\n<meta charset='utf-8'>\n"
        f"<title>{esc_title}</title>\n<style>{_CSS}</style>\n"
        "<script>window.PlotlyConfig = {MathJaxConfig: 'local'};</script>\n"
        f"<script>{plotly.offline.get_plotlyjs()}</script>\n</head>\n<body>\n"
        f"<h1>{esc_title}</h1>\n"
        "<p>Angles are plotted in degrees (tetherlab computes in radians); dashed lines are the "
        "linearised model or the reference. Double-click a plot to autoscale it.</p>\n"
        f"<h2>Summary</h2>\n{_summary_html(summary, label)}\n"
        f"<h2>Configuration</h2>\n{_config_html(config_description)}\n"
        f"<h2>Figures</h2>\n<p>{toc}</p>\n" + "\n".join(parts) + "\n</body>\n</html>\n"
    )


def write_report(columns: Mapping[str, np.ndarray], summary: Mapping[str, Any],
                 path: str | Path, *, title: str, config_description: Mapping[str, Any]) -> None:
    """Write the self-contained HTML report of one run.

    Parameters
    ----------
    columns : Mapping[str, numpy.ndarray]
        Telemetry columns keyed by the names of :mod:`sim_core.telemetry`.
    summary : Mapping[str, Any]
        The run's :func:`sim_core.summary.summarize` result, shown as a table at the top.
    path : str or pathlib.Path
        Where to write the file.
    title : str
        Page title and heading.
    config_description : Mapping[str, Any]
        Name-value pairs describing the configuration, shown under the summary.
    """
    text = render_html(columns, summary, title=title, config_description=config_description)
    path = Path(path)
    path.write_text(text, encoding="utf-8")
    log.info("wrote report %s (%.1f MB)", path, len(text.encode("utf-8")) / 1e6)
