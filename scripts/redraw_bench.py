"""Measure how fast the dashboard redraws its live charts in headless Chromium, per chart.

Starts the lab server on a free loopback port (or uses ``--url``), opens the page, and prints, for
each mode and viewport:

- the telemetry message and row rates the page received;
- animation frames per second (how often the browser let the page paint: slow compositing, as
  under software WebGL, starves them) and redraw passes per second (frames that redrew at least
  one chart);
- per chart: redraws per second (of which full ``Plotly.react`` redraws; the others set only the
  lines' paths), and its lag: how far the newest sample it plots is behind the simulation (the
  server's ``t_s``, read over HTTP at the same moment), median and max over the window, sampled
  four times a second;
- which charts were still empty 5 s after the page loaded;
- the duration of a redraw pass and of one chart's redraw, p50 and p99, the page's main-thread
  load and the machine's load average (other work on the machine slows every figure);
- a PASS or FAIL line per target of issue 9: every on-screen chart redraws at least 10 times a
  second without the 3D view and 5 with it, the newest plotted sample is at most 1 s behind the
  simulation, and no chart is empty 5 s after the page loads. The exit status is 1 when one fails.

Three modes by default: ``no-3d`` (the page with ``?view3d=0``, chromium without a GPU), ``3d``
(the embedded viser view, WebGL through SwiftShader on the CPU and the page composited by Skia, as
Chromium runs on a machine without a GPU) and ``3d-swiftshader-compositor`` (a harsher reference
without targets: the compositor on SwiftShader too, every page pixel drawn through software GL).
Two viewports: a tall one where every chart is on screen, and a laptop-sized one where charts
scrolled out of view need not draw (their rates are shown in brackets).

Usage: python scripts/redraw_bench.py [--seconds 8] [--url http://127.0.0.1:8000]
                                      [--mode no-3d|3d|3d-swiftshader-compositor|both]
                                      [--viewport NAME|both]
                                      [--query lines=svg]  (plotly's own SVG lines, for A/B)
"""

from __future__ import annotations

import argparse
import contextlib
import json
import math
import os
import statistics
import subprocess
import sys
import time
import urllib.request
from collections.abc import Iterator
from pathlib import Path

from playwright.sync_api import sync_playwright

from app.server import free_port, stop, wait_healthy

ROOT = Path(__file__).resolve().parents[1]
CHROMIUM = "/usr/bin/chromium"
_COMMON = ["--no-sandbox", "--disable-background-networking", "--disable-component-update",
           "--disable-sync", "--no-first-run", "--disable-quic"]
MODES = {
    "no-3d": {"args": ["--disable-gpu", *_COMMON], "query": "view3d=0"},
    # As Chromium runs on a machine without a GPU: WebGL through SwiftShader on the CPU, the page
    # rasterised and composited by Skia on the CPU.
    "3d": {"args": ["--enable-unsafe-swiftshader", *_COMMON], "query": ""},
    # A harsher reference, without a target: SwiftShader stands in for a GPU for the compositor
    # too, so the GPU process draws every pixel of the page through software GL (the mode the
    # figures of 2026-12-15 were taken in).
    "3d-swiftshader-compositor": {"args": ["--use-angle=swiftshader", "--enable-unsafe-swiftshader",
                                           "--ignore-gpu-blocklist", *_COMMON], "query": ""},
}
VIEWPORTS = {"all-charts-visible": (1500, 3000), "laptop": (1440, 900)}
EMPTY_CHECK_S = 5.0
#: The targets: redraws per second of every on-screen chart, per mode, and the largest lag.
TARGET_RATE = {"no-3d": 10.0, "3d": 5.0}
MAX_LAG_S = 1.0
SAMPLE_EVERY_S = 0.25

SNAPSHOT_JS = """() => {
  const t = window.tetherlab;
  return {
    now: performance.now(),
    redraws: t.redraws,
    frames: t.frames || 0,
    messages: t.frameMessages,
    rows: t.rows,
    draws: t.drawCounts ? t.drawCounts() : {},
    full: t.drawCounts ? t.drawCounts(true) : {},
    redrawMsLen: t.redrawMs.length,
    chartMsLen: t.chartMs.length,
    lagLen: t.lagMs.length,
  };
}"""

