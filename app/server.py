"""Run the dashboard server: ``serve(host, port)``, as ``tetherlab serve`` does.

Also helpers to run the real server in a subprocess on a free loopback port, used by the test
fixture ``live_server`` and ``scripts/load_bench.py``.
"""

from __future__ import annotations

import contextlib
import logging
import os
import re
import socket
import subprocess
import sys
import threading
import time
import urllib.error
import urllib.request
from pathlib import Path
from typing import IO, Any

import uvicorn
from uvicorn.protocols.http.httptools_impl import HttpToolsProtocol

from .main import create_app
from .settings import RateLimitedLog, Settings, with_token

log = logging.getLogger(__name__)

#: Largest websocket message uvicorn accepts at all; messages above 64 KiB and up to this get an
#: ``error`` reply (the connection stays open), larger ones close the connection (code 1009).
WS_MAX_SIZE: int = 1024 * 1024
REPO_ROOT: Path = Path(__file__).resolve().parent.parent
#: A request's line and headers must arrive within this many seconds of its first byte (or of
#: the connection); slower clients are closed (a stalled ``Content-Length`` upload is the ASGI
#: side's: :data:`app.main.BODY_TIMEOUT_S`).
HEADER_TIMEOUT_S: float = 5.0
#: An idle keep-alive connection is closed after this many seconds.
KEEP_ALIVE_S: float = 5.0
#: Largest request line plus headers accepted, bytes (h11's limit; httptools has its own).
MAX_HEADER_BYTES: int = 32 * 1024

_timeouts_log = RateLimitedLog(log)


class GuardedHttpToolsProtocol(HttpToolsProtocol):
    """uvicorn's httptools protocol with a deadline on request headers.

    uvicorn bounds the idle time between requests (``timeout_keep_alive``) but not the time a
    client may take to send a request's headers; one that trickles them (or sends none after
    connecting) would hold its socket forever. Here the headers must be complete
    :data:`HEADER_TIMEOUT_S` after the connection or the request's first byte, else the connection
    is closed (a 408 if nothing was answered yet).
    """

    header_timeout_s: float = HEADER_TIMEOUT_S

    def connection_made(self, transport):  # type: ignore[no-untyped-def]
        super().connection_made(transport)
        self._head_timer = None
        self._arm_head_timer()

    def _arm_head_timer(self) -> None:
        self._cancel_head_timer()
        self._head_timer = self.loop.call_later(self.header_timeout_s, self._head_timeout)

    def _cancel_head_timer(self) -> None:
        timer = getattr(self, "_head_timer", None)
        if timer is not None:
            timer.cancel()
            self._head_timer = None

    def _head_timeout(self) -> None:
        self._head_timer = None
        if self.transport.is_closing():
            return
        _timeouts_log.warn("header-timeout", "closed a connection whose request headers did "
                           "not arrive within %g s", self.header_timeout_s)
        if self.cycle is None or self.cycle.response_complete:
            body = b'{"detail":[{"loc":["header"],"msg":"headers: not received in time",' \
                   b'"type":"timeout"}]}'
            self.transport.write(b"HTTP/1.1 408 Request Timeout\r\ncontent-type: "
                                 b"application/json\r\ncontent-length: "
                                 + str(len(body)).encode() + b"\r\nconnection: close\r\n\r\n"
                                 + body)
        self.transport.close()

    def on_message_begin(self) -> None:
        super().on_message_begin()
        if getattr(self, "_head_timer", None) is None:
            self._arm_head_timer()

    def on_headers_complete(self) -> None:
        self._cancel_head_timer()
        super().on_headers_complete()

    def on_response_complete(self) -> None:
        super().on_response_complete()
        self._cancel_head_timer()  # the keep-alive timer takes over until the next request

    def connection_lost(self, exc: Exception | None) -> None:
        self._cancel_head_timer()
        super().connection_lost(exc)


def uvicorn_config(app: object, host: str, port: int, **kwargs: object) -> uvicorn.Config:
    """The uvicorn configuration of the live server (limits and timeouts included)."""
    return uvicorn.Config(
        app,  # type: ignore[arg-type]
        host=host,
        port=port,
        http=GuardedHttpToolsProtocol,
        ws="websockets-sansio",
        # asyncio's own loop, not uvloop: with 200 websocket clients uvloop ran the 50 Hz
        # loop's timer 10-13 ms late at the 99th percentile (the timer callback itself fired
        # late while the thread had CPU to spare), the asyncio loop 2-3 ms, for about 10 % more
        # CPU per message (scripts/load_bench.py --classroom).
        loop="asyncio",
        ws_max_size=WS_MAX_SIZE,
        # Compressing per client would undo "encode once, send the same text to all".
        ws_per_message_deflate=False,
        timeout_keep_alive=int(KEEP_ALIVE_S),
        h11_max_incomplete_event_size=MAX_HEADER_BYTES,
        log_level="info",
        lifespan="on",
        **kwargs,  # type: ignore[arg-type]
    )


