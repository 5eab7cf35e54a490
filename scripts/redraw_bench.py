"""Measure how fast the dashboard redraws its live charts in headless Chromium.

Starts the lab server on a free loopback port (or uses ``--url``), opens the page, lets it warm
up, then reads ``window.tetherlab`` over a measuring window and prints:

- the server's telemetry message rate and row rate as the page received them;
- redraws per second: animation-frame passes that redrew at least one chart (at most ~30/s by
  design, and at most one per new data unless charts are still catching up);
- chart updates per second, per chart: how fresh each figure actually is;
- the duration of a redraw pass and of one chart's Plotly.react, p50 and p99.

Two viewports by default: a tall one where every chart is on screen (every chart live), and a
laptop-sized one where charts scrolled out of view refresh at a low rate.

The page is measured as it is served, with its embedded 3D view (viser, in a same-origin iframe:
it shares the page's main thread and frame loop). Headless here, WebGL runs on the CPU
(SwiftShader), which makes the 3D view far more expensive than on a real GPU; ``--no-view3d``
opens the page with ``?view3d=0`` to measure the charts alone.

Usage: python scripts/redraw_bench.py [--seconds 10] [--url http://127.0.0.1:8000] [--no-view3d]
"""

from __future__ import annotations

import argparse
import contextlib
import os
import statistics
import subprocess
import sys
import time
from collections.abc import Iterator
from pathlib import Path

from playwright.sync_api import sync_playwright

from app.server import free_port, stop, wait_healthy

ROOT = Path(__file__).resolve().parents[1]
CHROMIUM = "/usr/bin/chromium"
CHROMIUM_ARGS = [
    "--no-sandbox",
    "--disable-gpu",
    "--disable-background-networking",
    "--disable-component-update",
    "--disable-sync",
    "--no-first-run",
    "--disable-quic",
]
VIEWPORTS = {"all-charts-visible": (1500, 2600), "laptop": (1440, 900)}

SNAPSHOT_JS = """() => {
  const t = window.tetherlab;
  return {
    now: performance.now(),
    redraws: t.redraws,
    messages: t.frameMessages,
    rows: t.rows,
    draws: t.drawCounts ? t.drawCounts() : {},
    redrawMsLen: t.redrawMs.length,
    chartMsLen: t.chartMs.length,
    lagLen: t.lagMs.length,
  };
}"""


@contextlib.contextmanager
def server(app: str) -> Iterator[str]:
    """``uvicorn <app> --factory`` on a free loopback port, until the block ends."""
    port = free_port()
    cmd = [sys.executable, "-m", "uvicorn", app, "--factory", "--host", "127.0.0.1",
           "--port", str(port), "--log-level", "warning"]
    env = {**os.environ, "PYTHONPATH": os.pathsep.join(
        p for p in (str(ROOT), os.environ.get("PYTHONPATH", "")) if p)}
    proc = subprocess.Popen(cmd, cwd=ROOT, env=env)
    try:
        base = f"http://127.0.0.1:{port}"
        wait_healthy(base, proc)
        yield base
    finally:
        stop(proc)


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

    page.goto(base + "/" + query)
    page.wait_for_function("window.tetherlab && window.tetherlab.connected", timeout=15000)
    time.sleep(warmup_s)
    cpu0 = main_thread_cpu_s()
    a = page.evaluate(SNAPSHOT_JS)
    time.sleep(seconds)
    b = page.evaluate(SNAPSHOT_JS)
    cpu1 = main_thread_cpu_s()
    # The timing arrays keep their last few thousand entries: take the ones added meanwhile.
    redraw_ms = page.evaluate("(n) => window.tetherlab.redrawMs.slice(-n)",
                              b["redrawMsLen"] - a["redrawMsLen"] or 1)
    chart_ms = page.evaluate("(n) => window.tetherlab.chartMs.slice(-n)",
                             b["chartMsLen"] - a["chartMsLen"] or 1)
    lag_ms = page.evaluate("(n) => window.tetherlab.lagMs.slice(-n)",
                           b["lagLen"] - a["lagLen"] or 1)
    view3d = page.evaluate("window.tetherlab.view3d")
    visible = page.evaluate("""() => [...document.querySelectorAll('.chart')].filter((d) => {
        const r = d.getBoundingClientRect(); return r.bottom > 0 && r.top < innerHeight; }).length""")
    page.close()
    dt = (b["now"] - a["now"]) / 1000
    per_chart = {k: (b["draws"][k] - a["draws"].get(k, 0)) / dt for k in b["draws"]}
    return {
        "seconds": dt,
        "msg_rate": (b["messages"] - a["messages"]) / dt,
        "row_rate": (b["rows"] - a["rows"]) / dt,
        "redraw_rate": (b["redraws"] - a["redraws"]) / dt,
        "per_chart": per_chart,
        "visible": visible,
        "redraw_ms": redraw_ms,
        "chart_ms": chart_ms,
        "lag_ms": lag_ms,
        "errors": errors,
        "cpu": (cpu1 - cpu0) / dt,
        "view3d": view3d,
    }


