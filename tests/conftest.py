"""Shared fixtures: the real server in a subprocess (``live_server``) and a state reset helper.

``live_server`` starts ``python -m app.cli serve`` (the ``tetherlab serve`` code path, real uvicorn)
on a free loopback port once per test session, waits for ``GET /api/health`` and yields its base
URL, e.g. ``"http://127.0.0.1:41234"``. The server's output goes to
``<pytest tmp>/live_server.log`` and is printed if it fails to start.
"""

from __future__ import annotations

import json
import urllib.request
from collections.abc import Callable, Iterator
from typing import Any

import pytest

from app.server import free_port, spawn, stop, wait_healthy


def _request(base_url: str, method: str, path: str, body: dict[str, Any] | None = None
             ) -> dict[str, Any]:
    data = None if body is None else json.dumps(body).encode()
    req = urllib.request.Request(base_url + path, data=data, method=method,
                                 headers={"Content-Type": "application/json"})
    with urllib.request.urlopen(req, timeout=10) as resp:
        return json.loads(resp.read())


@pytest.fixture(scope="session")
def live_server(tmp_path_factory: pytest.TempPathFactory) -> Iterator[str]:
    """Base URL of the real server, running for the whole session."""
    log_path = tmp_path_factory.mktemp("live_server") / "live_server.log"
    last_error: Exception | None = None
    with log_path.open("wb") as log_file:
        for _attempt in range(3):  # a port picked free can be taken before the server binds it
            port = free_port()
            base_url = f"http://127.0.0.1:{port}"
            proc = spawn(port, log_file=log_file)
            try:
                wait_healthy(base_url, proc, timeout_s=30.0)
            except RuntimeError as exc:
                last_error = exc
                stop(proc)
                continue
            try:
                yield base_url
            finally:
                stop(proc)
            return
    pytest.fail(f"live server did not start: {last_error}\n{log_path.read_text(errors='replace')}")


@pytest.fixture
def reset_live(live_server: str) -> Callable[[], dict[str, Any]]:
    """A function that puts the live server back to the paper preset, x1, running.

    Also called once before the test. Returns the state after the reset.
    """

    def reset() -> dict[str, Any]:
        _request(live_server, "PATCH", "/api/params", {"speed": 1})
        _request(live_server, "POST", "/api/preset", {"name": "paper", "seed": 0})
        return _request(live_server, "POST", "/api/control", {"action": "start"})

    reset()
    return reset
