"""Lessons, the timeline and replay on the dashboard, in headless Chromium against the real server.

- A fresh server (paused at t = 0 with the default lesson) shows the lesson's text, no fault and
  no banner.
- A lesson run from the page at speed x10 ends in a summary card whose claims, measured values
  and per-channel numbers are the server's summary, with a report link that loads.
- Paused, dragging the timeline draws the cursor at the chosen time in the charts (and their
  legends show the values there), sends it to the server, whose state names the frame it showed
  the 3D view; the chart windows and the exported image follow.
- A telemetry.parquet uploaded from the page is replayed: the status line says so, the charts show
  the file's values, and "Back to live" returns to the flight.
"""

from __future__ import annotations

import math
import urllib.request
from collections.abc import Iterator
from typing import Any

import numpy as np
import pytest
from browser_support import (
    ARTIFACTS,
    CHROMIUM,
    CHROMIUM_ARGS,
    TIME_AXES_JS,
    block_external,
    rest,
    wait_for,
)

pytestmark = pytest.mark.browser

LESSON = "paper"


def restore(base: str) -> None:
    """The shared server as the other modules expect it: live, paper, x1, running."""
    if rest(base, "GET", "/api/state").get("mode") == "replay":
        rest(base, "POST", "/api/replay/stop", {})
    rest(base, "PATCH", "/api/params", {"speed": 1})
    rest(base, "POST", "/api/preset", {"name": "paper", "seed": 0})
    rest(base, "POST", "/api/control", {"action": "start"})


def open_page(browser: Any, url: str) -> tuple[Any, list[str]]:
    context = browser.new_context(viewport={"width": 1440, "height": 1000})
    blocked: list[str] = []
    block_external(context, blocked)
    page = context.new_page()
    errors: list[str] = []
    page.on("pageerror", lambda e: errors.append(f"pageerror: {e}"))
    page.goto(url)
    page.wait_for_function("() => window.tetherlab && window.tetherlab.connected"
                           " && window.tetherlab.lessons && window.tetherlab.figures",
                           timeout=20000)
    errors.extend(blocked)
    return page, errors


@pytest.fixture(scope="module")
def browser(pw: Any) -> Iterator[Any]:
    b = pw.chromium.launch(executable_path=CHROMIUM, args=CHROMIUM_ARGS)
    try:
        yield b
    finally:
        b.close()


@pytest.fixture(scope="module")
def finished(live_server: str, browser: Any) -> Iterator[tuple[Any, str, list[str]]]:
    """A page on which the lesson was run from its controls at x10 until its end (paused)."""
    base = live_server.rstrip("/")
    page, errors = open_page(browser, base + "/?view3d=0")
    try:
        page.select_option("#speed", "10")
        wait_for(lambda: rest(base, "GET", "/api/state")["speed"] == 10, 5, "speed x10")
        page.select_option("#lesson-select", LESSON)
        page.click("#btn-lesson-run")
        wait_for(lambda: (page.evaluate("window.tetherlab.lessonRun") or {}).get("state")
                 == "running", 10, "the lesson to run")
        wait_for(lambda: page.evaluate("document.getElementById('lesson-bar').value") > 0.05,
                 30, "the progress bar to move")
        page.locator("#lesson-summary").wait_for(state="visible", timeout=120000)
        yield page, base, errors
    finally:
        ARTIFACTS.mkdir(exist_ok=True)
        page.screenshot(path=str(ARTIFACTS / "lessons-final.png"), full_page=True)
        page.context.close()
        restore(base)