# Per chart: the time of the newest sample it plots (the page's own record when it keeps one,
# else the last x of its time-axis traces), whether it is on screen, and its point count.
PLOTTED_JS = """() => {
  const own = window.tetherlab.plottedT ? window.tetherlab.plottedT() : null;
  const out = {};
  for (const d of document.querySelectorAll('.chart')) {
    let t = own && d.id in own ? own[d.id] : NaN;
    let n = 0;
    for (const tr of d.data || []) {
      const len = tr.y ? tr.y.length : 0;
      n += len;
      if (!own && d.id !== 'chart-rollpitch' && len && tr.x && tr.x.length) {
        const x = tr.x[tr.x.length - 1];
        if (!(x <= t)) t = x;
      }
    }
    const r = d.getBoundingClientRect();
    out[d.id] = {t, n, visible: r.bottom > 0 && r.top < innerHeight && r.width > 0};
  }
  return out;
}"""


@contextlib.contextmanager
def server(app: str) -> Iterator[str]:
    """``uvicorn <app> --factory`` on a free loopback port, until the block ends."""
    port = free_port()
    cmd = [sys.executable, "-m", "uvicorn", app, "--factory", "--host", "127.0.0.1",
           "--port", str(port), "--log-level", "warning"]
    # A fresh lab waits paused at t = 0; the bench measures a flight that runs.
    env = {**os.environ, "TETHERLAB_AUTOSTART": "1", "PYTHONPATH": os.pathsep.join(
        p for p in (str(ROOT), os.environ.get("PYTHONPATH", "")) if p)}
    proc = subprocess.Popen(cmd, cwd=ROOT, env=env)
    try:
        base = f"http://127.0.0.1:{port}"
        wait_healthy(base, proc, timeout_s=120)  # a busy machine starts it slowly
        yield base
    finally:
        stop(proc)


def sim_time(base: str) -> float:
    with urllib.request.urlopen(base + "/api/state", timeout=5) as resp:
        return float(json.loads(resp.read())["t_s"])


def pct(values: list[float], q: float) -> float:
    if not values:
        return float("nan")
    s = sorted(values)
    return s[min(len(s) - 1, round(q / 100 * (len(s) - 1)))]


