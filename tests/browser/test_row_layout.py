"""Rows-only frames in the browser: socket.js names each row with its own layout's names, and the
page's store ends up with the values the CSV has.

A ``frames`` message carries no field names (``tests/app/test_live_server.py`` checks the wire);
here the page's side: :class:`RowLayout` of ``static/socket.js`` never reads a row with another
layout's names, and the live page, paused, shows for every schema field the value of the last CSV
row.
"""

from __future__ import annotations

import csv
import io
import json
import math
import urllib.request
from collections.abc import Callable, Iterator
from typing import Any

import pytest
from browser_support import CHROMIUM, CHROMIUM_ARGS, wait_for


def _post(base: str, path: str, body: dict[str, Any]) -> None:
    req = urllib.request.Request(base + path, data=json.dumps(body).encode(), method="POST",
                                 headers={"Content-Type": "application/json"})
    with urllib.request.urlopen(req, timeout=10):
        pass


def _get(base: str, path: str) -> Any:
    with urllib.request.urlopen(base + path, timeout=10) as resp:
        return json.loads(resp.read())


@pytest.fixture(scope="module")
def page(live_server: str, pw: Any) -> Iterator[Any]:
    browser = pw.chromium.launch(executable_path=CHROMIUM, args=CHROMIUM_ARGS)
    try:
        p = browser.new_page()
        p.goto(live_server + "/?view3d=0")
        p.wait_for_function("() => window.tetherlab && window.tetherlab.connected",
                            timeout=15000)
        yield p
    finally:
        browser.close()


# Each case: the messages fed to one RowLayout in order; the result is, per frames message, the
# names it was given (null: dropped).
LAYOUT_CASES = """async () => {
  const { RowLayout } = await import("/static/socket.js");
  const schema = (names) => names.map((name) => ({ name, unit: "", meaning: "" }));
  const run = (msgs) => {
    const layout = new RowLayout();
    const out = [];
    for (const m of msgs) {
      if (m.type === "frames") out.push(layout.fieldsOf(m));
      else layout.learn(m);
    }
    return { out, unmatched: layout.unmatched };
  };
  return {
    before_hello: run([{ type: "frames", schema_id: 0, rows: [[1, 2]] }]),
    change: run([
      { type: "hello", schema: schema(["t_s", "x_m", "twin_x_m"]), schema_id: 0 },
      { type: "frames", schema_id: 0, rows: [[0, 1, 2]] },
      { type: "frames", schema_id: 1, rows: [[0.02, 1]] },  // its schema was not heard
      { type: "schema", schema: schema(["t_s", "x_m"]), schema_id: 1 },
      { type: "frames", schema_id: 0, rows: [[0.04, 1, 2]] },  // a row of the old layout
      { type: "frames", schema_id: 1, rows: [[0, 1]] },
      { type: "frames", schema_id: 1, rows: [[0, 1, 2]] },  // one value too many
    ]),
  };
}"""


def test_rows_are_named_only_by_their_own_layout(page: Any) -> None:
    got = page.evaluate(LAYOUT_CASES)
    assert got["before_hello"]["out"] == [None]
    assert got["change"]["out"] == [["t_s", "x_m", "twin_x_m"], None, None, ["t_s", "x_m"], None]


def test_the_paused_page_shows_the_last_csv_row(page: Any, live_server: str,
                                                reset_live: Callable[[], Any]) -> None:
    # Just reset: wait for the loop's first rows before pausing, or the CSV is its header only.
    wait_for(lambda: _get(live_server, "/api/state")["t_s"] >= 0.1, 10, "the loop to step")
    _post(live_server, "/api/control", {"action": "pause"})
    with urllib.request.urlopen(live_server + "/api/telemetry.csv", timeout=10) as resp:
        table = list(csv.reader(io.StringIO(resp.read().decode())))
    assert len(table) > 1, "the paused lab has no rows"
    names, last = table[0], [float(v) for v in table[-1]]
    wait_for(lambda: page.evaluate("window.tetherlab.latest('t_s')") == last[0], 10,
             "the page to show the paused flight's last frame")
    shown = page.evaluate("(names) => names.map((n) => window.tetherlab.latest(n))", names)
    # The page stores JSON null (a non-finite value) as NaN, which reaches Python as NaN.
    wrong = [(n, s, v) for n, s, v in zip(names, shown, last, strict=True)
             if not (s == v or (math.isnan(s) and not math.isfinite(v)))]
    assert wrong == [], wrong
