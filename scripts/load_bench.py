"""Load benchmark of the live server: N websocket clients plus stalled ones, figures printed.

Starts the real server (``python -m app.cli serve``) on a free loopback port, connects
``--stalled`` (default 3) clients that complete the websocket handshake and then never read (they
stay connected for the whole run, so their queues fill up and overflow), and for each N in
``--clients`` (default 1, 10, 50) connects N reading websocket clients, waits ``--warmup`` seconds,
then measures for ``--seconds`` (default 10):

* frames per second each reading client received (min and median over clients);
* step-to-receive latency: receive wall time minus the message's ``sent_wall_s`` (wall time of the
  step of its newest frame), p50 and p99 over every message of every client;
* the server's tick lateness p99 (``GET /api/state`` ``lateness_p99_ms``, last 500 ticks);
* the server's CPU % over the window and its RSS at the window's start and end
  (``/proc/PID/stat``, ``/proc/PID/status``; Linux only).

Targets (the issue's): 50 clients each >= 48 frames/s, latency p99 <= 20 ms, tick lateness p99 <= 5
ms, RSS flat with the stalled clients.

Two more modes (issue 10):

* ``--classroom``: the server in token mode; 200 viewers (no token) plus the stalled clients, and
  one controller (with the token) that changes ``noise_deg`` over its websocket every 0.5 s and
  times how long until the ``params`` broadcast shows the change. Targets: every viewer >= 48
  frames/s, latency p99 <= 20 ms, tick lateness p99 <= 5 ms, each change applied within 100 ms.
* ``--soak``: speed x10 with 10 clients for ``--soak-seconds`` (default 300: 50 simulated
  minutes); RSS is sampled every 5 s and compared from the moment the 10-minute history buffer is
  full (30,000 frames, one simulated minute per 6 s at x10) to the end; the real-time factor is
  measured from the simulated time. Targets: RSS growth <= 5 MB, real-time factor 10 +- 2 %.

Usage::

    .venv/bin/python scripts/load_bench.py [--clients 1,10,50] [--stalled 3] [--seconds 10]
    .venv/bin/python scripts/load_bench.py --classroom [--viewers 200] [--seconds 10]
    .venv/bin/python scripts/load_bench.py --soak [--soak-seconds 300]
"""

from __future__ import annotations

import argparse
import asyncio
import base64
import contextlib
import json
import os
import socket
import statistics
import sys
import tempfile
import time
import urllib.request
from dataclasses import dataclass, field
from pathlib import Path

import orjson
from websockets.asyncio.client import connect

from app.server import free_port, spawn, stop, wait_healthy

CLK_TCK = os.sysconf("SC_CLK_TCK")


@dataclass
class ClientStats:
    """What one reading client saw inside the measurement window."""

    frames: int = 0
    messages: int = 0
    latencies_s: list[float] = field(default_factory=list)


@dataclass
class Window:
    """The measurement window, shared by the readers."""

    start: float = float("inf")
    end: float = float("inf")


def proc_cpu_s(pid: int) -> float:
    """User + system CPU seconds of ``pid`` so far."""
    with open(f"/proc/{pid}/stat", encoding="ascii") as fh:
        fields = fh.read().rsplit(")", 1)[1].split()
    return (int(fields[11]) + int(fields[12])) / CLK_TCK


def proc_rss_mb(pid: int) -> float:
    """Resident set size of ``pid``, MiB."""
    with open(f"/proc/{pid}/status", encoding="ascii") as fh:
        for line in fh:
            if line.startswith("VmRSS:"):
                return int(line.split()[1]) / 1024
    return float("nan")


def get_json(url: str) -> dict:
    """GET ``url`` and decode its JSON."""
    with urllib.request.urlopen(url, timeout=10) as resp:
        return json.loads(resp.read())


def post_json(url: str, body: dict, headers: dict[str, str] | None = None) -> dict:
    """POST (or PATCH, via ``_method``) JSON to ``url``."""
    method = body.pop("_method", "POST")
    req = urllib.request.Request(url, data=json.dumps(body).encode(), method=method,
                                 headers={"Content-Type": "application/json", **(headers or {})})
    with urllib.request.urlopen(req, timeout=10) as resp:
        return json.loads(resp.read())