def test_a_fresh_server_shows_the_default_lesson_without_faults(serve: Any, browser: Any) -> None:
    from sim_core import lessons

    with serve("fresh_server", {"TETHERLAB_AUTOSTART": "0"}) as base:
        page, errors = open_page(browser, base + "/?view3d=0")
        try:
            state = rest(base, "GET", "/api/state")
            assert state["running"] is False and state["t_s"] == 0
            default = lessons.get(lessons.DEFAULT)
            wait_for(lambda: page.inner_text("#lesson-name") == default.name, 5,
                     "the default lesson's text")
            text = page.inner_text("#lesson-text")
            assert all(line in text for line in default.watch), text
            assert page.locator("#lesson-claims li").count() == len(default.claims)
            assert page.input_value("#lesson-select") == default.name
            assert "ready" in page.inner_text("#lesson-progress-text")
            assert page.inner_text("#status-fault") == "none"
            assert page.locator("#health-warning").is_hidden()
            assert page.locator("#notices").is_hidden()
            assert page.locator("#error-banner").is_hidden()
            assert page.locator("#lesson-summary").is_hidden()
            assert errors == []
        finally:
            page.context.close()


def test_the_lesson_ends_in_its_summary_card(finished: tuple[Any, str, list[str]]) -> None:
    page, base, errors = finished
    current = rest(base, "GET", "/api/lessons/current")
    assert current["state"] == "done" and current["name"] == LESSON
    claims = current["summary"]["claims"]
    rows = page.evaluate("""() => [...document.querySelectorAll('#summary-claims tbody tr')]
        .map((tr) => [...tr.children].map((td) => td.textContent))""")
    assert len(rows) == len(claims) > 0
    for (text, measured, holds), claim in zip(rows, claims, strict=True):
        assert text == claim["text"]
        number = float(measured.split()[0])
        assert math.isclose(number, claim["measured"], rel_tol=5e-3, abs_tol=1e-9), (measured,
                                                                                    claim)
        assert measured.endswith(claim["unit"])
        assert holds == ("✓" if claim["holds"] else "✗")
    channels = page.evaluate("""() => Object.fromEntries([...document.querySelectorAll(
        '#summary-channels tbody tr')].map((tr) => [tr.dataset.channel,
        [...tr.querySelectorAll('td')].map((td) => td.textContent)]))""")
    assert sorted(channels) == ["alt", "pitch", "roll", "yaw"]
    summary = current["summary"]
    for ch, (rms, rms_twin, med, med_twin) in channels.items():
        assert math.isclose(float(rms.split()[0]), summary[ch]["rms_error"], rel_tol=5e-3)
        assert math.isclose(float(rms_twin.split()[0]), summary["fixed"][ch]["rms_error"],
                            rel_tol=5e-3)
        assert math.isclose(float(med.split()[0]), 100 * summary[ch]["median_M_rel_error"],
                            rel_tol=5e-3)
        assert med_twin.endswith("%")
    assert page.evaluate("document.getElementById('lesson-bar').value") == 1
    # Paused at the end, every chart's time axis fits its window (60 s, moving on in 3 s steps),
    # not the 30 s steps it took while the lesson ran at x10: the charts whose redraw waited its
    # turn get it, though no frames come.
    window_s = float(page.input_value("#chart-window"))
    ranges = wait_for(lambda: (r := page.evaluate(TIME_AXES_JS)) and all(
        hi - lo <= window_s + 2 * 3.0 for lo, hi in r.values()) and r, 10,
        "every chart to fit its window")
    assert len(ranges) >= 15
    for lo, hi in ranges.values():
        assert lo <= current["duration_s"] - window_s and current["duration_s"] <= hi, ranges
    href = page.get_attribute("#summary-report", "href")
    assert href == current["report_url"]
    with urllib.request.urlopen(base + href, timeout=60) as resp:
        assert resp.status == 200 and resp.headers["Content-Type"].startswith("text/html")
        html = resp.read().decode()
    assert "<html" in html and claims[0]["text"].split(":")[0] in html
    assert errors == []