_TOKEN_IN_QUERY = re.compile(r"([?&]token=)[^&\s\"]*")


def redact_token(text: str) -> str:
    """``...?token=<secret>&x`` -> ``...?token=***&x`` (for logs)."""
    return _TOKEN_IN_QUERY.sub(r"\1***", text)


class RedactTokenFilter(logging.Filter):
    """Keeps ``?token=`` values out of uvicorn's logs (their arguments include the path)."""

    def filter(self, record: logging.LogRecord) -> bool:
        if isinstance(record.args, tuple) and any(
                isinstance(a, str) and "token=" in a for a in record.args):
            record.args = tuple(redact_token(a) if isinstance(a, str) else a
                                for a in record.args)
        return True


def display_url(host: str, port: int) -> str:
    """``http://host:port/`` with IPv6 addresses in brackets."""
    shown = f"[{host}]" if ":" in host and not host.startswith("[") else host
    return f"http://{shown}:{port}/"


def _bind(host: str, port: int) -> socket.socket:
    """A listening-ready TCP socket bound to ``host:port`` (port 0: the OS picks one)."""
    family = socket.AF_INET6 if ":" in host else socket.AF_INET
    sock = socket.socket(family, socket.SOCK_STREAM)
    sock.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
    try:
        sock.bind((host.strip("[]"), port))
    except OSError:
        sock.close()
        raise
    sock.set_inheritable(True)
    return sock


def access_lines(settings: Settings, url: str, generated: bool) -> list[str]:
    """What ``serve`` prints about control: who may control and, if generated, the token."""
    if not settings.token:
        return ["control: open to every client (loopback, TETHERLAB_TOKEN not set)"]
    if generated:
        return [f"control token: {settings.token}",
                f"open {url}?token={settings.token} once to control from a browser "
                "(without it: read-only viewer)"]
    return ["control token: from TETHERLAB_TOKEN (send it as Authorization: Bearer, "
            "X-Tetherlab-Token, or open the page once with ?token=...; without it: read-only "
            "viewer)"]


def serve(host: str = "127.0.0.1", port: int = 8000) -> None:
    """Run the dashboard server in the foreground until interrupted.

    On a host that is not a loopback address, control needs a token: ``TETHERLAB_TOKEN``, or a
    generated one printed here. ``TETHERLAB_TOKEN`` set explicitly is required on loopback too.

    Parameters
    ----------
    host : str
        Interface to bind; the loopback interface by default.
    port : int
        TCP port; 0 picks a free one (the printed address shows which).
    """
    settings, generated = with_token(Settings(host=host, port=port))
    if settings.exposed:
        log.warning("binding %s: the dashboard is reachable from other machines; control "
                    "needs the lab token", host)
    try:
        sock = _bind(host, port)
    except OSError as exc:
        print(f"tetherlab: error: cannot listen on {host}:{port}: {exc.strerror or exc}",
              file=sys.stderr)
        raise SystemExit(1) from None
    actual_port = sock.getsockname()[1]
    settings = settings.model_copy(update={"port": actual_port})
    config = uvicorn_config(create_app(settings), host, actual_port)
    server = uvicorn.Server(config)
    for name in ("uvicorn.access", "uvicorn.error"):  # websocket handshakes log to .error
        logging.getLogger(name).addFilter(RedactTokenFilter())
    prepare_engine()  # before the address: a page opened now would wait for the compile
    url = display_url(host, actual_port)
    print(f"tetherlab dashboard: {url}", flush=True)
    if settings.viser:
        print(f"3D view: {url}viser/", flush=True)
    for line in access_lines(settings, url, generated):
        print(line, flush=True)
    server.run(sockets=[sock])


#: What a first start compiles, said before it starts: measured from a fresh cache, 45-50 s on
#: an idle 2-core machine, longer on a busy one (docs/benchmarks.md).
COMPILE_EXPECTATION = ("the first start after an install or an engine change compiles it: "
                       "30 s to 90 s, longer on a busy machine")
#: While compiling, say how long it has taken every this many seconds.
COMPILE_HEARTBEAT_S: float = 10.0


def _engine_dispatchers() -> list[Any]:
    """Every numba dispatcher of the imported ``sim_core`` modules (the cached engine)."""
    from numba.core.dispatcher import Dispatcher

    found: dict[int, Any] = {}
    for name, module in list(sys.modules.items()):
        if module is None or not (name == "sim_core" or name.startswith("sim_core.")):
            continue
        for value in vars(module).values():
            if isinstance(value, Dispatcher):
                found[id(value)] = value
    return list(found.values())