CLASSROOM_TOKEN = "load-bench-classroom-token"


def open_stalled(host: str, port: int) -> socket.socket:
    """A websocket handshake on a raw socket with a tiny receive buffer, never read again."""
    sock = socket.socket(socket.AF_INET, socket.SOCK_STREAM)
    sock.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 4096)
    sock.connect((host, port))
    key = base64.b64encode(os.urandom(16)).decode()
    sock.sendall((f"GET /ws HTTP/1.1\r\nHost: {host}:{port}\r\nUpgrade: websocket\r\n"
                  f"Connection: Upgrade\r\nSec-WebSocket-Key: {key}\r\n"
                  "Sec-WebSocket-Version: 13\r\n\r\n").encode())
    return sock


async def reader(url: str, stats: ClientStats, window: Window, ready: asyncio.Event,
                 stop_event: asyncio.Event) -> None:
    """One reading client: count frames and latencies of messages inside the window."""
    async with connect(url, max_queue=None, open_timeout=30) as ws:
        await ws.recv()  # hello
        ready.set()
        while not stop_event.is_set():
            try:
                text = await asyncio.wait_for(ws.recv(), 1.0)
            except TimeoutError:
                continue
            now = time.time()
            mono = time.monotonic()
            if not window.start <= mono < window.end:
                continue
            msg = orjson.loads(text)
            if msg.get("type") == "frames":
                stats.frames += len(msg["rows"])
                stats.messages += 1
                stats.latencies_s.append(now - msg["sent_wall_s"])


async def sleeper_lateness(seconds: float, period_s: float = 0.02) -> list[float]:
    """Lateness of an empty absolute-deadline sleeper in this process: the machine's timer noise."""
    t0 = time.monotonic()
    out: list[float] = []
    for k in range(1, round(seconds / period_s) + 1):
        deadline = t0 + k * period_s
        while (delay := deadline - time.monotonic()) > 0:
            await asyncio.sleep(delay)
        out.append(time.monotonic() - deadline)
    return out


def percentile(values: list[float], q: float) -> float:
    """The ``q``-quantile (nearest rank) of ``values``."""
    if not values:
        return float("nan")
    ordered = sorted(values)
    return ordered[min(len(ordered) - 1, max(0, round(q * len(ordered)) - 1))]


async def controller(url: str, token: str, window: Window, ready: asyncio.Event,
                     stop_event: asyncio.Event, delays: list[float]) -> None:
    """The token holder: a change every 0.5 s inside the window, timed until it is broadcast."""
    async with connect(url, max_queue=None, open_timeout=30,
                       additional_headers={"Authorization": f"Bearer {token}"}) as ws:
        hello = orjson.loads(await ws.recv())
        assert hello["access"]["control"], "the controller was not given control"
        ready.set()
        k = 0
        while not stop_event.is_set():
            await asyncio.sleep(0.5)
            if not window.start <= time.monotonic() < window.end:
                continue
            k += 1
            value = 0.5 + 0.01 * (k % 50)
            sent = time.monotonic()
            await ws.send(orjson.dumps({"type": "set", "params": {"noise_deg": value}}).decode())
            while True:
                msg = orjson.loads(await asyncio.wait_for(ws.recv(), 5))
                if msg["type"] == "error":
                    raise RuntimeError(f"controller refused: {msg['error']}")
                if msg["type"] == "params" and msg["params"]["noise_deg"] == value:
                    delays.append(time.monotonic() - sent)
                    break


