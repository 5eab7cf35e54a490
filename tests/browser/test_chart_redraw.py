"""How the live charts redraw (static/charts.js), in headless Chromium against the real server.

- Between full redraws a chart's lines are set directly: the drawn SVG path of a trace goes
  through the chart's data at plotly's own pixel mapping, and the data are the newest.
- The charts keep their axis ranges: the newest sample is inside the time axis, every plotted
  value inside its value axis, and most redraws are not full ones.
- A user's zoom survives the stream; an autoscale (double-click) hands the ranges back.
"""

from __future__ import annotations

import time
from collections.abc import Iterator
from typing import Any

import pytest
from browser_support import CHROMIUM, CHROMIUM_ARGS, wait_for

pytestmark = pytest.mark.browser

# The last drawn point of the roll chart's flight trace, in pixels, from the SVG path and from the
# data through plotly's axis mapping; and the plotted time against the x range.
LAST_POINT_JS = """() => {
  const gd = document.getElementById('chart-roll');
  const i = gd.data.findIndex((t) => t.meta === 'roll');
  const g = [...gd.querySelectorAll('g.trace.scatter')].find((e) => e.__data__[0].trace.index === i);
  const d = g.querySelector('path.js-line').getAttribute('d');
  const pts = d.split(/[ML]/).filter(Boolean).map((p) => p.split(',').map(Number));
  const t = gd.data[i];
  let k = t.y.length - 1;
  while (k >= 0 && !Number.isFinite(t.y[k])) k--;
  const xa = gd._fullLayout.xaxis, ya = gd._fullLayout.yaxis;
  const finite = Array.from(t.y).filter(Number.isFinite);
  return {path: pts[pts.length - 1], data: [xa.c2p(t.x[k]), ya.c2p(t.y[k])], x: t.x[k],
          ymin: Math.min(...finite), ymax: Math.max(...finite), xrange: xa.range.slice(),
          yrange: ya.range.slice()};
}"""


@pytest.fixture(scope="module")
def page(live_server: str, pw: Any) -> Iterator[Any]:
    browser = pw.chromium.launch(executable_path=CHROMIUM, args=CHROMIUM_ARGS)
    pg = browser.new_context(viewport={"width": 1440, "height": 900}).new_page()
    try:
        pg.goto(live_server.rstrip("/") + "/?view3d=0")
        pg.wait_for_function("() => window.tetherlab && window.tetherlab.connected",
                             timeout=15000)
        wait_for(lambda: pg.evaluate("(window.tetherlab.drawCounts || (() => ({})))()"
                                     "['chart-roll'] > 20"), 20, "the roll chart to redraw")
        yield pg
    finally:
        browser.close()


def test_lines_are_drawn_through_the_newest_data(page: Any) -> None:
    for _ in range(5):  # at several moments, full redraws or not
        p = page.evaluate(LAST_POINT_JS)
        assert p["path"] == pytest.approx(p["data"], abs=0.01)
        assert p["xrange"][0] <= p["x"] <= p["xrange"][1]
        assert p["yrange"][0] <= p["ymin"] <= p["ymax"] <= p["yrange"][1]
        time.sleep(0.3)
    plotted = page.evaluate("window.tetherlab.plottedT()['chart-roll']")
    assert page.evaluate("window.tetherlab.latest('t_s')") - plotted < 1.0


def test_most_redraws_only_move_the_lines(page: Any) -> None:
    counts = "[window.tetherlab.drawCounts()['chart-roll'], " \
             "window.tetherlab.drawCounts(true)['chart-roll']]"
    a = page.evaluate(counts)
    time.sleep(4.0)
    b = page.evaluate(counts)
    draws, full = b[0] - a[0], b[1] - a[1]
    assert draws > 8, (a, b)
    assert full < draws / 2, (a, b)


def test_a_zoom_survives_the_stream_until_autoscale(page: Any) -> None:
    box = page.locator("#chart-roll .nsewdrag").first.bounding_box()
    before = page.evaluate(LAST_POINT_JS)["xrange"]
    # A user's drag across the middle of the plot: a zoom box on the time axis only.
    y = box["y"] + box["height"] / 2
    page.mouse.move(box["x"] + 0.3 * box["width"], y)
    page.mouse.down()
    page.mouse.move(box["x"] + 0.5 * box["width"], y + 2, steps=5)
    page.mouse.move(box["x"] + 0.6 * box["width"], y + 2, steps=5)
    page.mouse.up()
    zoom = wait_for(lambda: (r := page.evaluate(LAST_POINT_JS)["xrange"]) != before and r, 5,
                    "the zoom")
    span = before[1] - before[0]
    assert 0 < zoom[1] - zoom[0] < 0.6 * span  # a third of the width (the axis may have stepped)
    draws = page.evaluate("window.tetherlab.drawCounts()['chart-roll']")
    wait_for(lambda: page.evaluate("window.tetherlab.drawCounts()['chart-roll']") > draws + 10,
             10, "redraws after the zoom")
    time.sleep(3.5)  # past the time axis's next step (3 s of wall-clock time)
    assert page.evaluate(LAST_POINT_JS)["xrange"] == pytest.approx(zoom)
    # A double-click autoscales: the chart's own ranges return and follow the newest sample.
    def following() -> bool:
        p = page.evaluate(LAST_POINT_JS)
        return (p["xrange"][0] <= p["x"] <= p["xrange"][1]
                and p["xrange"][1] - p["xrange"][0] > 2 * (zoom[1] - zoom[0]))

    page.mouse.dblclick(box["x"] + 0.5 * box["width"], y)
    deadline = time.monotonic() + 10
    while not following() and time.monotonic() < deadline:
        time.sleep(0.1)
    if not following():
        # On a loaded machine the browser may see two slow single clicks (plotly's double-click
        # window is 300 ms): the user would double-click again.
        page.mouse.dblclick(box["x"] + 0.5 * box["width"], y)
    wait_for(following, 15, "the time axis to follow the stream again")
