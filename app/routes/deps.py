"""Shared dependencies of the routers: the runner and the optional access token."""

from __future__ import annotations

import secrets
from typing import Annotated

from fastapi import Depends, HTTPException, Request
from starlette.requests import HTTPConnection

from ..runner import Runner
from ..settings import Settings


def get_runner(request: Request) -> Runner:
    """The application's :class:`~app.runner.Runner` (503 before startup or after shutdown)."""
    runner: Runner | None = getattr(request.app.state, "runner", None)
    if runner is None or not runner.alive:
        raise HTTPException(status_code=503, detail="server: the simulation loop is not running")
    return runner


def token_ok(conn: HTTPConnection) -> bool:
    """True if no token is configured, or the request carries it (Bearer header or ``?token=``).

    Parameters
    ----------
    conn : starlette.requests.HTTPConnection
        An HTTP request or a websocket.
    """
    settings: Settings | None = getattr(conn.app.state, "settings", None)
    expected = settings.token if settings is not None else None
    if not expected:
        return True
    given = conn.query_params.get("token", "")
    auth = conn.headers.get("authorization", "")
    if auth.lower().startswith("bearer "):
        given = auth[7:].strip()
    return secrets.compare_digest(given.encode(), expected.encode())


def require_token(request: Request) -> None:
    """Dependency of every changing endpoint: 401 without the configured token."""
    if not token_ok(request):
        raise HTTPException(status_code=401, detail="token: missing or wrong",
                            headers={"WWW-Authenticate": "Bearer"})


#: ``runner: RunnerDep`` in a route's signature injects the runner.
RunnerDep = Annotated[Runner, Depends(get_runner)]