async def run_phase(base_url: str, pid: int, n_clients: int, seconds: float,
                    warmup: float, token: str | None = None) -> dict[str, float]:
    """Measure one load level (the stalled clients are already connected); returns the figures.

    With ``token``, one more client holds it and times its changes (``change_*`` figures).
    """
    ws_url = base_url.replace("http://", "ws://") + "/ws"
    window = Window()
    stop_event = asyncio.Event()
    stats = [ClientStats() for _ in range(n_clients)]
    readies = [asyncio.Event() for _ in range(n_clients)]
    tasks = []
    for s, r in zip(stats, readies, strict=True):
        tasks.append(asyncio.create_task(reader(ws_url, s, window, r, stop_event)))
        await asyncio.sleep(0.005)  # a classroom arrives over a second, not in one burst
    delays: list[float] = []
    if token is not None:
        readies.append(asyncio.Event())
        tasks.append(asyncio.create_task(controller(ws_url, token, window, readies[-1],
                                                    stop_event, delays)))
    try:
        await asyncio.wait_for(asyncio.gather(*(r.wait() for r in readies)), 60)
        await asyncio.sleep(warmup)
        state0 = await asyncio.to_thread(get_json, base_url + "/api/state")
        cpu0, rss0, wall0 = proc_cpu_s(pid), proc_rss_mb(pid), time.monotonic()
        window.start, window.end = wall0, wall0 + seconds
        await asyncio.sleep(seconds)
        cpu1, rss1, wall1 = proc_cpu_s(pid), proc_rss_mb(pid), time.monotonic()
        state = await asyncio.to_thread(get_json, base_url + "/api/state")
    finally:
        stop_event.set()
        results = await asyncio.gather(*tasks, return_exceptions=True)
    errors = [r for r in results if isinstance(r, BaseException)]
    if errors:
        print(f"  {len(errors)} client(s) failed, first: {errors[0]!r}", flush=True)
    rates = [s.frames / seconds for s in stats]
    latencies = [x for s in stats for x in s.latencies_s]
    return {
        "clients": n_clients,
        "connected": state["clients"],
        "fps_min": min(rates),
        "fps_median": statistics.median(rates),
        "msg_per_s_max": max(s.messages for s in stats) / seconds,
        "latency_p50_ms": 1e3 * percentile(latencies, 0.50),
        "latency_p99_ms": 1e3 * percentile(latencies, 0.99),
        "lateness_p99_ms": state["lateness_p99_ms"],
        "rtf": state["rtf"],
        "cpu_pct": 100.0 * (cpu1 - cpu0) / (wall1 - wall0),
        "rss_start_mb": rss0,
        "rss_end_mb": rss1,
        "dropped": state["dropped"] - state0["dropped"],
        "skipped_ticks": state["skipped_ticks"] - state0["skipped_ticks"],
        "changes": len(delays),
        "change_p50_ms": 1e3 * percentile(delays, 0.5),
        "change_max_ms": 1e3 * max(delays) if delays else float("nan"),
    }


def print_header() -> None:
    """Column titles of :func:`print_row`."""
    print(f"{'N':>3} {'conn':>5} {'fps min':>8} {'fps med':>8} {'msg/s':>6} "
          f"{'lat p50':>8} {'lat p99':>8} {'late p99':>9} {'CPU %':>6} "
          f"{'RSS0 MB':>8} {'RSS1 MB':>8} {'dropped':>8} {'skipped':>8}")


def print_row(n: int, r: dict[str, float]) -> None:
    """One line of figures of :func:`run_phase`."""
    print(f"{n:>3} {r['connected']:>5} {r['fps_min']:>8.1f} {r['fps_median']:>8.1f} "
          f"{r['msg_per_s_max']:>6.1f} {r['latency_p50_ms']:>6.2f}ms "
          f"{r['latency_p99_ms']:>6.2f}ms {r['lateness_p99_ms']:>7.2f}ms "
          f"{r['cpu_pct']:>6.1f} {r['rss_start_mb']:>8.1f} {r['rss_end_mb']:>8.1f} "
          f"{r['dropped']:>8d} {r['skipped_ticks']:>8d}", flush=True)


