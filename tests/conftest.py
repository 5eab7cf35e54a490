"""Shared fixtures: the real server in a subprocess (``live_server``, ``secured_server``) and reset
helpers.

``live_server`` starts ``python -m app.cli serve`` (the ``tetherlab serve`` code path, real uvicorn,
the viser 3D view under ``/viser/``) on a free loopback port once per test session, waits for
``GET /api/health`` and yields its base URL, e.g. ``"http://127.0.0.1:41234"``. It runs without a
lab token, so every client controls. ``secured_server`` is the same server started with
``TETHERLAB_TOKEN`` (control needs the token; clients without it are viewers) and one extra allowed
origin. The servers' output goes to ``<pytest tmp>/<name>.log`` and is printed if one fails to
start.
"""

from __future__ import annotations

import contextlib
import functools
import json
import time
import urllib.request
from collections.abc import Callable, Iterator
from contextlib import AbstractContextManager as ContextManager
from dataclasses import dataclass
from typing import Any

import pytest

from app.server import free_port, spawn, stop, wait_healthy

#: The lab token of ``secured_server``.
SECURED_TOKEN = "lab-token-0123456789"
#: An origin ``secured_server`` accepts besides its own (``TETHERLAB_ALLOWED_ORIGINS``).
SECURED_ALLOWED_ORIGIN = "http://lab.example:8443"

#: Environment of every test server: no token, no extra origins, the 3D view on, flying from the
#: start (``tetherlab serve --autostart``; a server of its own may set ``TETHERLAB_AUTOSTART`` to
#: ``0`` to wait paused with the default lesson, as a fresh lab does), whatever the developer's
#: shell has set.
BASE_ENV: dict[str, str] = {"TETHERLAB_TOKEN": "", "TETHERLAB_ALLOWED_ORIGINS": "",
                            "TETHERLAB_VISER": "1", "TETHERLAB_AUTOSTART": "1"}


def _request(base_url: str, method: str, path: str, body: dict[str, Any] | None = None,
             headers: dict[str, str] | None = None) -> dict[str, Any]:
    data = None if body is None else json.dumps(body).encode()
    req = urllib.request.Request(base_url + path, data=data, method=method,
                                 headers={"Content-Type": "application/json", **(headers or {})})
    with urllib.request.urlopen(req, timeout=10) as resp:
        return json.loads(resp.read())


def _serve(tmp_path_factory: pytest.TempPathFactory, name: str, env: dict[str, str], *,
           startup_s: float = 30.0, flying: bool = False) -> Iterator[str]:
    """Start the real server, yield its base URL, stop it.

    ``startup_s`` bounds the wait for ``/api/health`` (a loaded machine may compile the engine
    first); with ``flying`` it also waits, as long, until the loop has flown 0.5 s (its first steps
    may compile too).
    """
    log_path = tmp_path_factory.mktemp(name) / f"{name}.log"
    last_error: Exception | None = None
    with log_path.open("wb") as log_file:
        for _attempt in range(3):  # a port picked free can be taken before the server binds it
            port = free_port()
            base_url = f"http://127.0.0.1:{port}"
            proc = spawn(port, log_file=log_file, env={**BASE_ENV, **env})
            try:
                wait_healthy(base_url, proc, timeout_s=startup_s)
            except RuntimeError as exc:
                last_error = exc
                stop(proc)
                continue
            try:
                deadline = time.monotonic() + startup_s
                while flying and _request(base_url, "GET", "/api/state")["t_s"] < 0.5:
                    assert time.monotonic() < deadline, f"{name}: the lab loop does not step"
                    time.sleep(0.2)
                yield base_url
            finally:
                stop(proc)
            return
    pytest.fail(f"{name} did not start: {last_error}\n{log_path.read_text(errors='replace')}")


@pytest.fixture(scope="session")
def serve(tmp_path_factory: pytest.TempPathFactory) -> Callable[..., ContextManager[str]]:
    """A real server of a module's own: ``with serve(name, env, startup_s=..., flying=True) as
    base_url:`` (``env`` on top of :data:`BASE_ENV`; arguments as :func:`_serve`)."""
    return functools.partial(contextlib.contextmanager(_serve), tmp_path_factory)


@pytest.fixture(scope="session")
def live_server(tmp_path_factory: pytest.TempPathFactory) -> Iterator[str]:
    """Base URL of the real server (no token: everyone controls), running for the session."""
    yield from _serve(tmp_path_factory, "live_server", {})


@dataclass(frozen=True)
class SecuredServer:
    """The real server started with ``TETHERLAB_TOKEN``."""

    base_url: str
    token: str
    allowed_origin: str

    @property
    def ws_url(self) -> str:
        return self.base_url.replace("http://", "ws://", 1)

    @property
    def auth(self) -> dict[str, str]:
        """Headers of a controlling client."""
        return {"Authorization": f"Bearer {self.token}"}


@pytest.fixture(scope="session")
def secured_server(tmp_path_factory: pytest.TempPathFactory) -> Iterator[SecuredServer]:
    """The real server with a lab token and one extra allowed origin, running for the session."""
    env = {"TETHERLAB_TOKEN": SECURED_TOKEN, "TETHERLAB_ALLOWED_ORIGINS": SECURED_ALLOWED_ORIGIN}
    for base_url in _serve(tmp_path_factory, "secured_server", env):
        yield SecuredServer(base_url, SECURED_TOKEN, SECURED_ALLOWED_ORIGIN)


def _reset(base_url: str, headers: dict[str, str] | None = None) -> dict[str, Any]:
    _request(base_url, "PATCH", "/api/params", {"speed": 1}, headers)
    _request(base_url, "POST", "/api/preset", {"name": "paper", "seed": 0}, headers)
    return _request(base_url, "POST", "/api/control", {"action": "start"}, headers)


@pytest.fixture
def reset_live(live_server: str) -> Callable[[], dict[str, Any]]:
    """A function that puts the live server back to the paper preset, x1, running.

    Also called once before the test. Returns the state after the reset.
    """

    def reset() -> dict[str, Any]:
        return _reset(live_server)

    reset()
    return reset


@pytest.fixture
def reset_secured(secured_server: SecuredServer) -> Callable[[], dict[str, Any]]:
    """``reset_live`` for ``secured_server`` (with its token)."""

    def reset() -> dict[str, Any]:
        return _reset(secured_server.base_url, secured_server.auth)

    reset()
    return reset
