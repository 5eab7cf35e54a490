"""The offline HTML report of a sweep: robustness maps, the fixed-gain failure boundary, the spread.

One self-contained file, like :mod:`app.report`: plotly.js from the installed plotly package is
inlined once in the head, and every figure is a plain plotly.js figure (data and layout as JSON)
drawn by ``Plotly.newPlot``. It opens without a network connection and loads nothing.

For every pair of grid axes (or the one axis, or none) a row of four heatmaps shows the median
over seeds of the adaptive RMS error, of the fixed-gain RMS error, of their ratio flight by flight
(fixed / adaptive, on identical disturbances: above 1 adaptation pays), and the fraction of seeds
in which the fixed gain diverged. The ratio is drawn on the dashboard's scale: log10 of the ratio,
symmetric about 1, in :data:`sim_core.sweep.RATIO_COLOURS`, ticks labelled as ratios. Cells where
the fixed gain diverges in more than half the seeds, the failure boundary, are marked with a cross
on all four, and cells whose flights cannot climb to the altitude target with an open triangle
(the dashboard hatches them). Axes are titled with the parameter's label and unit. A menu switches
the channel. A last figure shows the spread over seeds of every combination (min, quartiles, max).
"""

from __future__ import annotations

import html
import itertools
import json
import logging
import math
import warnings
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

import numpy as np
import plotly.offline

from sim_core.params import CHANNELS
from sim_core.sweep import (
    SweepSpec,
    metric_cube,
    nanpercentile,
    ratio_scale,
    robustness_map,
)

log = logging.getLogger(__name__)

#: Pairs of axes drawn at most (one row of maps each).
MAX_PAIRS: int = 10
#: Combinations shown at most in the spread figure.
MAX_SPREAD_COMBINATIONS: int = 200
PLOT_CONFIG: dict[str, Any] = {"displaylogo": False, "responsive": True}
MAPS: tuple[tuple[str, str], ...] = (
    ("adaptive_rms", "adaptive RMS error"),
    ("fixed_rms", "fixed-gain RMS error"),
    ("ratio", "fixed / adaptive RMS"),
    ("fixed_diverged_fraction", "fixed gain diverged (fraction of seeds)"),
)

_CSS = """
body { font-family: system-ui, sans-serif; margin: 1.5rem auto; max-width: 1400px; color: #222; }
h1 { font-size: 1.3rem; } h2 { font-size: 1.1rem; margin-top: 2rem; }
table { border-collapse: collapse; font-size: 0.85rem; }
td, th { border: 1px solid #ccc; padding: 2px 8px; text-align: left; }
figure { margin: 1rem 0; } figcaption { font-size: 0.85rem; color: #555; }
"""


def _clean(value: Any) -> Any:
    """NaN and infinities as ``null`` (JSON has neither), recursively."""
    if isinstance(value, float):
        return value if math.isfinite(value) else None
    if isinstance(value, dict):
        return {k: _clean(v) for k, v in value.items()}
    if isinstance(value, list | tuple):
        return [_clean(v) for v in value]
    if isinstance(value, np.generic):
        return _clean(value.item())
    return value


def _labels(values: Sequence[Any]) -> list[str]:
    return [f"{v:g}" if isinstance(v, float) else str(v) for v in values]


def _unit_of(channel: str) -> str:
    return "m" if channel == "alt" else "rad"


def log_ratio(ratio: Any) -> list[list[float | None]]:
    """The ratio map as the report's heatmap draws it: log10 of each cell, clipped to the scale's
    decades (a ratio beyond them takes the end colour, as on the dashboard); None where missing."""
    decades = ratio_scale()["decades"]
    out = []
    for row in ratio:
        out.append([None if v is None or not (v > 0 and math.isfinite(v))
                    else min(max(math.log10(v), -decades), decades) for v in row])
    return out