def classroom(args: argparse.Namespace) -> int:
    """200 viewers + 1 controller + the stalled clients, token mode; figures printed."""
    port = free_port()
    base_url = f"http://127.0.0.1:{port}"
    log_path = Path(tempfile.gettempdir()) / f"tetherlab-load-bench-{port}.log"
    env = {"TETHERLAB_TOKEN": CLASSROOM_TOKEN,
           # the stalled clients are viewers too: room for all of them
           "TETHERLAB_MAX_VIEWERS": str(args.viewers + args.stalled + 10)}
    auth = {"Authorization": f"Bearer {CLASSROOM_TOKEN}"}
    with log_path.open("wb") as log_file:
        proc = spawn(port, log_file=log_file, env=env)
        try:
            wait_healthy(base_url, proc)
            post_json(base_url + "/api/preset", {"name": "paper"}, auth)
            post_json(base_url + "/api/control", {"action": "start"}, auth)
            print(f"classroom: server pid {proc.pid} at {base_url} in token mode (log: "
                  f"{log_path}); {os.cpu_count()} CPUs, load average {os.getloadavg()[0]:.2f}")
            stalled = [open_stalled("127.0.0.1", port) for _ in range(args.stalled)]
            print(f"{args.viewers} viewers + 1 controller + {args.stalled} stalled clients, "
                  f"{args.seconds:g} s window")
            print_header()
            r = asyncio.run(run_phase(base_url, proc.pid, args.viewers, args.seconds,
                                      max(args.warmup, 3.0), token=CLASSROOM_TOKEN))
            print_row(args.viewers, r)
            print(f"controller: {r['changes']} changes, applied (broadcast back) after "
                  f"p50 {r['change_p50_ms']:.1f} ms, max {r['change_max_ms']:.1f} ms")
            ok = (r["fps_min"] >= 48 and r["latency_p99_ms"] <= 20 and r["lateness_p99_ms"] <= 5
                  and r["change_max_ms"] <= 100)
            print(f"targets (fps >= 48, latency p99 <= 20 ms, lateness p99 <= 5 ms, "
                  f"changes <= 100 ms): {'met' if ok else 'NOT met'}")
            for sock in stalled:
                with contextlib.suppress(OSError):
                    sock.close()
        finally:
            stop(proc)
    return 0


async def _soak_clients(url: str, n: int, stop_event: asyncio.Event) -> None:
    stats = [ClientStats() for _ in range(n)]
    readies = [asyncio.Event() for _ in range(n)]
    window = Window(start=0.0, end=float("inf"))
    tasks = [asyncio.create_task(reader(url, s, window, r, stop_event))
             for s, r in zip(stats, readies, strict=True)]
    await asyncio.gather(*tasks, return_exceptions=True)


