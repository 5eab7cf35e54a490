"""The figure definitions (app/figures.py) name only schema fields, and both renderers follow them.

- Every field a figure names exists in the telemetry schema, with and without the twin, and the
  axis units are the schema's (radians shown in degrees).
- The report's figures are built from a mapping that records every column they ask for: it asks
  only for schema fields.
- The live page's charts are the definitions: the same ids, groups, traces (field, colour, dash,
  axis), axis titles and log axes, with the display scale applied (checked on Fig. 17's x-y trace
  while the flight is paused).
"""

from __future__ import annotations

import math
from collections.abc import Iterator, Mapping
from typing import Any

import numpy as np
import pytest
from browser_support import CHROMIUM, CHROMIUM_ARGS, block_external, rest, wait_for

from app.figures import FIGURES, Derived, derived_columns, figures, plotly_figures, trace, values
from app.report import build_figures
from sim_core.telemetry import TWIN_PREFIX, field_names, schema

#: Schema units as the axes show them (the one conversion the definitions make).
SHOWN_AS = {"rad": ("deg", math.degrees(1.0)), "1": ("-", 1.0)}


class Recording(Mapping[str, np.ndarray]):
    """Telemetry columns (every schema field, plus any other name) that record what is read."""

    def __init__(self, twin: bool = True, n: int = 50) -> None:
        self.n = n
        self.read: set[str] = set()
        self._names = field_names(twin)

    def __getitem__(self, key: str) -> np.ndarray:
        self.read.add(key)
        if key == "t_s":
            return np.arange(self.n) * 0.02
        return np.linspace(1.0, 2.0, self.n)  # positive: a log axis may take it

    def __iter__(self) -> Iterator[str]:
        return iter(self._names)

    def __len__(self) -> int:
        return len(self._names)

    def __contains__(self, key: object) -> bool:
        return key in self._names


# --- the definitions ----------------------------------------------------------------------------
@pytest.mark.parametrize("twin", [True, False])
def test_every_figure_names_only_schema_fields(twin: bool) -> None:
    names = set(field_names(twin))
    figs = figures(twin, derived=True)
    assert [f.id for f in figs] == [f.id for f in FIGURES]  # no figure shows only the twin
    for fig in figs:
        missing = sorted(fig.all_fields - names)
        assert missing == [], f"{fig.id} names fields the schema lacks: {missing}"
        assert all(p.traces for p in fig.panels), fig.id
    if not twin:
        assert not any(t.field.startswith(TWIN_PREFIX) for f in figs for p in f.panels
                       for t in p.traces)
        assert not any(m.field.startswith(TWIN_PREFIX) for f in figs for m in f.markers)
    # Without derived traces every trace is a schema field (what a renderer reading
    # columns[field] needs), and the figures made only of derived traces are left out.
    plain = figures(twin)
    assert all(t.field in names for f in plain for p in f.panels for t in p.traces)
    assert {f.id for f in FIGURES} - {f.id for f in plain} == {
        f.id for f in FIGURES if all(t.derived for p in f.panels for t in p.traces)}


def test_derived_traces_are_their_rules() -> None:
    """The b-sum, 1 + a1 + a2 and M/M* - 1 (percent) from their columns; the sources named."""
    rng = np.random.default_rng(0)
    cols = {name: rng.uniform(0.5, 2.0, 20) for name in field_names(True)}
    by_field = {t.field: t for f in FIGURES for p in f.panels for t in p.traces}
    got = derived_columns(cols)
    np.testing.assert_allclose(got["bsum_roll"], cols["b1_roll"] + cols["b2_roll"])
    np.testing.assert_allclose(got["bsum_model_roll"], 2 * cols["b1_model_roll"])
    np.testing.assert_allclose(got["asum_alt"], 1 + cols["a1_alt"] + cols["a2_alt"])
    np.testing.assert_allclose(got["M_error_pitch"],
                               100 * (cols["M_pitch"] / cols["M_ideal_pitch"] - 1))
    np.testing.assert_allclose(got["twin_M_error_yaw"],
                               100 * (cols["twin_M_yaw"] / cols["twin_M_ideal_yaw"] - 1))
    assert by_field["bsum_roll"].sources == ("b1_roll", "b2_roll")
    assert by_field["M_error_roll"].unit == "%"
    assert by_field["bsum_roll"].unit == by_field["b1_roll"].unit
    assert set(got) == {f for f, t in by_field.items() if t.derived}
    # A plain trace's values are its column.
    np.testing.assert_array_equal(values(by_field["roll"], cols), cols["roll"])


def test_a_sum_of_different_units_is_refused() -> None:
    from app.figures import derived_trace

    with pytest.raises(ValueError, match=r"^bad: a sum needs fields of one unit"):
        derived_trace("bad", "bad", "#000000", Derived("sum", ("roll", "alt")))


