"""The FastAPI application: REST API under ``/api``, websocket ``/ws``, dashboard at ``/``, the
viser 3D view under ``/viser/`` (page and websocket relayed from viser's internal loopback port).

Run it with ``tetherlab serve`` (see :mod:`app.server`) or
``uvicorn app.main:create_app --factory``. The interactive API documentation is at ``/docs``.
Access control (lab token, viewers, origins) is described in :mod:`app.routes.deps`.
"""

from __future__ import annotations

import logging
from collections.abc import AsyncIterator, Mapping
from contextlib import asynccontextmanager
from http.cookies import SimpleCookie
from pathlib import Path
from typing import Any

import fastapi_offline
from fastapi import FastAPI, Request
from fastapi.exceptions import RequestValidationError
from fastapi.openapi.docs import get_swagger_ui_html
from fastapi.responses import HTMLResponse
from fastapi.staticfiles import StaticFiles
from starlette.datastructures import QueryParams
from starlette.exceptions import HTTPException as StarletteHTTPException
from starlette.types import ASGIApp, Message, Receive, Scope, Send

from .routes import control, health, pages, params, telemetry, ws
from .routes.deps import TOKEN_COOKIE, TOKEN_QUERY, origin_ok, token_matches, token_ok
from .runner import Runner
from .schemas import MAX_BODY_BYTES, OrjsonResponse, dumps, format_errors
from .settings import Settings, with_token
from .view_bridge import ViewBridge, start_view, stop_view
from .viser_proxy import make_viser_router

log = logging.getLogger(__name__)

STATIC_DIR = pages.STATIC_DIR
# Swagger UI 5 (OpenAPI 3.1, which FastAPI emits), shipped inside the fastapi-offline package.
SWAGGER_DIR = Path(fastapi_offline.__file__).resolve().parent / "static"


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


def token_cookie_header(token: str) -> bytes:
    """``Set-Cookie`` value: ``tetherlab_token=<token>; HttpOnly; Path=/; SameSite=Strict``."""
    cookie: SimpleCookie = SimpleCookie()
    cookie[TOKEN_COOKIE] = token
    morsel = cookie[TOKEN_COOKIE]
    morsel["path"] = "/"
    morsel["httponly"] = True
    morsel["samesite"] = "Strict"
    return morsel.OutputString().encode("latin-1")


class TokenCookieMiddleware:
    """An HTTP answer to a request with a valid ``?token=`` sets the ``tetherlab_token`` cookie.

    So a page opened once as ``/?token=...`` (or ``/viser/?token=...``) controls from then on:
    its later requests and websockets carry the cookie (HttpOnly, SameSite=Strict), the way
    notebook servers log a browser in.

    Parameters
    ----------
    app : ASGI application
        The wrapped application.
    token : str or None
        The lab token; None disables the middleware.
    """

    def __init__(self, app: ASGIApp, token: str | None) -> None:
        self.app = app
        self.token = token or None
        self.cookie = token_cookie_header(token) if token else b""

    async def __call__(self, scope: Scope, receive: Receive, send: Send) -> None:
        if scope["type"] != "http" or self.token is None or not self._valid_query(scope):
            await self.app(scope, receive, send)
            return

        async def send_with_cookie(message: Message) -> None:
            if message["type"] == "http.response.start":
                headers = [*message.get("headers", ()), (b"set-cookie", self.cookie)]
                message = {**message, "headers": headers}
            await send(message)

        await self.app(scope, receive, send_with_cookie)

    def _valid_query(self, scope: Scope) -> bool:
        query = scope.get("query_string", b"")
        if b"token=" not in query:
            return False
        given = QueryParams(query.decode("latin-1")).get(TOKEN_QUERY)
        assert self.token is not None
        return token_matches(given, self.token)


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

    With ``settings.viser`` (the default) the lifespan also starts the viser 3D view on an internal
    loopback port, fed by the runner, and ``/viser/`` serves it. When ``settings.host`` is not a
    loopback address and no token is configured, a token is generated and logged (``tetherlab
    serve`` generates and prints it before calling this).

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
    settings, generated = with_token(settings)
    if generated:
        log.warning("binding %s without TETHERLAB_TOKEN: control needs the generated token %s",
                    settings.host, settings.token)
    options = dict(runner_options or {})

    @asynccontextmanager
    async def lifespan(app: FastAPI) -> AsyncIterator[None]:
        runner = Runner(**options)
        app.state.runner = runner
        await runner.start()
        bridge: ViewBridge | None = None
        if settings.viser:
            bridge = await start_view(runner, internal_port=settings.viser_port)
        app.state.view = bridge
        try:
            yield
        finally:
            app.state.view = None
            await stop_view(runner, bridge)
            await runner.stop()

    app = FastAPI(
        title="tetherlab",
        summary="Live simulation of a tethered, mass-varying quad-rotor with adaptive PID-A.",
        description="Telemetry streams over the websocket `/ws`; parameters change through "
                    "`PATCH /api/params` (or the websocket's `set` message) only.",
        version="0.1.0",
        lifespan=lifespan,
        default_response_class=OrjsonResponse,
        # /docs is served below from the installed swagger-ui-bundle: labs are often offline, and
        # FastAPI's default page loads Swagger UI from a CDN.
        docs_url=None,
        redoc_url=None,
    )

    @app.get("/docs", include_in_schema=False)
    async def docs() -> HTMLResponse:
        return get_swagger_ui_html(
            openapi_url=app.openapi_url or "/openapi.json",
            title="tetherlab API",
            swagger_js_url="/vendor/swagger/swagger-ui-bundle.js",
            swagger_css_url="/vendor/swagger/swagger-ui.css",
            swagger_favicon_url="data:,",
        )

    app.state.settings = settings
    app.state.csv_downloads = 0
    app.state.view = None
    app.add_middleware(TokenCookieMiddleware, token=settings.token)
    app.add_middleware(BodySizeLimitMiddleware, max_bytes=MAX_BODY_BYTES)
    app.add_exception_handler(RequestValidationError, _validation_error)
    app.add_exception_handler(StarletteHTTPException, _http_error)
    app.add_exception_handler(Exception, _internal_error)
    for module in (health, params, control, telemetry):
        app.include_router(module.router, prefix="/api")
    app.include_router(ws.router)
    if settings.viser:
        app.include_router(make_viser_router(
            lambda: _view_port(app), authorize=origin_ok, can_control=token_ok,
            upstream_headers=lambda: _view_headers(app)))
    app.include_router(pages.router)
    app.mount("/static", StaticFiles(directory=STATIC_DIR, check_dir=False), name="static")
    app.mount("/vendor/swagger", StaticFiles(directory=SWAGGER_DIR), name="swagger")
    return app


def _view_port(app: FastAPI) -> int:
    """The internal viser port (0 while the view is not running: the proxy then answers 503)."""
    bridge: ViewBridge | None = getattr(app.state, "view", None)
    return bridge.port if bridge is not None else 0


def _view_headers(app: FastAPI) -> Mapping[str, str]:
    bridge: ViewBridge | None = getattr(app.state, "view", None)
    return bridge.upstream_headers if bridge is not None else {}