# The roll chart at time t: the dark ink of its canvas in a column 3 px wide at t (the cursor is
# drawn there, across the plot) and in one a few pixels beside it.
CURSOR_INK_JS = """(t) => {
  const gd = document.getElementById('chart-roll');
  const fl = gd._fullLayout, xa = fl.xaxis, ya = fl.yaxis;
  const cv = gd.querySelector('canvas.chart-lines');
  const ctx = cv.getContext('2d', {willReadFrequently: true});
  const s = cv.width / fl.width;
  // The share of the plot's pixel rows with dark ink within 1.5 px of px.
  const column = (px) => {
    const w = Math.max(3, Math.round(3 * s));
    const h = Math.round(ya._length * s);
    const d = ctx.getImageData(Math.round((px - 1.5) * s), Math.round(ya._offset * s), w, h).data;
    let rows = 0;
    for (let y = 0; y < h; y++) {
      let dark = false;
      for (let x = 0; x < w; x++) {
        const k = 4 * (y * w + x);
        dark ||= d[k + 3] > 120 && d[k] < 90 && d[k + 1] < 90 && d[k + 2] < 90;
      }
      rows += dark;
    }
    return rows / h;
  };
  const px = xa._offset + xa.c2p(t);
  return {at: column(px), beside: column(px + 8), range: xa.range.slice()};
}"""


def scrub(page: Any, t: float) -> None:
    page.evaluate("""(t) => { const s = document.getElementById('timeline-slider');
        s.value = String(t); s.dispatchEvent(new Event('input', {bubbles: true}));
        s.dispatchEvent(new Event('change', {bubbles: true})); }""", t)


def test_scrubbing_the_timeline_shows_that_moment(finished: tuple[Any, str, list[str]]) -> None:
    page, base, errors = finished
    assert page.locator("#timeline").is_visible()
    timeline = rest(base, "GET", "/api/timeline")
    assert timeline["t1_s"] > 70
    # The slider spans the buffered flight, one frame a step.
    lo, hi, step = page.eval_on_selector(
        "#timeline-slider", "e => [Number(e.min), Number(e.max), Number(e.step)]")
    state = rest(base, "GET", "/api/state")
    assert (lo, step) == (timeline["t0_s"], state["sample_time_s"])
    assert hi == pytest.approx(timeline["t1_s"], abs=state["sample_time_s"])
    # The lesson's marks are ticks with their text as a tooltip.
    titles = page.evaluate("[...document.querySelectorAll('#timeline-marks .tick')]"
                           ".map((t) => t.title)")
    lesson_marks = [m for m in timeline["marks"] if m["kind"] == "lesson"]
    assert lesson_marks and any(lesson_marks[0]["text"] in t for t in titles), titles
    t = 33.3
    scrub(page, t)
    wait_for(lambda: page.evaluate("window.tetherlab.cursorT()['chart-roll']") == t, 10,
             "the roll chart to draw the cursor")
    ink = page.evaluate(CURSOR_INK_JS, t)
    assert ink["range"][0] <= t <= ink["range"][1], ink
    assert ink["at"] > 0.9 and ink["beside"] < 0.5, ink  # a line across the plot, at t only
    # The legend shows the values at the cursor: the roll there, in degrees.
    shown = page.evaluate("""() => document.querySelector(
        '#chart-roll').closest('figure').querySelector('.key[data-field="roll"] b.v')
        .textContent""")
    roll = page.evaluate(f"window.tetherlab.store.valueAt('roll', {t})")
    assert math.isclose(float(shown.split()[0]), math.degrees(roll), rel_tol=2e-3), shown
    # The server shows the buffered frame nearest t in the 3D view and names its time.
    state = wait_for(lambda: (s := rest(base, "GET", "/api/state"))["cursor_t_s"] is not None
                     and abs(s["cursor_t_s"] - t) <= s["sample_time_s"] and s, 10,
                     "the server's cursor")
    assert state["running"] is False
    # Another moment: every chart moves with it.
    scrub(page, 61.0)
    wait_for(lambda: set(page.evaluate("Object.values(window.tetherlab.cursorT())")) == {61.0},
             15, "every chart at the new cursor")
    wait_for(lambda: abs(rest(base, "GET", "/api/state")["cursor_t_s"] - 61.0) <= 0.02, 10,
             "the server's new cursor")
    # The export carries what the canvas draws: the band (a filled trace) and the cursor line.
    svg = page.evaluate("""async () => {
        const url = await window.tetherlab.exportChart('chart-M-rollpitch', 'svg');
        return decodeURIComponent(url.slice(url.indexOf(',') + 1)); }""")
    assert svg.startswith("<svg")
    assert svg.count('class="js-line"') >= 6  # M, M* and the twin's M of both channels
    assert "fill-opacity: 0.14" in svg  # the shaded band (charts.js draws it at alpha 0.14)
    assert 'class="shapelayer"' in svg and "rgb(17, 17, 17)" in svg  # the cursor
    assert errors == []