def test_the_identification_figures_say_why_b1_and_b2_drift() -> None:
    ids = [f.id for f in FIGURES if f.group == "ident"]
    for ch in ("roll", "pitch", "yaw", "alt"):
        # The b-sum first, b1 and b2 apart second.
        assert ids.index(f"chart-idsum-{ch}") + 1 == ids.index(f"chart-id-{ch}")
    apart = next(f for f in FIGURES if f.id == "chart-id-roll")
    assert any("b1 - b2 is not excited when u(k-1) ≈ u(k-2)" in n.text for n in apart.notes)
    summed = next(f for f in FIGURES if f.id == "chart-idsum-roll")
    assert [t.derived.fields for t in summed.panels[0].traces] == [
        ("b1_roll", "b2_roll"), ("b1_model_roll",)]
    arx4 = [n for n in summed.notes if n.param]
    assert arx4 and arx4[0].param == "model_structure" and arx4[0].value == "arx4"
    assert "arx4" in arx4[0].text


def test_plotly_figures_draw_every_figure() -> None:
    columns = Recording(True)
    figs = plotly_figures(columns)
    assert list(figs) == [f.id for f in FIGURES]
    assert set(columns.read) <= set(field_names(True))
    bsum = figs["chart-idsum-roll"]
    assert [t.name for t in bsum.data] == ["b1 + b2", "model 2 b1 = K T²", "1 + a1 + a2",
                                           "model = 0"]
    np.testing.assert_allclose(np.asarray(bsum.data[0].y, dtype=float),
                               2 * np.linspace(1.0, 2.0, 50), rtol=1e-6)


def test_axis_units_are_the_schema_units() -> None:
    units = {f.name: f.unit for f in schema(twin=True)}
    for fig in FIGURES:
        for p in fig.panels:
            for t in p.traces:
                if t.derived and t.derived.op == "rel_error":
                    assert (t.unit, t.scale) == ("%", 1.0), (fig.id, t.field)
                    continue
                unit = units[t.sources[0]]
                assert {units[f] for f in t.sources if f != t.x_field} == {unit}, t.field
                shown, scale = SHOWN_AS.get(unit, (unit, 1.0))
                assert (t.unit, t.scale) == (shown, scale), (fig.id, t.field)
                title = p.right_title if t.right else p.y_title
                assert title.endswith(f"({shown})"), (fig.id, t.field, title)
                if t.x_field:
                    x_shown, x_scale = SHOWN_AS.get(units[t.x_field], (units[t.x_field], 1.0))
                    assert t.x_scale == x_scale and fig.x_title.endswith(f"({x_shown})")
        if not any(t.x_field for p in fig.panels for t in p.traces):
            assert fig.x_title == f"t ({units['t_s']})", fig.id


def test_a_field_the_schema_lacks_is_refused() -> None:
    with pytest.raises(ValueError, match=r"^rol: not a telemetry field of the schema$"):
        trace("rol", "roll", "#000000")
    with pytest.raises(ValueError, match=r"^pitch_rate: not a telemetry field"):
        trace("pitch", "pitch", "#000000", x_field="pitch_rate")


@pytest.mark.parametrize("twin", [True, False])
def test_report_names_only_schema_fields(twin: bool) -> None:
    columns = Recording(twin)
    figs = build_figures(columns)
    # One per definition the report can draw from the columns as they are.
    assert sorted(f.anchor for f in figs) == sorted(f.id for f in figures(twin, derived=True))
    missing = sorted(columns.read - set(field_names(twin)))
    assert missing == [], f"report.py names fields the schema lacks: {missing}"
    wanted = set().union(*(f.fields for f in figures(twin)))
    assert wanted <= columns.read, sorted(wanted - columns.read)


# --- the live page ------------------------------------------------------------------------------
CHARTS_JS = """() => Object.fromEntries([...document.querySelectorAll('.chart')].map((d) => [d.id, {
  group: d.closest('[data-chart-group]').dataset.chartGroup,
  traces: d.data.map((t) => [t.meta, t.line.color, t.line.dash, t.line.width, t.yaxis, t.name]),
  axes: Object.fromEntries(Object.keys(d.layout).filter((k) => /^[xy]axis/.test(k)).map((k) =>
    [k, [d.layout[k].title ? d.layout[k].title.text : null, d.layout[k].type || null]])),
}]))"""


@pytest.fixture(scope="module")
def page(live_server: str, pw: Any) -> Iterator[Any]:
    base = live_server.rstrip("/")
    browser = pw.chromium.launch(executable_path=CHROMIUM, args=CHROMIUM_ARGS)
    context = browser.new_context(viewport={"width": 1440, "height": 900})
    blocked: list[str] = []
    block_external(context, blocked)
    pg = context.new_page()
    try:
        pg.goto(base + "/?view3d=0")
        pg.wait_for_function("() => window.tetherlab && window.tetherlab.connected",
                             timeout=15000)
        wait_for(lambda: pg.evaluate("document.querySelectorAll('.chart').length")
                 == len(FIGURES), 15, "the charts to be built from /api/figures")
        pg.base = base
        yield pg
    finally:
        browser.close()
    assert blocked == []


