"""How the live charts redraw (static/charts.js), in headless Chromium against the real server.

- A chart's lines are drawn on its own canvas, between full redraws too: they go through the
  chart's newest data at plotly's own pixel mapping, and end there.
- The charts keep their axis ranges: the newest sample is inside the time axis, every plotted
  value inside its value axis, and most redraws are not full ones.
- A user's zoom survives the stream; an autoscale (double-click) hands the ranges back.
"""

from __future__ import annotations

import time
from collections.abc import Iterator
from typing import Any

import pytest
from browser_support import CHROMIUM, CHROMIUM_ARGS, TIME_AXES_JS, rest, wait_for

pytestmark = pytest.mark.browser

# The roll chart's flight trace at its last plotted point, through plotly's axis mapping: the ink
# on the chart's line canvas there (pixels with any alpha, within 1.5 px) and in a band of the plot
# a few pixels to its right (no trace reaches past its newest sample: the band starts beyond the
# last down-sampling bucket and half the widest line); and the plotted time against the x range.
LAST_POINT_JS = """() => {
  const gd = document.getElementById('chart-roll');
  const i = gd.data.findIndex((t) => t.meta === 'roll');
  const t = gd.data[i];
  let k = t.y.length - 1;
  while (k >= 0 && !Number.isFinite(t.y[k])) k--;
  const fl = gd._fullLayout, xa = fl.xaxis, ya = fl.yaxis;
  const cv = gd.querySelector('canvas.chart-lines');
  const ctx = cv.getContext('2d', {willReadFrequently: true});
  const s = cv.width / fl.width;
  const ink = (x0, y0, w, h) => {
    const d = ctx.getImageData(Math.round(x0 * s), Math.round(y0 * s), Math.max(1, Math.round(w * s)),
                               Math.max(1, Math.round(h * s))).data;
    let n = 0;
    for (let j = 3; j < d.length; j += 4) n += d[j] > 0;
    return n;
  };
  const px = xa._offset + xa.c2p(t.x[k]), py = ya._offset + ya.c2p(t.y[k]);
  const right = xa._offset + xa._length;
  const finite = Array.from(t.y).filter(Number.isFinite);
  return {at: ink(px - 1.5, py - 1.5, 3, 3),
          beyond: px + 12 < right ? ink(px + 7, ya._offset, 5, ya._length) : 0,
          x: t.x[k], ymin: Math.min(...finite), ymax: Math.max(...finite),
          xrange: xa.range.slice(), yrange: ya.range.slice()};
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
        assert p["at"] > 0, p
        assert p["beyond"] == 0, p
        assert p["xrange"][0] <= p["x"] <= p["xrange"][1]
        assert p["yrange"][0] <= p["ymin"] <= p["ymax"] <= p["yrange"][1]
        time.sleep(0.3)
    plotted = page.evaluate("window.tetherlab.plottedT()['chart-roll']")
    assert page.evaluate("window.tetherlab.latest('t_s')") - plotted < 1.0


def test_a_constant_signal_gets_a_readable_axis(page: Any) -> None:
    """The calm air's wind is 0 throughout: its axis spans a fraction of a unit about 0, not
    rounding (which plotly labels in pico-units)."""
    wind = page.evaluate("""() => {
      const gd = document.getElementById('chart-wind');
      const ys = gd.data.flatMap((t) => Array.from(t.y).filter(Number.isFinite));
      return {lo: Math.min(...ys), hi: Math.max(...ys), n: ys.length,
              range: gd._fullLayout.yaxis.range.slice()};
    }""")
    assert wind["n"] > 0 and wind["lo"] == wind["hi"] == 0.0, wind
    lo, hi = wind["range"]
    assert lo < 0.0 < hi and 0.1 <= hi - lo <= 2.0, wind


def test_most_redraws_only_move_the_lines(page: Any) -> None:
    counts = "[window.tetherlab.drawCounts()['chart-roll'], " \
             "window.tetherlab.drawCounts(true)['chart-roll']]"
    a = page.evaluate(counts)
    time.sleep(4.0)
    b = page.evaluate(counts)
    draws, full = b[0] - a[0], b[1] - a[1]
    assert draws > 8, (a, b)
    assert full < draws / 2, (a, b)


def test_a_new_flight_at_speed_starts_every_time_axis_at_zero(page: Any,
                                                              live_server: str) -> None:
    """At x10 the time axes move on in 30 s steps, staggered between charts so that they do not
    all redraw on one frame; at a flight's start none begins before t = 0."""
    base = live_server.rstrip("/")
    try:
        rest(base, "PATCH", "/api/params", {"speed": 10})
        epoch = rest(base, "POST", "/api/control", {"action": "reset"})["epoch"]
        rest(base, "POST", "/api/control", {"action": "start"})
        wait_for(lambda: page.evaluate("window.tetherlab.epoch") == epoch
                 and 3.0 < page.evaluate("window.tetherlab.latest('t_s')") < 25.0, 20,
                 "the new flight's first seconds")
        ranges = wait_for(lambda: (r := page.evaluate(TIME_AXES_JS)) and len(r) >= 15 and all(
            hi > 3.0 for _lo, hi in r.values()) and r, 10, "every chart on the new flight")
        assert all(lo == 0.0 for lo, _hi in ranges.values()), ranges
    finally:
        rest(base, "PATCH", "/api/params", {"speed": 1})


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