def test_the_chart_window_shows_the_whole_flight(finished: tuple[Any, str, list[str]]) -> None:
    page, _base, _errors = finished
    scrub(page, 40.0)
    page.select_option("#chart-window", "Infinity")
    wait_for(lambda: (r := page.evaluate(
        "document.getElementById('chart-alt')._fullLayout.xaxis.range"))[0] <= 0
        and r[1] >= 79, 10, "the altitude chart to span the whole flight")
    page.select_option("#chart-window", "20")
    wait_for(lambda: (r := page.evaluate(
        "document.getElementById('chart-alt')._fullLayout.xaxis.range"))
        and math.isclose(r[1] - r[0], 20, abs_tol=1e-6) and r[0] <= 40 <= r[1], 10,
        "a 20 s window around the cursor")


# What the page's store holds, for a failure's message.
STORE_DIAG_JS = """() => { const s = window.tetherlab.store;
  return {rows: s.count, first_t_s: s.firstT, last_t_s: s.lastT, whole_rows: s.whole.count,
          epoch: window.tetherlab.epoch, frame_messages: window.tetherlab.frameMessages}; }"""


def test_a_recording_is_replayed(finished: tuple[Any, str, list[str]], tmp_path: Any) -> None:
    from sim_core.recording import read_parquet

    page, base, errors = finished
    path = tmp_path / "telemetry.parquet"
    with urllib.request.urlopen(base + "/api/telemetry.parquet", timeout=60) as resp:
        path.write_bytes(resp.read())
    names, rows, _fields = read_parquet(str(path))
    assert rows.shape[0] > 1000
    try:
        page.set_input_files("#replay-file", str(path))
        page.click("#btn-replay-open")
        wait_for(lambda: page.inner_text("#status-mode") == "replay: telemetry.parquet", 20,
                 "the status line to say replay")
        assert page.locator("#btn-replay-stop").is_visible()
        epoch = rest(base, "GET", "/api/state")["epoch"]
        page.click("#btn-start")
        # The replay's own frames: until they come the page holds the finished lesson's, whose
        # newest time is past 5 s too.
        wait_for(lambda: page.evaluate("window.tetherlab.epoch") == epoch
                 and page.evaluate("window.tetherlab.latest('t_s')") > 5, 30,
                 "the replay's frames")
        # The page holds the file's rows: the roll at a replayed time is the file's roll there.
        # The time is one the page holds (the middle of its rows): a page that falls behind drops
        # frames, the first ones included.
        t_col, roll_col = rows[:, names.index("t_s")], rows[:, names.index("roll")]
        held = page.evaluate("Array.from(window.tetherlab.store.view(0, 1e9).series('t_s'))")
        assert len(held) > 100, page.evaluate(STORE_DIAG_JS)
        t = float(t_col[np.searchsorted(t_col, held[len(held) // 2])])
        shown = page.evaluate(f"window.tetherlab.store.valueAt('roll', {t})")
        assert shown == pytest.approx(float(roll_col[np.searchsorted(t_col, t)]), rel=1e-9)
        assert rest(base, "GET", "/api/state")["mode"] == "replay"
        page.click("#btn-replay-stop")
        wait_for(lambda: page.inner_text("#status-mode") == "live", 20, "live again")
        assert errors == []
    finally:
        if rest(base, "GET", "/api/state").get("mode") == "replay":
            rest(base, "POST", "/api/replay/stop", {})
