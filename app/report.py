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
from collections import ChainMap
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import plotly.graph_objects as go
import plotly.offline
from plotly.subplots import make_subplots

from sim_core.params import CHANNELS

from . import figures as figure_defs

log = logging.getLogger(__name__)

#: Upper bound on the points drawn per trace; 80 s at 50 Hz is exactly 4000.
MAX_POINTS_PER_TRACE: int = 4000
ANGLE_CHANNELS: frozenset[str] = frozenset({"roll", "pitch", "yaw"})
FIGURE_HEIGHT_PX: int = 380
TEMPLATE = "plotly_white"
PLOT_CONFIG: dict[str, Any] = {"displaylogo": False, "responsive": True}
FIXED_LABEL = "fixed gain"
"""What the twin flies when nothing says otherwise (the schema's default twin label)."""


@dataclass(frozen=True)
class Figure:
    """One captioned figure of the report."""

    anchor: str
    caption: str
    figure: go.Figure
    label: str
    """Short name for the table of contents: "Fig. 13", "Figs. 3-4", or the figure's title."""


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


_DASH = {"solid": None, "dash": "dash", "dot": "dot"}


def _line(x: np.ndarray, y: np.ndarray, name: str, colour: str, *, dash: str = "solid",
          width: float = 1.5) -> go.Scatter:
    return go.Scatter(**_x_kwargs(x), y=y, name=name, mode="lines",
                      line={"color": colour, "dash": _DASH[dash], "width": width})


def twin_label(params: Mapping[str, Any]) -> str:
    """What the twin flies, from the flat parameters: "fixed gain" or "adaptive, kalman, arx4"
    (the words of the schema's meaning strings, :meth:`sim_core.Simulation.twin_label`)."""
    if params.get("twin_control", "fixed") != "adaptive":
        return FIXED_LABEL
    what = [str(params[k]) for k in ("twin_estimator", "twin_model_structure") if params.get(k)]
    return ", ".join(["adaptive", *what])


def flight_label(params: Mapping[str, Any]) -> str:
    """What the flight flies, as the live page says it: "adaptive (kalman, arx4)" or "fixed
    gain"."""
    if params.get("adaptive") is False:
        return FIXED_LABEL
    what = [str(params[k]) for k in ("estimator", "model_structure") if params.get(k)]
    return f"adaptive ({', '.join(what)})" if what else "adaptive"


def _fill(label: str, labels: Mapping[str, str]) -> str:
    """A trace label with its ``{twin}`` and ``{flight}`` filled in."""
    return label.replace("{twin}", labels["twin"]).replace("{flight}", labels["flight"])


def _health_shares(c: Mapping[str, np.ndarray]) -> str:
    """Per channel, the share of frames in which the safety band (not the estimate) set M and in
    which the identification was frozen (saturation, ground contact)."""
    parts = []
    for ch in CHANNELS:
        band = float(np.nanmean(np.asarray(c[f"band_hit_{ch}"], dtype=float) > 0.5))
        frozen = float(np.nanmean(np.asarray(c[f"frozen_{ch}"], dtype=float) > 0.5))
        parts.append(f"{ch} {100 * band:.0f} % / {100 * frozen:.0f} %")
    return " Frames with M held by the safety band / identification frozen: " + ", ".join(parts) + "."


#: What the report adds to a definition's caption, computed from the run.
CAPTION_EXTRAS = {"chart-health": _health_shares}


