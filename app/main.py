"""The FastAPI application: REST API under ``/api``, websocket ``/ws``, dashboard at ``/``.

Run it with ``tetherlab serve`` (see :mod:`app.server`) or
``uvicorn app.main:create_app --factory``. The interactive API documentation is at ``/docs``.
"""

from __future__ import annotations

import logging
from collections.abc import AsyncIterator
from contextlib import asynccontextmanager
from typing import Any

from fastapi import FastAPI, Request
from fastapi.exceptions import RequestValidationError
from fastapi.staticfiles import StaticFiles
from starlette.exceptions import HTTPException as StarletteHTTPException
from starlette.types import ASGIApp, Message, Receive, Scope, Send

from .routes import control, health, pages, params, telemetry, ws
from .runner import Runner
from .schemas import MAX_BODY_BYTES, OrjsonResponse, dumps, format_errors
from .settings import Settings

log = logging.getLogger(__name__)

STATIC_DIR = pages.STATIC_DIR


class BodyTooLarge(StarletteHTTPException):
    """Raised from ``receive`` when a streamed body passes the limit."""


def _too_large_body(limit: int) -> bytes:
    return dumps({"detail": [{"loc": ["body"], "msg": f"body: larger than {limit} bytes",
                              "type": "too_large"}]})


class BodySizeLimitMiddleware:
    """Refuse HTTP request bodies over ``max_bytes`` with 413.

    The ``Content-Length`` header is checked before the application runs; bodies without one
    (chunked) are counted while they are read.

    Parameters
    ----------
    app : ASGI application
        The wrapped application.
    max_bytes : int
        Largest body accepted.
    """

    def __init__(self, app: ASGIApp, max_bytes: int = MAX_BODY_BYTES) -> None:
        self.app = app
        self.max_bytes = max_bytes

    async def __call__(self, scope: Scope, receive: Receive, send: Send) -> None:
        if scope["type"] != "http":
            await self.app(scope, receive, send)
            return
        for name, value in scope.get("headers", ()):
            if name == b"content-length":
                try:
                    length = int(value)
                except ValueError:
                    length = -1
                if length < 0 or length > self.max_bytes:
                    await self._reject(send, 413 if length > 0 else 400)
                    return
        received = 0
        started = False

        async def limited_receive() -> Message:
            nonlocal received
            message = await receive()
            if message["type"] == "http.request":
                received += len(message.get("body", b""))
                if received > self.max_bytes:
                    raise BodyTooLarge(status_code=413,
                                       detail=f"body: larger than {self.max_bytes} bytes")
            return message

        async def tracking_send(message: Message) -> None:
            nonlocal started
            if message["type"] == "http.response.start":
                started = True
            await send(message)

        try:
            await self.app(scope, limited_receive, tracking_send)
        except BodyTooLarge:
            if started:
                raise
            await self._reject(send, 413)

    async def _reject(self, send: Send, status: int) -> None:
        body = (_too_large_body(self.max_bytes) if status == 413 else
                dumps({"detail": [{"loc": ["header", "content-length"],
                                   "msg": "content-length: not a valid length",
                                   "type": "value_error"}]}))
        await send({"type": "http.response.start", "status": status,
                    "headers": [(b"content-type", b"application/json"),
                                (b"content-length", str(len(body)).encode()),
                                (b"connection", b"close")]})
        await send({"type": "http.response.body", "body": body})


async def _validation_error(request: Request, exc: Exception) -> OrjsonResponse:
    """422 naming the field and the reason; the input (and pydantic's ``ctx``) is never echoed."""
    errors = exc.errors() if isinstance(exc, RequestValidationError) else []
    return OrjsonResponse({"detail": format_errors(errors)}, status_code=422)


async def _http_error(request: Request, exc: Exception) -> OrjsonResponse:
    assert isinstance(exc, StarletteHTTPException)
    if isinstance(exc, BodyTooLarge):
        return OrjsonResponse({"detail": [{"loc": ["body"], "msg": exc.detail,
                                           "type": "too_large"}]}, status_code=413)
    headers = getattr(exc, "headers", None)
    return OrjsonResponse({"detail": exc.detail}, status_code=exc.status_code, headers=headers)


async def _internal_error(request: Request, exc: Exception) -> OrjsonResponse:
    log.error("unhandled error on %s %s", request.method, request.url.path, exc_info=exc)
    return OrjsonResponse({"detail": "server: internal error"}, status_code=500)


def create_app(settings: Settings | None = None, *, runner_options: dict[str, Any] | None = None
               ) -> FastAPI:
    """Build the application; its lifespan starts and stops the simulation loop.

    Parameters
    ----------
    settings : Settings, optional
        Deployment settings (default: from ``TETHERLAB_*`` environment variables).
    runner_options : dict, optional
        Keyword arguments of :class:`~app.runner.Runner` (e.g. ``running=False`` for tests).

    Returns
    -------
    fastapi.FastAPI
        The application, ready for uvicorn.
    """
    settings = settings if settings is not None else Settings()
    options = dict(runner_options or {})

    @asynccontextmanager
    async def lifespan(app: FastAPI) -> AsyncIterator[None]:
        runner = Runner(**options)
        app.state.runner = runner
        await runner.start()
        try:
            yield
        finally:
            await runner.stop()

    app = FastAPI(
        title="tetherlab",
        summary="Live simulation of a tethered, mass-varying quad-rotor with adaptive PID-A.",
        description="Telemetry streams over the websocket `/ws`; parameters change through "
                    "`PATCH /api/params` (or the websocket's `set` message) only.",
        version="0.1.0",
        lifespan=lifespan,
        default_response_class=OrjsonResponse,
    )
    app.state.settings = settings
    app.state.csv_downloads = 0
    app.add_middleware(BodySizeLimitMiddleware, max_bytes=MAX_BODY_BYTES)
    app.add_exception_handler(RequestValidationError, _validation_error)
    app.add_exception_handler(StarletteHTTPException, _http_error)
    app.add_exception_handler(Exception, _internal_error)
    for module in (health, params, control, telemetry):
        app.include_router(module.router, prefix="/api")
    app.include_router(ws.router)
    app.include_router(pages.router)
    app.mount("/static", StaticFiles(directory=STATIC_DIR, check_dir=False), name="static")
    return app
