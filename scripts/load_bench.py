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
* (classroom) the time the server's threads waited for a CPU (``/proc/PID/task/*/schedstat``);
* the server's CPU % over the window, its CPU time per frames message received (``us/msg``), and
  its RSS at the window's start and end (``/proc/PID/stat``, ``/proc/PID/status``; Linux only);
* the machine's own noise: the tick lateness p99 of an empty 50 Hz loop in a process of its own,
  run during the same window (on a shared machine the server's lateness can be no better).

Targets (the issue's): 50 clients each >= 48 frames/s, latency p99 <= 20 ms, tick lateness p99 <= 5
ms, RSS flat with the stalled clients.

Every client is the same coroutine (:func:`client`; the controller is one with the token). The
clients run on uvloop when it is installed (the cheapest loop for a load generator, whose CPU is
taken from the server it measures) and take the receive time before parsing. The server runs on
asyncio's own loop (see ``app.server.uvicorn_config``); so does the noise probe.

Two more modes (issue 10):

* ``--classroom``: the server in token mode; 200 viewers (no token) plus the stalled clients, and
  one controller (with the token) that changes ``noise_deg`` over its websocket every 0.5 s and
  times how long until the ``params`` broadcast shows the change. Targets: every viewer >= 48
  frames/s, latency p99 <= 20 ms, tick lateness p99 <= 5 ms, each change applied within 100 ms.
* ``--classroom --pin``: the same, measured a second time with every thread of the server on the
  last CPU and this process (the clients) on the others (``os.sched_setaffinity``, see
  :func:`pin`; the noise probe then runs on the server's CPU), printed beside the co-located
  figures. Co-located, the 200 clients' CPU competes with the server's, which a real classroom
  (each viewer on its own machine) never does; pinned is closer to that, though not a network.
* ``--soak``: speed x10 with 10 clients for ``--soak-seconds`` (default 300: 50 simulated
  minutes); RSS is sampled every 5 s and compared from the moment the 10-minute history buffer is
  full (30,000 frames, one simulated minute per 6 s at x10) to the end; the real-time factor is
  measured from the simulated time. Targets: RSS growth <= 5 MB, real-time factor 10 +- 2 %.

Three more (issue 19), each printing figures, never asserting them:

* ``--flood``: token mode; a controller sends ``--flood-messages`` (default 10,000) valid ``set``
  messages as fast as it can (``physics_substeps`` at its maximum, the noise changing), while an
  observer counts the rows it receives in each second and the server's skipped ticks; printed:
  the observer's rows per second (each second of the flood and the two after), the skipped
  ticks, the controller's refused messages.
* ``--warm-start``: ``tetherlab serve`` started ``--starts`` times (default 8) with numba's cache
  warm, each timed from the process start to a healthy ``/api/health``; the median printed, and
  the time of ``python -c "import app.main"`` alone.
* ``--viser-pages``: 100 loads of ``/viser/`` (4 at a time) during the run; the real-time factor
  (simulated seconds per wall second) and the skipped ticks over those loads.

Usage::

    .venv/bin/python scripts/load_bench.py [--clients 1,10,50] [--stalled 3] [--seconds 10]
    .venv/bin/python scripts/load_bench.py --classroom [--viewers 200] [--seconds 10] [--pin]
    .venv/bin/python scripts/load_bench.py --soak [--soak-seconds 300]
    .venv/bin/python scripts/load_bench.py --flood [--flood-messages 10000]
    .venv/bin/python scripts/load_bench.py --warm-start [--starts 8]
    .venv/bin/python scripts/load_bench.py --viser-pages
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
from collections.abc import Coroutine, Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, TypeVar

import orjson
from websockets.asyncio.client import ClientConnection, connect

CLK_TCK = os.sysconf("SC_CLK_TCK")
T = TypeVar("T")


@dataclass
class ClientStats:
    """What one client saw inside the measurement window."""

    frames: int = 0
    messages: int = 0
    latencies_s: list[float] = field(default_factory=list)
    #: The controller's change waiting for its ``params`` broadcast: (value, monotonic send time).
    change: tuple[float, float] | None = None
    #: Send-to-broadcast delays of the controller's changes.
    change_delays_s: list[float] = field(default_factory=list)


@dataclass
class Window:
    """The measurement window, shared by the clients."""

    start: float = float("inf")
    end: float = float("inf")

    def __contains__(self, mono: float) -> bool:
        return self.start <= mono < self.end


def proc_cpu_s(pid: int) -> float:
    """User + system CPU seconds of ``pid`` so far."""
    with open(f"/proc/{pid}/stat", encoding="ascii") as fh:
        fields = fh.read().rsplit(")", 1)[1].split()
    return (int(fields[11]) + int(fields[12])) / CLK_TCK


def proc_runqueue_s(pid: int) -> float:
    """Seconds the threads of ``pid`` have waited on a run queue so far, ready but not given a
    CPU (``/proc/PID/task/*/schedstat``): how much the rest of the machine held the server up."""
    total = 0
    for tid in os.listdir(f"/proc/{pid}/task"):
        with contextlib.suppress(FileNotFoundError), \
                open(f"/proc/{pid}/task/{tid}/schedstat", encoding="ascii") as fh:
            total += int(fh.read().split()[1])
    return total / 1e9


def proc_rss_mb(pid: int) -> float:
    """Resident set size of ``pid``, MiB."""
    with open(f"/proc/{pid}/status", encoding="ascii") as fh:
        for line in fh:
            if line.startswith("VmRSS:"):
                return int(line.split()[1]) / 1024
    return float("nan")


def get_json(url: str, timeout_s: float = 10.0) -> dict:
    """GET ``url`` and decode its JSON."""
    with urllib.request.urlopen(url, timeout=timeout_s) as resp:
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


async def client(url: str, stats: ClientStats, window: Window, ready: asyncio.Event,
                 stop_event: asyncio.Event, token: str | None = None) -> None:
    """One websocket client until ``stop_event``: counts the frames and latencies of the
    messages received inside the window. With ``token`` it is the controller: it also changes
    ``noise_deg`` every 0.5 s inside the window and times each change until its ``params``
    broadcast comes back."""
    headers = {"Authorization": f"Bearer {token}"} if token else None
    async with connect(url, max_queue=None, open_timeout=30, additional_headers=headers) as ws:
        hello = orjson.loads(await ws.recv())
        if token and not hello["access"]["control"]:
            raise RuntimeError("the controller was not given control")
        ready.set()
        tasks = [asyncio.create_task(_read(ws, stats, window))]
        if token:
            tasks.append(asyncio.create_task(_change(ws, stats, window)))
        stopped = asyncio.create_task(stop_event.wait())
        # One wait for the whole run, not one per message: the readers of 200 clients share
        # this process, and what they cost is latency they would measure.
        done, _ = await asyncio.wait([*tasks, stopped], return_when=asyncio.FIRST_COMPLETED)
        for task in (*tasks, stopped):
            task.cancel()
        for task in done:
            if task is not stopped and task.exception() is not None:
                raise task.exception()  # type: ignore[misc]


async def _read(ws: ClientConnection, stats: ClientStats, window: Window) -> None:
    async for text in ws:
        now = time.time()  # first: the parse below is the client's time, not the server's
        if time.monotonic() not in window and stats.change is None:
            continue
        msg = orjson.loads(text)
        kind = msg["type"]
        if kind == "frames":
            if time.monotonic() in window:
                stats.frames += len(msg["rows"])
                stats.messages += 1
                stats.latencies_s.append(now - msg["sent_wall_s"])
        elif kind == "error":
            raise RuntimeError(f"refused: {msg['error']}")
        elif kind == "params" and stats.change is not None \
                and msg["params"]["noise_deg"] == stats.change[0]:
            stats.change_delays_s.append(time.monotonic() - stats.change[1])
            stats.change = None


async def _change(ws: ClientConnection, stats: ClientStats, window: Window) -> None:
    k = 0
    while True:
        await asyncio.sleep(0.5)
        if time.monotonic() not in window or stats.change is not None:
            continue  # outside the window, or the last change is not back yet
        k += 1
        value = 0.5 + 0.01 * (k % 50)
        stats.change = (value, time.monotonic())
        await ws.send(orjson.dumps({"type": "set", "params": {"noise_deg": value}}).decode())


async def sleeper_lateness(seconds: float, start: float, period_s: float = 0.02) -> list[float]:
    """Lateness of an empty absolute-deadline sleeper in this process for ``seconds`` from
    ``start`` (``time.monotonic``, which Linux shares between processes): the machine's timer
    noise."""
    out: list[float] = []
    for k in range(1, round(seconds / period_s) + 1):
        deadline = start + k * period_s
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


def start_clients(url: str, n: int, window: Window, stop_event: asyncio.Event,
                  token: str | None = None) -> tuple[list[ClientStats], list[asyncio.Event],
                                                     list[asyncio.Task[None]]]:
    """Start ``n`` clients (plus the controller with ``token``); its stats come last."""
    stats = [ClientStats() for _ in range(n + (token is not None))]
    readies = [asyncio.Event() for _ in stats]
    tokens = [None] * n + ([token] if token is not None else [])

    async def arrive(i: int) -> None:
        await asyncio.sleep(0.005 * i)  # a classroom arrives over a second, not in one burst
        await client(url, stats[i], window, readies[i], stop_event, tokens[i])

    return stats, readies, [asyncio.create_task(arrive(i)) for i in range(len(stats))]


async def start_noise_probe(seconds: float, cpu: int | None = None) -> asyncio.subprocess.Process:
    """Start the machine-noise probe: an empty 50 Hz loop in a process of its own (on ``cpu`` if
    given), which measures its tick lateness for ``seconds`` from the start it is sent (see
    :func:`noise_from`): what this machine does to any real-time loop meanwhile (the server's
    lateness can be no better).

    It is started before the clients connect, well before the window: its start (a fork of this
    process and a Python start-up) stalled the 200 clients' reading by up to 100 ms, which they
    measured as latency of the server.
    """
    where = [] if cpu is None else ["--sleeper-cpu", str(cpu)]
    return await asyncio.create_subprocess_exec(
        sys.executable, __file__, "--sleeper", str(seconds), *where,
        stdin=asyncio.subprocess.PIPE, stdout=asyncio.subprocess.PIPE)


async def noise_from(probe: asyncio.subprocess.Process, start: float) -> list[float]:
    """Send the probe its start (``time.monotonic``) and wait for its lateness samples."""
    out, _ = await probe.communicate(f"{start!r}\n".encode())
    return orjson.loads(out)


async def run_phase(base_url: str, pid: int, n_clients: int, seconds: float,
                    warmup: float, token: str | None = None,
                    noise_cpu: int | None = None) -> dict[str, float]:
    """Measure one load level (the stalled clients are already connected); returns the figures.

    With ``token``, one more client holds it and times its changes (``change_*`` figures). An
    empty 50 Hz loop in its own process runs during the window (``noise_*``), on ``noise_cpu``
    if given.
    """
    window = Window()
    stop_event = asyncio.Event()
    probe = await start_noise_probe(seconds, noise_cpu)
    noise_probe: asyncio.Task[list[float]] | None = None
    stats, readies, tasks = start_clients(ws_url(base_url), n_clients, window, stop_event, token)
    try:
        await asyncio.wait_for(asyncio.gather(*(r.wait() for r in readies)), 60)
        await asyncio.sleep(warmup)
        state0 = await asyncio.to_thread(get_json, base_url + "/api/state")
        cpu0, rss0, wall0 = proc_cpu_s(pid), proc_rss_mb(pid), time.monotonic()
        waited0 = proc_runqueue_s(pid)
        window.start, window.end = wall0, wall0 + seconds
        noise_probe = asyncio.create_task(noise_from(probe, wall0))
        await asyncio.sleep(seconds)
        cpu1, rss1, wall1 = proc_cpu_s(pid), proc_rss_mb(pid), time.monotonic()
        waited1 = proc_runqueue_s(pid)
        state = await asyncio.to_thread(get_json, base_url + "/api/state")
        noise = await noise_probe
    finally:
        stop_event.set()
        if noise_probe is None:  # the window was never reached: the probe waits for nothing
            probe.kill()
            await probe.wait()
        results = await asyncio.gather(*tasks, return_exceptions=True)
    errors = [r for r in results if isinstance(r, BaseException)]
    if errors:
        print(f"  {len(errors)} client(s) failed, first: {errors[0]!r}", flush=True)
    viewers, delays = stats[:n_clients], [d for s in stats for d in s.change_delays_s]
    rates = [s.frames / seconds for s in viewers]
    latencies = [x for s in viewers for x in s.latencies_s]
    return {
        "clients": n_clients,
        "connected": state["clients"],
        "fps_min": min(rates),
        "fps_median": statistics.median(rates),
        "msg_per_s_max": max(s.messages for s in viewers) / seconds,
        "latency_p50_ms": 1e3 * percentile(latencies, 0.50),
        "latency_p99_ms": 1e3 * percentile(latencies, 0.99),
        "lateness_p99_ms": state["lateness_p99_ms"],
        "noise_p99_ms": 1e3 * percentile(noise, 0.99),
        "rtf": state["rtf"],
        "cpu_pct": 100.0 * (cpu1 - cpu0) / (wall1 - wall0),
        # Time the server's threads were ready to run but waited for a CPU (summed over them).
        "runqueue_pct": 100.0 * (waited1 - waited0) / (wall1 - wall0),
        # The server's CPU per frames message a client received: what one more client costs,
        # much less sensitive than the timings to what else the machine runs.
        "cpu_us_per_msg": 1e6 * (cpu1 - cpu0) / max(1, sum(s.messages for s in viewers)),
        "rss_start_mb": rss0,
        "rss_end_mb": rss1,
        "dropped": state["dropped"] - state0["dropped"],
        "skipped_ticks": state["skipped_ticks"] - state0["skipped_ticks"],
        "changes": len(delays),
        "change_p50_ms": 1e3 * percentile(delays, 0.5),
        "change_max_ms": 1e3 * max(delays) if delays else float("nan"),
    }


def ws_url(base_url: str) -> str:
    """The websocket address of the server at ``base_url``."""
    return base_url.replace("http://", "ws://") + "/ws"


def print_header() -> None:
    """Column titles of :func:`print_row`."""
    print(f"{'N':>3} {'conn':>5} {'fps min':>8} {'fps med':>8} {'msg/s':>6} "
          f"{'lat p50':>8} {'lat p99':>8} {'late p99':>9} {'noise':>8} {'CPU %':>6} {'us/msg':>6} "
          f"{'RSS0 MB':>8} {'RSS1 MB':>8} {'dropped':>8} {'skipped':>8}")


def print_row(n: int, r: dict[str, float]) -> None:
    """One line of figures of :func:`run_phase`."""
    print(f"{n:>3} {r['connected']:>5} {r['fps_min']:>8.1f} {r['fps_median']:>8.1f} "
          f"{r['msg_per_s_max']:>6.1f} {r['latency_p50_ms']:>6.2f}ms "
          f"{r['latency_p99_ms']:>6.2f}ms {r['lateness_p99_ms']:>7.2f}ms "
          f"{r['noise_p99_ms']:>6.2f}ms {r['cpu_pct']:>6.1f} {r['cpu_us_per_msg']:>6.1f} "
          f"{r['rss_start_mb']:>8.1f} "
          f"{r['rss_end_mb']:>8.1f} {r['dropped']:>8d} {r['skipped_ticks']:>8d}", flush=True)


@contextlib.contextmanager
def served(name: str, env: dict[str, str] | None = None,
           auth: dict[str, str] | None = None) -> Iterator[tuple[int, str]]:
    """The real server, started on a free port, at the paper preset and running: (pid, URL)."""
    # Imported here, not at the top: the noise probe runs this file too, and must start fast.
    from app.server import free_port, spawn, stop, wait_healthy

    port = free_port()
    base_url = f"http://127.0.0.1:{port}"
    log_path = Path(tempfile.gettempdir()) / f"tetherlab-{name}-{port}.log"
    with log_path.open("wb") as log_file:
        proc = spawn(port, log_file=log_file, env=env)
        try:
            wait_healthy(base_url, proc, timeout_s=120.0)  # a busy machine starts slowly
            post_json(base_url + "/api/preset", {"name": "paper"}, auth)
            post_json(base_url + "/api/control", {"action": "start"}, auth)
            print(f"{name}: server pid {proc.pid} at {base_url} (log: {log_path}); "
                  f"{os.cpu_count()} CPUs, load average {os.getloadavg()[0]:.2f}", flush=True)
            yield proc.pid, base_url
        finally:
            stop(proc)


def pin(server_pid: int) -> tuple[int, set[int]]:
    """Put every thread of the server on the last CPU and every thread of this process (the
    clients) on the others; returns (server CPU, client CPUs). Threads started later inherit."""
    cpus = sorted(os.sched_getaffinity(0))
    if len(cpus) < 2:
        raise SystemExit("--pin needs at least 2 CPUs")
    server_cpu, client_cpus = cpus[-1], set(cpus[:-1])
    for pid, where in ((server_pid, {server_cpu}), (os.getpid(), client_cpus)):
        for tid in os.listdir(f"/proc/{pid}/task"):
            with contextlib.suppress(ProcessLookupError):
                os.sched_setaffinity(int(tid), where)
    return server_cpu, client_cpus


@contextlib.contextmanager
def stalled_clients(base_url: str, n: int) -> Iterator[None]:
    """``n`` stalled websocket clients for the duration of the block."""
    port = int(base_url.rsplit(":", 1)[1])
    socks = [open_stalled("127.0.0.1", port) for _ in range(n)]
    try:
        yield
    finally:
        for sock in socks:
            with contextlib.suppress(OSError):
                sock.close()


def levels(args: argparse.Namespace) -> int:
    """N reading clients for each N of ``--clients``, with the stalled ones; figures printed."""
    with served("load-bench") as (pid, base_url):
        post_json(base_url + "/api/params", {"_method": "PATCH", "speed": 1})
        with stalled_clients(base_url, args.stalled):
            print(f"{args.stalled} stalled clients connected for the whole run (handshake, then "
                  "never read); 'dropped' and 'skipped' count within each window; 'noise': "
                  "lateness p99 of an empty 50 Hz loop in its own process meanwhile")
            print_header()
            for n in (int(x) for x in args.clients.split(",") if x.strip()):
                r = run(run_phase(base_url, pid, n, args.seconds, args.warmup))
                print_row(n, r)
        health = get_json(base_url + "/api/health")
        print(f"server still healthy: {health['status'] == 'ok'} "
              f"(load average now {os.getloadavg()[0]:.2f})")
    return 0


def classroom(args: argparse.Namespace) -> int:
    """200 viewers + 1 controller + the stalled clients, token mode; figures printed."""
    env = {"TETHERLAB_TOKEN": CLASSROOM_TOKEN,
           # the stalled clients are viewers too: room for all of them
           "TETHERLAB_MAX_VIEWERS": str(args.viewers + args.stalled + 10)}
    auth = {"Authorization": f"Bearer {CLASSROOM_TOKEN}"}
    with served("classroom", env, auth) as (pid, base_url), \
            stalled_clients(base_url, args.stalled):
        print(f"token mode: {args.viewers} viewers + 1 controller + {args.stalled} stalled "
              f"clients, {args.seconds:g} s window")
        print_header()
        r = run(run_phase(base_url, pid, args.viewers, args.seconds, max(args.warmup, 3.0),
                          token=CLASSROOM_TOKEN))
        print_row(args.viewers, r)
        report_classroom("co-located (clients and server share the CPUs)", r)
        if args.pin:
            server_cpu, client_cpus = pin(pid)
            print(f"pinned: the server on CPU {server_cpu}, the clients on CPU "
                  f"{','.join(map(str, sorted(client_cpus)))}, the noise probe on the server's")
            print_header()
            r = run(run_phase(base_url, pid, args.viewers, args.seconds, max(args.warmup, 3.0),
                              token=CLASSROOM_TOKEN, noise_cpu=server_cpu))
            print_row(args.viewers, r)
            report_classroom("pinned (the server on a core of its own)", r)
    return 0


def report_classroom(label: str, r: dict[str, float]) -> None:
    """The controller's figures of a classroom run and whether the targets were met."""
    print(f"{label}: controller: {r['changes']} changes, applied (broadcast back) after "
          f"p50 {r['change_p50_ms']:.1f} ms, max {r['change_max_ms']:.1f} ms")
    ok = (r["fps_min"] >= 48 and r["latency_p99_ms"] <= 20 and r["lateness_p99_ms"] <= 5
          and r["change_max_ms"] <= 100)
    print(f"targets (fps >= 48, latency p99 <= 20 ms, lateness p99 <= 5 ms, "
          f"changes <= 100 ms): {'met' if ok else 'NOT met'}; an empty 50 Hz loop saw "
          f"lateness p99 {r['noise_p99_ms']:.2f} ms meanwhile; the server's threads waited "
          f"for a CPU {r['runqueue_pct']:.0f} % of the window")


def soak(args: argparse.Namespace) -> int:
    """Speed x10 with 10 clients for ``--soak-seconds``: RSS growth and real-time factor."""
    with served("soak") as (pid, base_url):
        post_json(base_url + "/api/params", {"_method": "PATCH", "speed": 10})
        print(f"speed x10, {args.soak_clients} clients, {args.soak_seconds:g} s")

        async def sample() -> list[tuple[float, float, float, int]]:
            stop_event = asyncio.Event()
            _, _, clients = start_clients(ws_url(base_url), args.soak_clients,
                                          Window(start=0.0), stop_event)
            samples: list[tuple[float, float, float, int]] = []
            end = time.monotonic() + args.soak_seconds
            while (now := time.monotonic()) < end:
                state = await asyncio.to_thread(get_json, base_url + "/api/state")
                samples.append((now, state["t_s"], proc_rss_mb(pid), state["frames"]))
                await asyncio.sleep(5.0)
            stop_event.set()
            await asyncio.gather(*clients, return_exceptions=True)
            return samples

        samples = run(sample())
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
    return 0


FLOOD_TOKEN = "load-bench-flood-token"


def flood(args: argparse.Namespace) -> int:
    """A controller's flood of valid ``set`` messages; an observer's rows per second printed."""
    auth = {"Authorization": f"Bearer {FLOOD_TOKEN}"}
    env = {"TETHERLAB_TOKEN": FLOOD_TOKEN, "TETHERLAB_VISER": "0"}
    with served("flood", env, auth) as (_, base_url):
        spec = get_json(base_url + "/api/spec")
        top = next(p for p in spec if p["name"] == "physics_substeps")["max"]
        url = ws_url(base_url)

        async def scenario() -> tuple[list[int], int, float, int, int]:
            async with connect(url, max_queue=None) as observer, \
                    connect(url, max_queue=None, additional_headers=auth) as controller:
                per_second: dict[int, int] = {}
                t0 = time.monotonic()

                async def observe() -> None:
                    async for raw in observer:
                        msg = orjson.loads(raw)
                        if msg.get("type") == "frames":
                            second = int(time.monotonic() - t0)
                            per_second[second] = per_second.get(second, 0) + len(msg["rows"])

                async def refusals() -> int:
                    n = 0
                    with contextlib.suppress(TimeoutError):
                        async for raw in controller:
                            msg = orjson.loads(raw)
                            if msg.get("type") == "error":
                                head = msg["error"].split(" ", 1)[0]
                                n += int(head) if head.isdigit() else 1
                    return n

                watcher = asyncio.create_task(observe())
                counter = asyncio.create_task(refusals())
                await asyncio.sleep(1.0)
                skipped0 = get_json(base_url + "/api/state")["skipped_ticks"]
                f0 = time.monotonic()
                for i in range(args.flood_messages):
                    await controller.send(orjson.dumps({"type": "set", "params": {
                        "physics_substeps": top, "noise_deg": 0.1 + (i % 50) * 0.01}}).decode())
                    if i % 200 == 0:
                        await asyncio.sleep(0)
                sent_s = time.monotonic() - f0
                await asyncio.sleep(3.0)
                # A stalled loop answers late: wait for it rather than fail.
                state = await asyncio.to_thread(get_json, base_url + "/api/state", 120.0)
                skipped = state["skipped_ticks"] - skipped0
                first, last = int(f0 - t0), int(time.monotonic() - t0)
                watcher.cancel()
                await controller.close()
                refused = await counter
                rows = [per_second.get(s, 0) for s in range(first, last)]
                return rows, skipped, sent_s, refused, top

        rows, skipped, sent_s, refused, top = run(scenario())
        print(f"flood: {args.flood_messages} set messages (physics_substeps = {top}) sent in "
              f"{sent_s:.1f} s; {refused} refused by the rate limit")
        print(f"observer rows per second, from the flood's start: {rows}")
        print(f"skipped ticks during the flood and 3 s after: {skipped}")
    return 0


def warm_start(args: argparse.Namespace) -> int:
    """Time ``tetherlab serve`` to a healthy /api/health, ``--starts`` times; medians printed."""
    import subprocess

    from app.server import REPO_ROOT, free_port, spawn, stop, wait_healthy

    imports = []
    for _ in range(args.starts):
        t0 = time.perf_counter()
        subprocess.run([sys.executable, "-c", "import app.main"], cwd=REPO_ROOT, check=True)
        imports.append(time.perf_counter() - t0)
    times = []
    for _ in range(args.starts):
        port = free_port()
        t0 = time.perf_counter()
        proc = spawn(port)
        try:
            wait_healthy(f"http://127.0.0.1:{port}", proc, timeout_s=120.0)
            times.append(time.perf_counter() - t0)
        finally:
            stop(proc)
    print(f"python -c 'import app.main': median {statistics.median(imports):.2f} s "
          f"(min {min(imports):.2f}, max {max(imports):.2f}) over {args.starts}")
    print(f"tetherlab serve to a healthy /api/health: median {statistics.median(times):.2f} s "
          f"(min {min(times):.2f}, max {max(times):.2f}) over {args.starts}; "
          f"load average {os.getloadavg()[0]:.2f}")
    return 0


def viser_pages(args: argparse.Namespace) -> int:
    """100 loads of /viser/ during the run: the real-time factor and skipped ticks printed."""
    from concurrent.futures import ThreadPoolExecutor

    with served("viser-pages") as (_, base_url):
        urllib.request.urlopen(base_url + "/viser/", timeout=30).read()  # the one upstream fetch
        before = get_json(base_url + "/api/state")
        w0 = time.monotonic()

        def load(_: int) -> int:
            req = urllib.request.Request(base_url + "/viser/",
                                         headers={"Accept-Encoding": "gzip"})
            with urllib.request.urlopen(req, timeout=30) as resp:
                resp.read()
                return resp.status

        with ThreadPoolExecutor(4) as pool:
            codes = list(pool.map(load, range(100)))
        wall = time.monotonic() - w0
        after = get_json(base_url + "/api/state")
        factor = (after["t_s"] - before["t_s"]) / wall
        print(f"viser pages: {codes.count(200)} of 100 loads answered 200 in {wall:.1f} s; "
              f"real-time factor {factor:.3f}; skipped ticks "
              f"{after['skipped_ticks'] - before['skipped_ticks']}; "
              f"lateness p99 {after['lateness_p99_ms']:.1f} ms")
    return 0


def run(coro: Coroutine[Any, Any, T]) -> T:
    """Run ``coro`` on uvloop when it is installed: the clients' own loop costs this machine's
    CPU, which the server under test shares."""
    try:
        import uvloop
    except ImportError:
        return asyncio.run(coro)
    with asyncio.Runner(loop_factory=uvloop.new_event_loop) as runner:
        return runner.run(coro)


def main(argv: list[str] | None = None) -> int:
    """Run the benchmark and print one line of figures per load level."""
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--clients", default="1,10,50", help="comma-separated N (default 1,10,50)")
    parser.add_argument("--stalled", type=int, default=3, help="stalled clients for the whole run")
    parser.add_argument("--seconds", type=float, default=10.0, help="measurement window, s")
    parser.add_argument("--warmup", type=float, default=1.0, help="settling time per level, s")
    parser.add_argument("--classroom", action="store_true",
                        help="token mode: --viewers viewers + 1 controller + the stalled clients")
    parser.add_argument("--viewers", type=int, default=200, help="viewers of --classroom")
    parser.add_argument("--pin", action="store_true",
                        help="--classroom: measure again with the server on a CPU of its own")
    parser.add_argument("--soak", action="store_true", help="speed x10 soak (RSS, real-time factor)")
    parser.add_argument("--soak-seconds", type=float, default=300.0, help="soak duration, s")
    parser.add_argument("--soak-clients", type=int, default=10, help="soak clients")
    parser.add_argument("--flood", action="store_true",
                        help="a controller's flood of set messages; an observer's rows/s")
    parser.add_argument("--flood-messages", type=int, default=10_000, help="messages of --flood")
    parser.add_argument("--warm-start", action="store_true",
                        help="time tetherlab serve to a healthy /api/health (warm cache)")
    parser.add_argument("--starts", type=int, default=8, help="starts of --warm-start")
    parser.add_argument("--viser-pages", action="store_true",
                        help="100 loads of /viser/: real-time factor and skipped ticks")
    parser.add_argument("--sleeper", type=float, default=0.0, help=argparse.SUPPRESS)
    parser.add_argument("--sleeper-cpu", type=int, default=None, help=argparse.SUPPRESS)
    args = parser.parse_args(argv)
    if args.sleeper:  # the machine-noise probe: lateness samples as JSON on stdout
        if args.sleeper_cpu is not None:
            os.sched_setaffinity(0, {args.sleeper_cpu})
        # On asyncio's loop, as the server's runs.
        start = float(sys.stdin.readline())  # sent when the window opens
        sys.stdout.write(orjson.dumps(asyncio.run(sleeper_lateness(args.sleeper, start))).decode())
        return 0
    if args.classroom:
        return classroom(args)
    if args.soak:
        return soak(args)
    if args.flood:
        return flood(args)
    if args.warm_start:
        return warm_start(args)
    if args.viser_pages:
        return viser_pages(args)
    return levels(args)


if __name__ == "__main__":
    sys.exit(main())
