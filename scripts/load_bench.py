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

Usage::

    .venv/bin/python scripts/load_bench.py [--clients 1,10,50] [--stalled 3] [--seconds 10]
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


def post_json(url: str, body: dict) -> dict:
    """POST (or PATCH, via ``_method``) JSON to ``url``."""
    method = body.pop("_method", "POST")
    req = urllib.request.Request(url, data=json.dumps(body).encode(), method=method,
                                 headers={"Content-Type": "application/json"})
    with urllib.request.urlopen(req, timeout=10) as resp:
        return json.loads(resp.read())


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
    async with connect(url, max_queue=None) as ws:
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


async def run_phase(base_url: str, pid: int, n_clients: int, seconds: float,
                    warmup: float) -> dict[str, float]:
    """Measure one load level (the stalled clients are already connected); returns the figures."""
    ws_url = base_url.replace("http://", "ws://") + "/ws"
    window = Window()
    stop_event = asyncio.Event()
    stats = [ClientStats() for _ in range(n_clients)]
    readies = [asyncio.Event() for _ in range(n_clients)]
    tasks = [asyncio.create_task(reader(ws_url, s, window, r, stop_event))
             for s, r in zip(stats, readies, strict=True)]
    try:
        await asyncio.wait_for(asyncio.gather(*(r.wait() for r in readies)), 30)
        await asyncio.sleep(warmup)
        state0 = await asyncio.to_thread(get_json, base_url + "/api/state")
        cpu0, rss0, wall0 = proc_cpu_s(pid), proc_rss_mb(pid), time.monotonic()
        window.start, window.end = wall0, wall0 + seconds
        await asyncio.sleep(seconds)
        cpu1, rss1, wall1 = proc_cpu_s(pid), proc_rss_mb(pid), time.monotonic()
        state = await asyncio.to_thread(get_json, base_url + "/api/state")
    finally:
        stop_event.set()
        await asyncio.gather(*tasks, return_exceptions=True)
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
    }


def main(argv: list[str] | None = None) -> int:
    """Run the benchmark and print one line of figures per load level."""
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--clients", default="1,10,50", help="comma-separated N (default 1,10,50)")
    parser.add_argument("--stalled", type=int, default=3, help="stalled clients for the whole run")
    parser.add_argument("--seconds", type=float, default=10.0, help="measurement window, s")
    parser.add_argument("--baseline", type=float, default=5.0,
                        help="seconds of an empty 50 Hz sleeper measured first (0: skip)")
    parser.add_argument("--warmup", type=float, default=1.0, help="settling time per level, s")
    args = parser.parse_args(argv)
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
            print(f"{'N':>3} {'conn':>5} {'fps min':>8} {'fps med':>8} {'msg/s':>6} "
                  f"{'lat p50':>8} {'lat p99':>8} {'late p99':>9} {'CPU %':>6} "
                  f"{'RSS0 MB':>8} {'RSS1 MB':>8} {'dropped':>8} {'skipped':>8}")
            for n in levels:
                r = asyncio.run(run_phase(base_url, proc.pid, n, args.seconds, args.warmup))
                print(f"{n:>3} {r['connected']:>5} {r['fps_min']:>8.1f} {r['fps_median']:>8.1f} "
                      f"{r['msg_per_s_max']:>6.1f} {r['latency_p50_ms']:>6.2f}ms "
                      f"{r['latency_p99_ms']:>6.2f}ms {r['lateness_p99_ms']:>7.2f}ms "
                      f"{r['cpu_pct']:>6.1f} {r['rss_start_mb']:>8.1f} {r['rss_end_mb']:>8.1f} "
                      f"{r['dropped']:>8d} {r['skipped_ticks']:>8d}", flush=True)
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