def report(name: str, viewport: tuple[int, int], r: dict) -> None:
    pc = r["per_chart"]
    rates = sorted(pc.values())
    print(f"\n== {name} ({viewport[0]}x{viewport[1]}, {r['visible']}/{len(pc)} charts on screen, "
          f"3D view {r['view3d']}, {r['seconds']:.1f} s) ==")
    print(f"telemetry messages : {r['msg_rate']:6.1f} /s  ({r['row_rate']:.0f} rows/s)")
    print(f"redraws (passes)   : {r['redraw_rate']:6.1f} /s  (cap 30/s, one per animation frame)")
    if rates:
        print(f"chart updates      : {sum(rates):6.1f} /s in all; per chart min "
              f"{rates[0]:.1f}, median {statistics.median(rates):.1f}, max {rates[-1]:.1f} /s")
    for k, v in pc.items():
        print(f"    {k:20s} {v:5.1f} /s")
    print(f"redraw pass time   : p50 {pct(r['redraw_ms'], 50):6.1f} ms   "
          f"p99 {pct(r['redraw_ms'], 99):6.1f} ms")
    print(f"one chart's react  : p50 {pct(r['chart_ms'], 50):6.1f} ms   "
          f"p99 {pct(r['chart_ms'], 99):6.1f} ms")
    print(f"page main thread   : {100 * r['cpu']:5.0f} % busy (CPU time / wall time)")
    print(f"message age        : p50 {pct(r['lag_ms'], 50):6.1f} ms   "
          f"p99 {pct(r['lag_ms'], 99):6.1f} ms  (server send -> page receive)")
    if r["errors"]:
        print(f"console errors     : {len(r['errors'])}: {r['errors'][:3]}")


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seconds", type=float, default=10.0, help="measuring window per viewport")
    ap.add_argument("--warmup", type=float, default=4.0, help="seconds before measuring")
    ap.add_argument("--url", help="use a running server instead of starting one")
    ap.add_argument("--app", default="app.main:create_app", help="uvicorn factory to start")
    ap.add_argument("--viewport", choices=[*VIEWPORTS, "both"], default="both")
    ap.add_argument("--query", default="", help="appended to the page URL, e.g. '?budget=24'")
    ap.add_argument("--no-view3d", action="store_true",
                    help="leave the embedded 3D view out of the page (?view3d=0)")
    args = ap.parse_args(argv)
    query = args.query
    if args.no_view3d:
        query += ("&" if "?" in query else "?") + "view3d=0"

    names = list(VIEWPORTS) if args.viewport == "both" else [args.viewport]
    ctx = contextlib.nullcontext(args.url.rstrip("/")) if args.url else server(args.app)
    with ctx as base, sync_playwright() as p:
        browser = p.chromium.launch(executable_path=CHROMIUM, args=CHROMIUM_ARGS)
        try:
            for name in names:
                vp = VIEWPORTS[name]
                report(name, vp, measure(browser, base, vp, args.warmup, args.seconds, query))
        finally:
            browser.close()
    return 0


if __name__ == "__main__":
    sys.exit(main())
