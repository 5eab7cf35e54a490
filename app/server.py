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
import time
import urllib.error
import urllib.request
from pathlib import Path
from typing import IO

import uvicorn

from .main import create_app
from .settings import Settings, with_token

log = logging.getLogger(__name__)

#: Largest websocket message uvicorn accepts at all; messages above 64 KiB and up to this get an
#: ``error`` reply (the connection stays open), larger ones close the connection (code 1009).
WS_MAX_SIZE: int = 1024 * 1024
REPO_ROOT: Path = Path(__file__).resolve().parent.parent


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
    config = uvicorn.Config(
        create_app(settings),
        host=host,
        port=actual_port,
        ws_max_size=WS_MAX_SIZE,
        # Compressing per client would undo "encode once, send the same text to all".
        ws_per_message_deflate=False,
        log_level="info",
        lifespan="on",
    )
    server = uvicorn.Server(config)
    for name in ("uvicorn.access", "uvicorn.error"):  # websocket handshakes log to .error
        logging.getLogger(name).addFilter(RedactTokenFilter())
    url = display_url(host, actual_port)
    print(f"tetherlab dashboard: {url}", flush=True)
    if settings.viser:
        print(f"3D view: {url}viser/", flush=True)
    for line in access_lines(settings, url, generated):
        print(line, flush=True)
    server.run(sockets=[sock])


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