def draw_figure(fig: figure_defs.Figure, c: Mapping[str, np.ndarray], labels: Mapping[str, str],
                params: Mapping[str, Any]) -> Figure:
    """One definition of :mod:`app.figures` drawn from telemetry columns.

    Parameters
    ----------
    fig : app.figures.Figure
        What to draw: panels, traces, model lines, axis titles and units.
    c : Mapping[str, numpy.ndarray]
        Telemetry columns (schema units; scaled here to the definition's display units).
    labels : Mapping[str, str]
        ``twin`` and ``flight``: what fills the traces' ``{twin}`` and ``{flight}``.
    params : Mapping[str, Any]
        The run's flat parameters, for limit lines (may be empty: no limit line).

    Returns
    -------
    Figure
        The plotly figure with its anchor, caption and table-of-contents label.
    """
    t = np.asarray(c["t_s"], dtype=float)
    ends = t[[0, -1]] if t.size else t
    n = len(fig.panels)
    out = make_subplots(rows=n, cols=1, shared_xaxes=True, vertical_spacing=0.08,
                        specs=[[{"secondary_y": p.right_title is not None}] for p in fig.panels])
    for row, p in enumerate(fig.panels, start=1):
        shown: list[np.ndarray] = []
        for tr in p.traces:
            y = np.asarray(c[tr.field], dtype=float) * tr.scale
            x = np.asarray(c[tr.x_field], dtype=float) * tr.x_scale if tr.x_field else t
            out.add_trace(_line(x, y, _fill(tr.label, labels), tr.colour, dash=tr.dash,
                                width=tr.width_px), row=row, col=1,
                          secondary_y=tr.right if p.right_title else None)
            if not tr.right:
                shown.append(y)
        for ml in p.model_lines:
            out.add_trace(_line(ends, np.full(ends.shape, ml.value), ml.label, ml.colour,
                                dash="dash", width=1.2), row=row, col=1)
        if fig.limit is not None and row == 1 and isinstance(params.get(fig.limit.param),
                                                             (int, float)):
            value = float(params[fig.limit.param])
            out.add_trace(_line(ends, np.full(ends.shape, value), f"{fig.limit.label} {value:g}",
                                fig.limit.colour, dash="dash"), row=row, col=1)
        yaxis: dict[str, Any] = {"title_text": p.y_title}
        if p.log:
            yaxis.update(type="log", exponentformat="power")
        elif p.exponent:
            yaxis.update(exponentformat="e")
        if p.settled:
            yaxis["range"] = _robust_range(shown, t, include=[m.value for m in p.model_lines])
        out.update_yaxes(row=row, col=1, **({"secondary_y": False} if p.right_title else {}),
                         **yaxis)
        if p.right_title:
            out.update_yaxes(title_text=p.right_title, showgrid=False, row=row, col=1,
                             secondary_y=True)
    height = FIGURE_HEIGHT_PX if n == 1 else n * FIGURE_HEIGHT_PX - 60
    if any(tr.x_field for p in fig.panels for tr in p.traces):
        height += 120  # an x-y figure: nearer square
    out.update_layout(template=TEMPLATE, height=height,
                      margin={"l": 70, "r": 20, "t": 30, "b": 50},
                      legend={"orientation": "h", "y": 1.12, "x": 0})
    out.update_xaxes(title_text=fig.x_title, row=n, col=1)
    extra = CAPTION_EXTRAS.get(fig.id)
    caption = fig.caption + (extra(c) if extra else "")
    return Figure(fig.id, caption, out, fig.paper or fig.title.split(":")[0])


def build_figures(columns: Mapping[str, np.ndarray], *, twin: str = FIXED_LABEL,
                  params: Mapping[str, Any] | None = None) -> list[Figure]:
    """All figures of the report, in order, from (already decimated) telemetry columns.

    Parameters
    ----------
    columns : Mapping[str, numpy.ndarray]
        Telemetry columns; the twin is drawn when its ``twin_`` columns are present.
    twin : str, optional
        What the twin flies, for its legends (see :func:`twin_label`).
    params : Mapping[str, Any], optional
        The run's flat parameters: what the flight flies (legends) and limit lines.

    Returns
    -------
    list of Figure
        The figures of :data:`app.figures.FIGURES` (Figs. 3-17 of the paper, the estimator's
        health, the vehicle), in the report's order: the paper's figures by number first.
    """
    params = params or {}
    has_twin = all(f in columns for d in figure_defs.FIGURES for f in d.fields)
    labels = {"twin": f"twin ({twin})", "flight": flight_label(params)}
    # A view, not a copy: the figures read only the columns they draw.
    columns = ChainMap(figure_defs.derived_columns(columns), columns)
    defs = sorted(figure_defs.figures(has_twin, derived=True), key=_report_order)
    return [draw_figure(d, columns, labels, params) for d in defs]


def _report_order(fig: figure_defs.Figure) -> float:
    """The paper's figures by number (Figs. 3-4 before Fig. 11), the others after, as defined."""
    digits = "".join(ch if ch.isdigit() else " " for ch in fig.paper).split()
    return float(digits[0]) if fig.paper.startswith("Fig") else math.inf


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
        cells = [figure_defs.CHANNEL_TITLES[ch], f"{_fmt(_scaled(s['rms_error'], scale))} {unit}"]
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


def _claims_html(claims: Sequence[Mapping[str, Any]]) -> str:
    """A lesson's claims checked on the flight (:func:`sim_core.lessons.evaluate`) as a table."""
    rows = []
    for c in claims:
        unit = html.escape(str(c.get("unit", "")))
        holds = "holds" if c.get("holds") else "does not hold"
        rows.append(f"<tr><td>{html.escape(str(c.get('text', '')))}</td>"
                    f"<td>{_fmt(c.get('measured'))} {unit}</td>"
                    f"<td>{html.escape(str(c.get('op', '')))} {_fmt(c.get('value'))} {unit}</td>"
                    f"<td class='{'holds' if c.get('holds') else 'fails'}'>{holds}</td></tr>")
    return ("<table class='claims'><thead><tr><th>claim</th><th>measured</th><th>threshold</th>"
            "<th>on this flight</th></tr></thead><tbody>" + "".join(rows) + "</tbody></table>")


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
td.holds { color: #1a7f37; } td.fails { color: #b42318; font-weight: 600; }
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
        The run's :func:`sim_core.summary.summarize` result (with a lesson's ``"claims"``, from
        :func:`sim_core.summary.summarize_lesson`, shown as a table of their own).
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
    figures = build_figures(c, twin=label, params=config_description)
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
        + (f"<h2>Claims</h2>\n{_claims_html(summary['claims'])}\n" if summary.get("claims")
           else "") +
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