def soak(args: argparse.Namespace) -> int:
    """Speed x10 with 10 clients for ``--soak-seconds``: RSS growth and real-time factor."""
    port = free_port()
    base_url = f"http://127.0.0.1:{port}"
    log_path = Path(tempfile.gettempdir()) / f"tetherlab-soak-{port}.log"
    with log_path.open("wb") as log_file:
        proc = spawn(port, log_file=log_file)
        try:
            wait_healthy(base_url, proc)
            post_json(base_url + "/api/preset", {"name": "paper"})
            post_json(base_url + "/api/params", {"_method": "PATCH", "speed": 10})
            post_json(base_url + "/api/control", {"action": "start"})
            print(f"soak: server pid {proc.pid} at {base_url} (log: {log_path}); speed x10, "
                  f"{args.soak_clients} clients, {args.soak_seconds:g} s; "
                  f"{os.cpu_count()} CPUs, load average {os.getloadavg()[0]:.2f}")

            async def run() -> list[tuple[float, float, float, int]]:
                stop_event = asyncio.Event()
                url = base_url.replace("http://", "ws://") + "/ws"
                clients = asyncio.create_task(_soak_clients(url, args.soak_clients, stop_event))
                samples: list[tuple[float, float, float, int]] = []
                end = time.monotonic() + args.soak_seconds
                while (now := time.monotonic()) < end:
                    state = await asyncio.to_thread(get_json, base_url + "/api/state")
                    samples.append((now, state["t_s"], proc_rss_mb(proc.pid), state["frames"]))
                    await asyncio.sleep(5.0)
                stop_event.set()
                await clients
                return samples

            samples = asyncio.run(run())
            full = [s for s in samples if s[3] >= 30_000]
            w0, t0, _, _ = samples[1] if len(samples) > 1 else samples[0]
            w1, t1, rss_end, _ = samples[-1]
            rtf = (t1 - t0) / (w1 - w0)
            print(f"{'wall s':>7} {'sim s':>8} {'RSS MB':>7} {'frames':>7}")
            for w, t, rss, frames in samples[:: max(1, len(samples) // 12)]:
                print(f"{w - samples[0][0]:>7.0f} {t:>8.1f} {rss:>7.1f} {frames:>7d}")
            if full:
                growth = rss_end - full[0][2]
                print(f"history full after {full[0][0] - samples[0][0]:.0f} s; RSS then "
                      f"{full[0][2]:.1f} MB, at the end {rss_end:.1f} MB: growth {growth:+.1f} MB "
                      f"(target <= 5 MB)")
            else:
                growth = float("nan")
                print("the history buffer did not fill: run longer")
            print(f"real-time factor {rtf:.3f} over {w1 - w0:.0f} s (target 10 +- 2 %: "
                  f"{'met' if abs(rtf - 10) <= 0.2 else 'NOT met'}); RSS growth target "
                  f"{'met' if growth <= 5 else 'NOT met'}")
            health = get_json(base_url + "/api/health")
            print(f"server still healthy: {health['status'] == 'ok'}")
        finally:
            stop(proc)
    return 0


def main(argv: list[str] | None = None) -> int:
    """Run the benchmark and print one line of figures per load level."""
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--clients", default="1,10,50", help="comma-separated N (default 1,10,50)")
    parser.add_argument("--stalled", type=int, default=3, help="stalled clients for the whole run")
    parser.add_argument("--seconds", type=float, default=10.0, help="measurement window, s")
    parser.add_argument("--baseline", type=float, default=5.0,
                        help="seconds of an empty 50 Hz sleeper measured first (0: skip)")
    parser.add_argument("--warmup", type=float, default=1.0, help="settling time per level, s")
    parser.add_argument("--classroom", action="store_true",
                        help="token mode: --viewers viewers + 1 controller + the stalled clients")
    parser.add_argument("--viewers", type=int, default=200, help="viewers of --classroom")
    parser.add_argument("--soak", action="store_true", help="speed x10 soak (RSS, real-time factor)")
    parser.add_argument("--soak-seconds", type=float, default=300.0, help="soak duration, s")
    parser.add_argument("--soak-clients", type=int, default=10, help="soak clients")
    args = parser.parse_args(argv)
    if args.classroom:
        return classroom(args)
    if args.soak:
        return soak(args)
    levels = [int(x) for x in args.clients.split(",") if x.strip()]

    port = free_port()
    base_url = f"http://127.0.0.1:{port}"
    log_path = Path(tempfile.gettempdir()) / f"tetherlab-load-bench-{port}.log"
    with log_path.open("wb") as log_file:
        proc = spawn(port, log_file=log_file)
        try:
            wait_healthy(base_url, proc)
            post_json(base_url + "/api/params", {"_method": "PATCH", "speed": 1})
            post_json(base_url + "/api/preset", {"name": "paper"})
            post_json(base_url + "/api/control", {"action": "start"})
            print(f"server pid {proc.pid} at {base_url} (log: {log_path}); "
                  f"{os.cpu_count()} CPUs, load average {os.getloadavg()[0]:.2f}")
            if args.baseline > 0:
                base = asyncio.run(sleeper_lateness(args.baseline))
                print(f"machine timer noise (empty 50 Hz sleeper in the bench process, "
                      f"{args.baseline:g} s): lateness p50 {1e3 * percentile(base, 0.5):.2f} ms, "
                      f"p99 {1e3 * percentile(base, 0.99):.2f} ms, "
                      f"max {1e3 * max(base):.2f} ms")
            host = "127.0.0.1"
            stalled = [open_stalled(host, port) for _ in range(args.stalled)]
            print(f"{args.stalled} stalled clients connected for the whole run (handshake, then "
                  "never read); 'dropped' and 'skipped' count within each window")
            print_header()
            for n in levels:
                r = asyncio.run(run_phase(base_url, proc.pid, n, args.seconds, args.warmup))
                print_row(n, r)
            for sock in stalled:
                with contextlib.suppress(OSError):
                    sock.close()
            health = get_json(base_url + "/api/health")
            print(f"server still healthy: {health['status'] == 'ok'} "
                  f"(load average now {os.getloadavg()[0]:.2f})")
        finally:
            stop(proc)
    return 0


if __name__ == "__main__":
    sys.exit(main())