def prepare_engine(out: IO[str] | None = None) -> dict[str, Any]:
    """Load the compiled engine (numba's cache), or compile it, saying which and how long.

    A warm start prints one line: ``engine: ready in 0.4 s (loaded from numba's cache, ...)``. A
    cold one says what it compiles and how long that takes, as it happens: one line per compiled
    function with the elapsed time, and a line every :data:`COMPILE_HEARTBEAT_S` while one is
    still compiling.

    Parameters
    ----------
    out : text file, optional
        Where the lines go (default: standard output).

    Returns
    -------
    dict
        ``seconds`` (wall time), ``compiled`` (names of the functions numba compiled),
        ``cache_hits`` (functions loaded from the cache), ``cache_dir``.
    """
    from numba.core import config as numba_config
    from numba.core import event

    stream = out if out is not None else sys.stdout
    compiled: list[str] = []
    depth = 0
    t0 = time.perf_counter()
    done = threading.Event()

    def say(text: str) -> None:
        print(f"engine: {text}", file=stream, flush=True)

    class Listener(event.Listener):
        def on_start(self, ev: event.Event) -> None:
            nonlocal depth
            if not compiled and depth == 0:
                say(f"compiling the numba kernels ({COMPILE_EXPECTATION})")
            dispatcher = (ev.data or {}).get("dispatcher")
            py_func = getattr(dispatcher, "py_func", None)
            name = (f"{py_func.__module__}.{py_func.__qualname__}" if py_func is not None
                    else "?")
            compiled.append(name)
            if depth == 0:
                say(f"compiling {name} ({time.perf_counter() - t0:.0f} s elapsed)")
            depth += 1

        def on_end(self, ev: event.Event) -> None:
            nonlocal depth
            depth -= 1

    def heartbeat() -> None:
        while not done.wait(COMPILE_HEARTBEAT_S):
            if compiled:
                say(f"still compiling, {time.perf_counter() - t0:.0f} s elapsed, "
                    f"{len(compiled)} functions so far")

    ticker = threading.Thread(target=heartbeat, name="engine-compile-heartbeat", daemon=True)
    ticker.start()
    try:
        with event.install_listener("numba:compile", Listener()):
            from sim_core import Simulation
            from sim_core._jit import with_frame_room

            with_frame_room(lambda: Simulation().step_row())
    finally:
        done.set()
    seconds = time.perf_counter() - t0
    hits = sum(sum(d.stats.cache_hits.values()) for d in _engine_dispatchers())
    cache_dir = numba_config.CACHE_DIR or "beside the sources"
    if compiled:
        say(f"ready in {seconds:.1f} s (compiled {len(compiled)} functions into numba's cache, "
            f"{cache_dir}; later starts load them in about a second)")
    else:
        say(f"ready in {seconds:.1f} s (loaded from numba's cache: {hits} functions, "
            f"{cache_dir})")
    return {"seconds": seconds, "compiled": compiled, "cache_hits": hits,
            "cache_dir": cache_dir}


# --------------------------------------------------------------------------------------------
# subprocess helpers (tests, benchmark)
# --------------------------------------------------------------------------------------------


def free_port(host: str = "127.0.0.1") -> int:
    """A TCP port that was free a moment ago (bind to port 0, read it, close)."""
    with contextlib.closing(socket.socket(socket.AF_INET, socket.SOCK_STREAM)) as sock:
        sock.bind((host, 0))
        return int(sock.getsockname()[1])


def spawn(port: int, *, host: str = "127.0.0.1", log_file: IO[bytes] | None = None,
          env: dict[str, str] | None = None) -> subprocess.Popen[bytes]:
    """Start ``python -m app.cli serve --host HOST --port PORT`` in a subprocess.

    Parameters
    ----------
    port : int
        Port to bind.
    host : str
        Interface to bind.
    log_file : binary file, optional
        Receives the server's stdout and stderr (default: discarded). Never a pipe nobody reads,
        which would eventually block the server.
    env : dict, optional
        Extra environment variables.

    Returns
    -------
    subprocess.Popen
        The server process.
    """
    sink = log_file if log_file is not None else subprocess.DEVNULL
    full_env = {**os.environ, "PYTHONUNBUFFERED": "1", **(env or {})}
    return subprocess.Popen(
        [sys.executable, "-m", "app.cli", "serve", "--host", host, "--port", str(port)],
        cwd=REPO_ROOT, stdout=sink, stderr=subprocess.STDOUT, env=full_env,
    )


def wait_healthy(base_url: str, proc: subprocess.Popen[bytes] | None = None,
                 timeout_s: float = 30.0) -> None:
    """Poll ``GET /api/health`` until it answers 200.

    Raises
    ------
    RuntimeError
        If the process exits or the timeout passes first.
    """
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        if proc is not None and proc.poll() is not None:
            raise RuntimeError(f"server exited with status {proc.returncode}")
        try:
            with urllib.request.urlopen(base_url + "/api/health", timeout=2) as resp:
                if resp.status == 200:
                    return
        except (urllib.error.URLError, ConnectionError, TimeoutError, OSError):
            pass
        time.sleep(0.1)
    raise RuntimeError(f"server at {base_url} not healthy after {timeout_s:g} s")


def stop(proc: subprocess.Popen[bytes], timeout_s: float = 10.0) -> None:
    """Terminate a server process started by :func:`spawn` (SIGTERM, then SIGKILL)."""
    if proc.poll() is None:
        proc.terminate()
        try:
            proc.wait(timeout_s)
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.wait(timeout_s)