def test_the_page_serves_the_definitions(live_server: str) -> None:
    served = rest(live_server.rstrip("/"), "GET", "/api/figures")
    assert [f["id"] for f in served] == [f.id for f in FIGURES]
    assert served[0]["panels"][0]["traces"][1] == {
        "field": "roll", "label": "{flight}", "colour": FIGURES[0].panels[0].traces[1].colour,
        "dash": "solid", "width_px": 1.5, "x_field": None, "right": False, "unit": "deg",
        "scale": math.degrees(1.0), "x_scale": 1.0, "derived": None}
    bsum = next(f for f in served if f["id"] == "chart-idsum-roll")["panels"][0]["traces"][0]
    assert bsum["derived"] == {"op": "sum", "fields": ["b1_roll", "b2_roll"], "weights": [],
                               "offset": 0.0}


def _expected(fig: Any, labels: dict[str, str]) -> tuple[list[list[Any]], dict[str, list[Any]]]:
    """A figure's traces (field, colour, dash, width, axis, name) and axes (title, type) as the
    page should draw them."""
    traces, axes = [], {}
    right = len(fig.panels)
    for i, p in enumerate(fig.panels):
        sfx = "" if i == 0 else str(i + 1)
        axes[f"yaxis{sfx}"] = [p.y_title, "log" if p.log else None]
        if p.right_title:
            right += 1
            axes[f"yaxis{right}"] = [p.right_title, None]
        for t in p.traces:
            name = t.label.replace("{twin}", labels["twin"]).replace("{flight}", labels["flight"])
            traces.append([t.field, t.colour, t.dash, t.width_px,
                           f"y{right}" if t.right else f"y{sfx}", name])
    axes[f"xaxis{'' if len(fig.panels) == 1 else len(fig.panels)}"] = [fig.x_title, None]
    return traces, axes


def test_the_page_charts_are_the_figures(page: Any) -> None:
    labels = page.evaluate("window.tetherlab.labels")

    def differences() -> list[Any]:
        charts = page.evaluate(CHARTS_JS)
        out: list[Any] = [] if set(charts) == {f.id for f in FIGURES} else [sorted(charts)]
        for fig in FIGURES:
            got = charts.get(fig.id)
            traces, axes = _expected(fig, labels)
            if got is None or got["group"] != fig.group or got["traces"] != traces:
                out.append((fig.id, got and got["group"], got and got["traces"], traces))
                continue
            for k, (title, kind) in axes.items():
                if got["axes"][k][0] != title or (got["axes"][k][1] == "log") != (kind == "log"):
                    out.append((fig.id, k, got["axes"][k], title, kind))
        return out

    # Charts scrolled out of view take up new trace names at their next refresh (every 2 s).
    try:
        wait_for(lambda: not differences(), 10, "the charts to match the figure definitions")
    except BaseException:
        assert differences() == []
        raise
    used = set(page.evaluate("window.tetherlab.chartFields()"))
    assert used == set().union(*(f.all_fields for f in FIGURES)) - {"t_s"}
    assert set(page.evaluate("window.tetherlab.fieldsUsed()")) <= set(field_names(True))


def test_the_page_plots_in_display_units(page: Any) -> None:
    """Paused, Fig. 17's flight trace ends at (roll, pitch) of the last frame, in degrees."""
    try:
        rest(page.base, "POST", "/api/control", {"action": "pause"})
        wait_for(lambda: page.evaluate("window.tetherlab.state.running") is False, 5, "pause")
        state = rest(page.base, "GET", "/api/state")
        # The state's time is the next step's; the last frame is one sample before it.
        t_last = state["t_s"] - state["sample_time_s"]
        wait_for(lambda: page.evaluate("window.tetherlab.plottedT()['chart-rollpitch']")
                 >= t_last - 1e-9, 10, "the paused frame to be plotted")
        got = page.evaluate("""() => {
            const t = document.getElementById('chart-rollpitch').data.find((d) => d.meta === 'pitch');
            return [t.x[t.x.length - 1], t.y[t.y.length - 1],
                    window.tetherlab.latest('roll'), window.tetherlab.latest('pitch')];
        }""")
        assert got[0] == pytest.approx(math.degrees(got[2]), rel=1e-12)
        assert got[1] == pytest.approx(math.degrees(got[3]), rel=1e-12)
        assert abs(got[2]) + abs(got[3]) > 1e-3  # not a comparison of zeros
    finally:
        rest(page.base, "POST", "/api/control", {"action": "start"})