def measure(browser, base: str, viewport: tuple[int, int], warmup_s: float, seconds: float,
            query: str = "") -> dict:
    page = browser.new_page(viewport={"width": viewport[0], "height": viewport[1]})
    errors: list[str] = []
    page.on("pageerror", lambda e: errors.append(str(e)))
    page.on("console", lambda m: errors.append(m.text) if m.type == "error" else None)
    cdp = page.context.new_cdp_session(page)
    cdp.send("Performance.enable")

    def main_thread_cpu_s() -> float:
        metrics = cdp.send("Performance.getMetrics")["metrics"]
        return next((m["value"] for m in metrics if m["name"] == "ThreadTime"), float("nan"))

    t_load = time.monotonic()
    page.goto(base + "/" + (f"?{query}" if query else ""))
    page.wait_for_function("() => window.tetherlab && window.tetherlab.connected", timeout=15000)
    time.sleep(max(0.0, EMPTY_CHECK_S - (time.monotonic() - t_load)))
    empty_at_5s = [k for k, v in page.evaluate(PLOTTED_JS).items() if v["n"] == 0]
    time.sleep(max(0.0, warmup_s - EMPTY_CHECK_S))
    cpu0 = main_thread_cpu_s()
    a = page.evaluate(SNAPSHOT_JS)
    lags: dict[str, list[float]] = {}
    visible: dict[str, bool] = {}
    end = time.monotonic() + seconds
    while time.monotonic() < end:
        sim_t = sim_time(base)
        for k, v in page.evaluate(PLOTTED_JS).items():
            visible[k] = v["visible"]
            t = v["t"]
            lags.setdefault(k, []).append(sim_t - t if isinstance(t, (int, float)) and t == t
                                          else float("inf"))
        time.sleep(SAMPLE_EVERY_S)
    b = page.evaluate(SNAPSHOT_JS)
    cpu1 = main_thread_cpu_s()
    # The timing arrays keep their last few thousand entries: take the ones added meanwhile.
    redraw_ms = page.evaluate("(n) => window.tetherlab.redrawMs.slice(-n)",
                              b["redrawMsLen"] - a["redrawMsLen"] or 1)
    chart_ms = page.evaluate("(n) => window.tetherlab.chartMs.slice(-n)",
                             b["chartMsLen"] - a["chartMsLen"] or 1)
    lag_ms = page.evaluate("(n) => window.tetherlab.lagMs.slice(-n)",
                           b["lagLen"] - a["lagLen"] or 1)
    view3d = page.evaluate("""() => window.tetherlab.view3d + (window.tetherlab.view3dFps
        ? ` (capped at ${window.tetherlab.view3dFps} fps)` : '')""")
    page.close()
    dt = (b["now"] - a["now"]) / 1000
    per_chart = {k: (b["draws"][k] - a["draws"].get(k, 0)) / dt for k in b["draws"]}
    per_chart_full = {k: (b["full"].get(k, 0) - a["full"].get(k, 0)) / dt for k in b["full"]}
    return {
        "seconds": dt,
        "msg_rate": (b["messages"] - a["messages"]) / dt,
        "row_rate": (b["rows"] - a["rows"]) / dt,
        "redraw_rate": (b["redraws"] - a["redraws"]) / dt,
        "frame_rate": (b["frames"] - a["frames"]) / dt,
        "per_chart": per_chart,
        "per_chart_full": per_chart_full,
        "load": os.getloadavg()[0],
        "lags": lags,
        "visible": visible,
        "empty_at_5s": empty_at_5s,
        "redraw_ms": redraw_ms,
        "chart_ms": chart_ms,
        "lag_ms": lag_ms,
        "errors": errors,
        "cpu": (cpu1 - cpu0) / dt,
        "view3d": view3d,
    }


def report(name: str, viewport: tuple[int, int], r: dict) -> dict:
    pc = r["per_chart"]
    full = r["per_chart_full"]
    vis = [k for k in pc if r["visible"].get(k)]
    rates = sorted(pc[k] for k in vis)
    print(f"\n== {name} ({viewport[0]}x{viewport[1]}, {len(vis)}/{len(pc)} charts on screen, "
          f"3D view {r['view3d']}, {r['seconds']:.1f} s, load average {r['load']:.1f}) ==")
    print(f"telemetry messages : {r['msg_rate']:6.1f} /s  ({r['row_rate']:.0f} rows/s)")
    print(f"animation frames   : {r['frame_rate']:6.1f} /s  (how often the browser let the page "
          "paint)")
    print(f"redraw passes      : {r['redraw_rate']:6.1f} /s")
    if rates:
        print(f"visible charts     : redraws/s min {rates[0]:.1f}, median "
              f"{statistics.median(rates):.1f}, max {rates[-1]:.1f}")
    worst_lag = 0.0
    print(f"    {'chart':22s} {'redraws/s':>9s} {'full/s':>7s} {'lag p50':>8s} {'lag max':>8s}"
          "   (off screen in brackets)")
    for k, v in pc.items():
        lag = r["lags"].get(k, [])
        p50, mx = pct(lag, 50), max(lag) if lag else float("nan")
        on = r["visible"].get(k)
        if on and lag:
            worst_lag = max(worst_lag, mx)
        rate = f"{v:9.1f}" if on else f"{'(' + format(v, '.1f') + ')':>9s}"
        print(f"    {k:22s} {rate} {full.get(k, float('nan')):7.1f} {p50:7.2f}s {mx:7.2f}s")
    print(f"empty 5 s after load: {', '.join(r['empty_at_5s']) or 'none'}")
    print(f"redraw pass time   : p50 {pct(r['redraw_ms'], 50):6.1f} ms   "
          f"p99 {pct(r['redraw_ms'], 99):6.1f} ms")
    print(f"one chart's draw   : p50 {pct(r['chart_ms'], 50):6.1f} ms   "
          f"p99 {pct(r['chart_ms'], 99):6.1f} ms")
    print(f"page main thread   : {100 * r['cpu']:5.0f} % busy (CPU time / wall time)")
    print(f"message age        : p50 {pct(r['lag_ms'], 50):6.1f} ms   "
          f"p99 {pct(r['lag_ms'], 99):6.1f} ms  (server send -> page receive)")
    if r["errors"]:
        print(f"console errors     : {len(r['errors'])}: {r['errors'][:3]}")
    return {"min_rate": rates[0] if rates else 0.0, "worst_lag": worst_lag if vis else math.inf,
            "empty": r["empty_at_5s"], "load": r["load"]}