def _map_figure(table: Mapping[str, np.ndarray], spec: SweepSpec, x: str | None,
                y: str | None) -> dict[str, Any]:
    """Four heatmaps side by side over (x, y), with a channel menu, the failure crosses and the
    climb flags."""
    maps = {ch: robustness_map(table, spec, x, y, ch) for ch in CHANNELS}
    for m in maps.values():
        m["ratio_log"] = log_ratio(m["ratio"])
    first = maps[CHANNELS[0]]
    xs = _labels(first["x"]["values"]) if first["x"] else ["all"]
    ys = _labels(first["y"]["values"]) if first["y"] else ["all"]
    x_title = first["x"]["title"] if first["x"] else ""
    y_title = first["y"]["title"] if first["y"] else ""
    fails = np.asarray(first["fixed_fails"], dtype=bool)
    fy, fx = np.nonzero(fails)
    cy, cx = np.nonzero(np.asarray(first["cannot_climb"], dtype=bool))
    scale = ratio_scale()
    gap = 0.06
    width = (1.0 - gap * (len(MAPS) - 1)) / len(MAPS)
    data: list[dict[str, Any]] = []
    layout: dict[str, Any] = {
        "height": 380, "margin": {"t": 60, "b": 60, "l": 70, "r": 20}, "template": None,
        "annotations": [], "showlegend": False,
    }
    for k, (key, title) in enumerate(MAPS):
        suffix = "" if k == 0 else str(k + 1)
        lo = k * (width + gap)
        layout[f"xaxis{suffix}"] = {"domain": [lo, lo + width], "type": "category",
                                    "title": {"text": x_title}, "anchor": f"y{suffix}"}
        layout[f"yaxis{suffix}"] = {"type": "category", "anchor": f"x{suffix}",
                                    "title": {"text": y_title if k == 0 else ""}}
        layout["annotations"].append({
            "text": title, "x": lo + width / 2, "y": 1.08, "xref": "paper", "yref": "paper",
            "showarrow": False, "font": {"size": 12}})
        heat: dict[str, Any] = {
            "type": "heatmap", "x": xs, "y": ys, "z": first[key], "xaxis": f"x{suffix}",
            "yaxis": f"y{suffix}", "name": title,
            "colorbar": {"x": lo + width + 0.005, "len": 0.9, "thickness": 8},
            "hovertemplate": f"{x_title} %{{x}}<br>{y_title} %{{y}}<br>{title}: %{{z:.4g}}"
                             "<extra></extra>",
        }
        if key == "ratio":
            # log10(ratio) on the dashboard's symmetric scale, ticks labelled as ratios; the
            # hover shows the ratio itself.
            heat.update(z=first["ratio_log"], customdata=first["ratio"],
                        colorscale=scale["colorscale"], zmin=-scale["decades"],
                        zmax=scale["decades"],
                        hovertemplate=f"{x_title} %{{x}}<br>{y_title} %{{y}}<br>{title}: "
                                      "%{customdata:.3g}<extra></extra>")
            heat["colorbar"].update(
                tickvals=[math.log10(t) for t in scale["ticks"]], ticktext=scale["labels"])
        elif key == "fixed_diverged_fraction":
            heat.update(colorscale="Reds", zmin=0.0, zmax=1.0)
        else:
            heat.update(colorscale="Viridis")
        data.append(heat)
    for k in range(len(MAPS)):
        suffix = "" if k == 0 else str(k + 1)
        data.append({
            "type": "scatter", "mode": "markers", "x": [xs[i] for i in fx],
            "y": [ys[j] for j in fy], "xaxis": f"x{suffix}", "yaxis": f"y{suffix}",
            "marker": {"symbol": "x", "size": 12, "color": "black"},
            "name": "fixed gain fails", "hoverinfo": "skip"})
        data.append({
            "type": "scatter", "mode": "markers", "x": [xs[i] for i in cx],
            "y": [ys[j] for j in cy], "xaxis": f"x{suffix}", "yaxis": f"y{suffix}",
            "marker": {"symbol": "triangle-down-open", "size": 14, "color": "#444",
                       "line": {"width": 2}},
            "name": f"cannot climb to the {first['alt_target_m']:g} m target",
            "hoverinfo": "skip"})
    # The channel menu: restyle the three per-channel maps; the divergence map is per flight.
    buttons = []
    for ch in CHANNELS:
        z = [maps[ch]["ratio_log" if key == "ratio" else key] for key, _ in MAPS[:3]]
        buttons.append({"label": f"{ch} [{_unit_of(ch)}]", "method": "restyle",
                        "args": [{"z": z, "customdata": [maps[ch]["ratio"]] * 3}, [0, 1, 2]]})
    layout["updatemenus"] = [{"buttons": buttons, "x": 0.0, "y": 1.25, "xanchor": "left",
                              "yanchor": "top", "direction": "down"}]
    return {"data": data, "layout": layout}