def verdicts(mode: str, s: dict) -> list[tuple[bool, str]]:
    """The issue's targets for one measured run, each as (met, description)."""
    need = TARGET_RATE.get(mode)
    if need is None:  # a reference mode: figures only
        return []
    return [
        (s["min_rate"] >= need,
         f"every visible chart redraws >= {need:g}/s (slowest {s['min_rate']:.1f}/s)"),
        (s["worst_lag"] <= MAX_LAG_S,
         f"newest plotted sample <= {MAX_LAG_S:g} s behind (worst {s['worst_lag']:.2f} s)"),
        (not s["empty"], f"no chart empty {EMPTY_CHECK_S:g} s after load "
                         f"({', '.join(s['empty']) or 'none'})"),
    ]


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seconds", type=float, default=8.0, help="measuring window per run")
    ap.add_argument("--warmup", type=float, default=6.0, help="seconds before measuring (>= 5)")
    ap.add_argument("--url", help="use a running server instead of starting one")
    ap.add_argument("--app", default="app.main:create_app", help="uvicorn factory to start")
    ap.add_argument("--viewport", choices=[*VIEWPORTS, "both"], default="both")
    ap.add_argument("--mode", choices=[*MODES, "both"], default="both",
                    help="no-3d: ?view3d=0; 3d: the embedded 3D view, WebGL on SwiftShader; "
                         "3d-swiftshader-compositor: the compositor on SwiftShader too")
    ap.add_argument("--query", default="", help="extra page query, e.g. 'budget=24'")
    ap.add_argument("--chromium-arg", action="append", default=[],
                    help="one more chromium flag (repeatable), e.g. --disable-gpu-compositing")
    args = ap.parse_args(argv)

    modes = list(MODES) if args.mode == "both" else [args.mode]
    names = list(VIEWPORTS) if args.viewport == "both" else [args.viewport]
    summary = []
    ctx = contextlib.nullcontext(args.url.rstrip("/")) if args.url else server(args.app)
    with ctx as base, sync_playwright() as p:
        for mode in modes:
            browser = p.chromium.launch(executable_path=CHROMIUM,
                                        args=[*MODES[mode]["args"], *args.chromium_arg])
            try:
                for name in names:
                    query = "&".join(q for q in (MODES[mode]["query"], args.query) if q)
                    vp = VIEWPORTS[name]
                    r = measure(browser, base, vp, max(args.warmup, EMPTY_CHECK_S),
                                args.seconds, query)
                    summary.append((mode, name, report(f"{mode}, {name}", vp, r)))
            finally:
                browser.close()
    print("\n== summary: slowest visible chart, worst lag, charts empty at 5 s, load average ==")
    for mode, name, s in summary:
        print(f"{mode:26s} {name:20s} {s['min_rate']:5.1f} /s  {s['worst_lag']:5.2f} s  "
              f"{len(s['empty'])}  {s['load']:4.1f}")
    print("\n== targets (issue 9, 'A page that keeps up') ==")
    failed = 0
    for mode, name, s in summary:
        for ok, what in verdicts(mode, s):
            failed += not ok
            print(f"{'PASS' if ok else 'FAIL'}  {mode:26s} {name:20s} {what}")
    return 1 if failed else 0


if __name__ == "__main__":
    sys.exit(main())