def _spread_figure(table: Mapping[str, np.ndarray], spec: SweepSpec) -> dict[str, Any]:
    """Min, quartiles and max over seeds of every combination's RMS error, per control."""
    n = min(spec.n_combinations, MAX_SPREAD_COMBINATIONS)
    labels = [", ".join(f"{k}={v}" for k, v in zip(spec.grid_names, _labels(
        [spec.combination(i)[name] for name in spec.grid_names]), strict=True)) or "all"
              for i in range(n)]
    data: list[dict[str, Any]] = []
    buttons = []
    traces_per_channel = 2
    for c, ch in enumerate(CHANNELS):
        for control, colour in (("adaptive", "#1f5fbf"), ("fixed", "#f2a541")):
            cube = metric_cube(table, spec, f"rms_error_{ch}", control).reshape(-1, spec.seeds)
            cube = cube[:n]
            with np.errstate(all="ignore"), warnings.catch_warnings():
                warnings.simplefilter("ignore", RuntimeWarning)  # all-NaN: every flight diverged
                q = {name: nanpercentile(cube, p, axis=1)
                     for name, p in (("min", 0), ("q25", 25), ("med", 50), ("q75", 75),
                                     ("max", 100))}
            data.append({
                "type": "box", "name": control, "x": labels, "q1": q["q25"].tolist(),
                "median": q["med"].tolist(), "q3": q["q75"].tolist(),
                "lowerfence": q["min"].tolist(), "upperfence": q["max"].tolist(),
                "marker": {"color": colour}, "visible": c == 0, "offsetgroup": control})
        visible = [i // traces_per_channel == c for i in range(len(CHANNELS) * traces_per_channel)]
        buttons.append({"label": f"{ch} [{_unit_of(ch)}]", "method": "restyle",
                        "args": [{"visible": visible}]})
    layout = {
        "height": 460, "boxmode": "group", "margin": {"t": 60, "b": 170, "l": 70, "r": 20},
        "yaxis": {"title": {"text": "RMS error over seeds (min, quartiles, max)"}},
        "xaxis": {"type": "category", "tickangle": -30},
        "updatemenus": [{"buttons": buttons, "x": 0.0, "y": 1.2, "xanchor": "left",
                         "yanchor": "top"}],
    }
    return {"data": data, "layout": layout}


def _traces_figure(traces: np.ndarray, spec: SweepSpec) -> dict[str, Any]:
    """The kept flights' tracking errors against time, adaptive and fixed, channel by channel."""
    from sim_core.batch import TRACE_SIGNALS

    index = {name: i + 1 for i, name in enumerate(TRACE_SIGNALS)}  # row 0 is t_s
    data: list[dict[str, Any]] = []
    for ch in CHANNELS:
        for m, flight in enumerate(traces):
            combo, seed = spec.member(m)
            label = ", ".join(f"{k}={v}" for k, v in zip(
                spec.grid_names, _labels(list(spec.combination(combo).values())), strict=True))
            for c, (control, dash) in enumerate((("adaptive", "solid"), ("fixed", "dot"))):
                t, y, ref = flight[c, 0], flight[c, index[ch]], flight[c, index[f"{ch}_ref"]]
                data.append({"type": "scatter", "mode": "lines", "x": t.tolist(),
                             "y": (y - ref).tolist(), "line": {"dash": dash},
                             "name": f"{control}: {label or 'flight'}, seed {seed}",
                             "visible": ch == CHANNELS[0]})
    per_channel = len(data) // len(CHANNELS)
    buttons = [{"label": f"{ch} [{_unit_of(ch)}]", "method": "restyle",
                "args": [{"visible": [i // per_channel == k for i in range(len(data))]}]}
               for k, ch in enumerate(CHANNELS)]
    layout = {"height": 420, "margin": {"t": 60, "b": 50, "l": 70, "r": 20},
              "xaxis": {"title": {"text": "t [s]"}},
              "yaxis": {"title": {"text": "tracking error (channel - reference)"}},
              "updatemenus": [{"buttons": buttons, "x": 0.0, "y": 1.2, "xanchor": "left",
                               "yanchor": "top"}]}
    return {"data": data, "layout": layout}


def _spec_html(spec: SweepSpec) -> str:
    rows = [("scenario", spec.scenario), ("duration", f"{spec.duration_s:g} s"),
            ("seeds", f"0..{spec.seeds - 1}"), ("flights", f"{spec.n_flights} "
                                                "(each adaptive and fixed gain)")]
    rows += [(f"grid {name}", ", ".join(_labels(values))) for name, values in spec.grids]
    rows += [(f"set {name}", str(value)) for name, value in spec.sets]
    body = "".join(f"<tr><th>{html.escape(k)}</th><td>{html.escape(str(v))}</td></tr>"
                   for k, v in rows)
    return f"<table>{body}</table>"


def render_sweep_html(table: Mapping[str, np.ndarray], spec: SweepSpec, *,
                      title: str, traces: np.ndarray | None = None) -> str:
    """The sweep report as one self-contained HTML document.

    Parameters
    ----------
    table : mapping
        The results (:meth:`sim_core.sweep.Results.table`), rows in member order.
    spec : SweepSpec
        The sweep.
    title : str
        Page title and heading.
    traces : numpy.ndarray, optional
        Kept flights (:meth:`sim_core.sweep.Results.kept_traces`), drawn last.
    """
    names = list(spec.grid_names)
    pairs: list[tuple[str | None, str | None]]
    if len(names) >= 2:
        pairs = list(itertools.combinations(names, 2))[:MAX_PAIRS]
    else:
        pairs = [(names[0] if names else None, None)]
    figures = [(f"map-{i}", f"Robustness map over {x or 'all flights'}"
                f"{' and ' + y if y else ''}: medians over "
                f"{spec.seeds} seed(s){' and the other axes' if len(names) > 2 else ''}. "
                "Crosses: the fixed gain diverges in more than half of them. Open triangles: "
                "the rotors cannot carry the tether up to the altitude target.",
                _map_figure(table, spec, x, y)) for i, (x, y) in enumerate(pairs)]
    figures.append(("spread", "Spread over seeds of every combination's RMS error "
                    "(box: quartiles; whiskers: min and max).", _spread_figure(table, spec)))
    if traces is not None and len(traces):
        figures.append(("traces", f"The first {len(traces)} flight(s) kept (--keep-traces): "
                        "tracking error, adaptive (solid) and fixed gain (dotted).",
                        _traces_figure(traces, spec)))
    parts = []
    for anchor, caption, fig in figures:
        payload = json.dumps(_clean(fig), allow_nan=False)
        parts.append(
            f"<figure><div id='{anchor}'></div><figcaption>{html.escape(caption)}</figcaption>"
            f"</figure>\n<script>Plotly.newPlot('{anchor}', ...(function () {{ const f = "
            f"{payload}; return [f.data, f.layout, {json.dumps(PLOT_CONFIG)}]; }})());"
            "</script>")
    esc = html.escape(title)
    return (
        "<!DOCTYPE html>\n<html lang='en'>\n<head>\n<meta charset='utf-8'>\n"
        f"<title>{esc}</title>\n<style>{_CSS}</style>\n"
        "<script>window.PlotlyConfig = {MathJaxConfig: 'local'};</script>\n"
        f"<script>{plotly.offline.get_plotlyjs()}</script>\n</head>\n<body>\n"
        f"<h1>{esc}</h1>\n<p>RMS errors are of the tracking error after the start-up transient, "
        "in radians (roll, pitch, yaw) or metres (altitude). Ratio above 1: the adaptive gain "
        "does better than the fixed gain on the same disturbances.</p>\n"
        f"<h2>Sweep</h2>\n{_spec_html(spec)}\n<h2>Maps</h2>\n" + "\n".join(parts)
        + "\n</body>\n</html>\n")


def write_sweep_report(table: Mapping[str, np.ndarray], spec: SweepSpec, path: str | Path, *,
                       title: str, traces: np.ndarray | None = None) -> None:
    """Write :func:`render_sweep_html` to ``path``."""
    text = render_sweep_html(table, spec, title=title, traces=traces)
    Path(path).write_text(text, encoding="utf-8")
    log.info("wrote sweep report %s (%.1f MB)", path, len(text.encode("utf-8")) / 1e6)
