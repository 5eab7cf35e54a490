"""The FastAPI application: REST API under ``/api``, websocket ``/ws``, dashboard at ``/``, the
viser 3D view under ``/viser/`` (page and websocket relayed from viser's internal loopback port).

Run it with ``tetherlab serve`` (see :mod:`app.server`) or
``uvicorn app.main:create_app --factory``. The interactive API documentation is at ``/docs``.
Access control (lab token, viewers, origins) is described in :mod:`app.routes.deps`.

Around the routes, outermost first:

* :class:`HostGuardMiddleware`: in open mode (loopback, no token) only requests naming the lab
  itself in ``Host`` (``127.0.0.1``, ``localhost``, ``[::1]`` at the bound port, or
  ``TETHERLAB_ALLOWED_HOSTS``) are served, pages, API, ``/ws`` and ``/viser/`` alike: a page whose
  name rebinds to 127.0.0.1 gets 403 (a refused websocket handshake);
* :class:`SecurityHeadersMiddleware`: ``Content-Security-Policy`` (self only, ``frame-ancestors
  'self'``), ``X-Frame-Options``, ``X-Content-Type-Options: nosniff``, ``Referrer-Policy``;
* :class:`BodySizeLimitMiddleware`: bodies over 64 KiB get 413, bodies not complete within
  :data:`BODY_TIMEOUT_S` get 408 and the connection is closed; an answer sent before its
  request's body was read (403 without the token) closes the connection too;
* the token cookie (:class:`TokenCookieMiddleware`);
* :class:`ViewStartGate`: the 3D view starts once the server answers (``/api/health`` says
  ``"view": "starting"`` until it is ``"ready"``); a ``/viser/`` request meanwhile waits for it,
  at most :data:`VIEW_START_WAIT_S`, instead of getting 503.

A client that goes away mid-request is logged at debug level only; warnings under abuse are
rate-limited (:class:`app.settings.RateLimitedLog`).
"""

from __future__ import annotations

import asyncio
import contextlib
import copy
import logging
import time
from collections.abc import AsyncIterator, Callable, Iterable, Mapping
from contextlib import asynccontextmanager
from http.cookies import SimpleCookie
from pathlib import Path
from typing import Any

import fastapi_offline
from fastapi import FastAPI, Request
from fastapi.exceptions import RequestValidationError
from fastapi.openapi.docs import get_swagger_ui_html
from fastapi.responses import HTMLResponse

try:
    from fastapi.routing import iter_route_contexts
except ImportError:  # FastAPI before included routers were kept whole
    iter_route_contexts = None
from fastapi.staticfiles import StaticFiles
from starlette.datastructures import Headers, QueryParams
from starlette.exceptions import HTTPException as StarletteHTTPException
from starlette.requests import ClientDisconnect
from starlette.responses import Response
from starlette.types import ASGIApp, Message, Receive, Scope, Send
from starlette.websockets import WebSocket

from .lab import Lab
from .routes import control, figures, health, pages, params, spec, telemetry, ws
from .routes import control_view as control_view_routes
from .routes import lessons as lesson_routes  # (lab)
from .routes import replay as replay_routes  # (lab)
from .routes import sweeps as sweep_routes
from .routes import timeline as timeline_routes  # (lab)
from .routes.deps import TOKEN_COOKIE, TOKEN_QUERY, origin_ok, token_matches, token_ok
from .schemas import MAX_BODY_BYTES, OrjsonResponse, dumps, format_errors
from .settings import RateLimitedLog, Settings, with_token
from .view_bridge import ViewBridge, start_view, stop_view
from .viser_proxy import UpstreamPages, make_viser_router

log = logging.getLogger(__name__)

STATIC_DIR = pages.STATIC_DIR
# Swagger UI 5 (OpenAPI 3.1, which FastAPI emits), shipped inside the fastapi-offline package.
SWAGGER_DIR = Path(fastapi_offline.__file__).resolve().parent / "static"

#: A request body must be complete this long after the request began, or it gets 408.
BODY_TIMEOUT_S: float = 5.0
#: Longest a ``/viser/`` request waits for the 3D view to start (then the proxy answers as it is:
#: 503 while there is no view).
VIEW_START_WAIT_S: float = 30.0

#: Content-Security-Policy of the dashboard and every API answer: this origin only.
CSP_DEFAULT = ("default-src 'self'; script-src 'self'; style-src 'self' 'unsafe-inline'; "
               "img-src 'self' data: blob:; font-src 'self' data:; connect-src 'self'; "
               "frame-src 'self'; worker-src 'self' blob:; object-src 'none'; base-uri 'none'; "
               "form-action 'self'; frame-ancestors 'self'")
#: viser's client is one self-extracting page: an inline loader decompresses (WebAssembly) and
#: inserts its module script and styles inline; three.js needs blob: workers and data: images.
CSP_VISER = ("default-src 'self'; script-src 'self' 'unsafe-inline' 'unsafe-eval' "
             "'wasm-unsafe-eval' blob:; style-src 'self' 'unsafe-inline'; "
             "img-src 'self' data: blob:; font-src 'self' data: blob:; "
             "connect-src 'self' data: blob:; worker-src 'self' blob:; media-src 'self' data: blob:; "
             "object-src 'none'; base-uri 'self'; form-action 'self'; frame-ancestors 'self'")
#: Swagger UI (``/docs``) starts from one inline script.
CSP_DOCS = ("default-src 'self'; script-src 'self' 'unsafe-inline'; "
            "style-src 'self' 'unsafe-inline'; img-src 'self' data:; connect-src 'self'; "
            "object-src 'none'; base-uri 'none'; frame-ancestors 'self'")
SECURITY_HEADERS: tuple[tuple[bytes, bytes], ...] = (
    (b"x-content-type-options", b"nosniff"),
    (b"referrer-policy", b"same-origin"),
    (b"x-frame-options", b"SAMEORIGIN"),
    (b"cross-origin-opener-policy", b"same-origin"),
)

HOST_REFUSED_DETAIL = [{"loc": ["header", "host"], "msg": "host: not allowed",
                        "type": "forbidden"}]


def csp_for(path: str) -> str:
    """The Content-Security-Policy of the answer to ``path``."""
    if is_view_path(path):
        return CSP_VISER
    if path == "/docs":
        return CSP_DOCS
    return CSP_DEFAULT


class HostGuardMiddleware:
    """Serve an open lab only under its own names (DNS rebinding defence).

    In open mode (no token) a request (HTTP or websocket) whose ``Host`` header is not
    ``127.0.0.1``, ``localhost`` or ``[::1]`` at the bound port (the listening socket's, from the
    ASGI ``server``), nor in ``TETHERLAB_ALLOWED_HOSTS``, gets 403 ``host: not allowed``; a
    websocket handshake is refused (HTTP 403). With a token every host is served.

    Parameters
    ----------
    app : ASGI application
        The wrapped application.
    settings : Settings
        Mode and allowed hosts.
    warn : callable, optional
        Rate-limited warning (``warn(key, fmt, *args)``).
    """

    def __init__(self, app: ASGIApp, settings: Settings,
                 warn: RateLimitedLog | None = None) -> None:
        self.app = app
        self.settings = settings
        self.warn = warn

    async def __call__(self, scope: Scope, receive: Receive, send: Send) -> None:
        if scope["type"] not in ("http", "websocket") or self.settings.token_required:
            await self.app(scope, receive, send)
            return
        host = Headers(scope=scope).get("host")
        server = scope.get("server")
        port = server[1] if server and len(server) > 1 and server[1] else self.settings.port
        scheme = {"ws": "http", "wss": "https"}.get(scope.get("scheme", "http"),
                                                     scope.get("scheme", "http"))
        if self.settings.host_allowed(host, port, scheme):
            await self.app(scope, receive, send)
            return
        if self.warn is not None:
            self.warn.warn("host", "refused a request for a foreign Host (DNS rebinding?)")
        if scope["type"] == "websocket":
            await send({"type": "websocket.close", "code": 1008, "reason": "host: not allowed"})
            return
        body = dumps({"detail": HOST_REFUSED_DETAIL})
        await send({"type": "http.response.start", "status": 403,
                    "headers": [(b"content-type", b"application/json"),
                                (b"content-length", str(len(body)).encode()),
                                *SECURITY_HEADERS,
                                (b"content-security-policy", CSP_DEFAULT.encode())]})
        await send({"type": "http.response.body", "body": body})


class SecurityHeadersMiddleware:
    """Add CSP, ``X-Frame-Options``, ``nosniff`` and ``Referrer-Policy`` to every HTTP answer."""

    def __init__(self, app: ASGIApp) -> None:
        self.app = app

    async def __call__(self, scope: Scope, receive: Receive, send: Send) -> None:
        if scope["type"] != "http":
            await self.app(scope, receive, send)
            return
        csp = (b"content-security-policy", csp_for(scope.get("path", "")).encode())

        async def send_with_headers(message: Message) -> None:
            if message["type"] == "http.response.start":
                present = {name.lower() for name, _ in message.get("headers", ())}
                extra = [h for h in (*SECURITY_HEADERS, csp) if h[0] not in present]
                message = {**message, "headers": [*message.get("headers", ()), *extra]}
            await send(message)

        await self.app(scope, receive, send_with_headers)


class BodyTooLarge(StarletteHTTPException):
    """Raised from ``receive`` when a streamed body passes the limit."""


class BodyTimeout(StarletteHTTPException):
    """Raised from ``receive`` when the body is not complete within :data:`BODY_TIMEOUT_S`."""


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
    own_limits : iterable of str
        Paths whose route bounds its own body's size and time (the replay's upload).
    """

    def __init__(self, app: ASGIApp, max_bytes: int = MAX_BODY_BYTES,
                 timeout_s: float = BODY_TIMEOUT_S, own_limits: Iterable[str] = ()) -> None:
        self.app = app
        self.max_bytes = max_bytes
        self.timeout_s = timeout_s
        self.own_limits = frozenset(own_limits)

    async def __call__(self, scope: Scope, receive: Receive, send: Send) -> None:
        if scope["type"] != "http" or scope.get("path") in self.own_limits:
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
        headers = Headers(scope=scope)
        # A request without a body is complete from the start; one with a body until it is read.
        complete = (headers.get("content-length", "0") == "0"
                    and "chunked" not in headers.get("transfer-encoding", "").lower())
        deadline = time.monotonic() + self.timeout_s

        async def limited_receive() -> Message:
            nonlocal received, complete
            if complete:  # e.g. a streaming answer waiting for the disconnect: no deadline
                return await receive()
            try:
                message = await asyncio.wait_for(receive(), max(deadline - time.monotonic(),
                                                                0.001))
            except TimeoutError:
                raise BodyTimeout(status_code=408, detail=[
                    {"loc": ["body"], "msg": f"body: not received within {self.timeout_s:g} s",
                     "type": "timeout"}], headers={"connection": "close"}) from None
            if message["type"] == "http.request":
                received += len(message.get("body", b""))
                if received > self.max_bytes:
                    raise BodyTooLarge(status_code=413,
                                       detail=f"body: larger than {self.max_bytes} bytes")
                complete = not message.get("more_body", False)
            else:
                complete = True
            return message

        async def tracking_send(message: Message) -> None:
            nonlocal started
            if message["type"] == "http.response.start":
                started = True
                if not complete:
                    # Answered before the body was read (e.g. 403 without the token): the rest of
                    # the body would keep the connection open as long as the client trickles it.
                    message = {**message, "headers": [
                        *[(k, v) for k, v in message.get("headers", ()) if k.lower() != b"connection"],
                        (b"connection", b"close")]}
            await send(message)

        try:
            await self.app(scope, limited_receive, tracking_send)
        except BodyTooLarge:
            if not started:
                await self._reject(send, 413)
        except BodyTimeout:
            if not started:
                await self._reject(send, 408)
        except ClientDisconnect:
            log.debug("client went away during %s %s", scope.get("method"), scope.get("path"))

    async def _reject(self, send: Send, status: int) -> None:
        if status == 413:
            body = _too_large_body(self.max_bytes)
        elif status == 408:
            body = dumps({"detail": [{"loc": ["body"], "type": "timeout",
                                      "msg": f"body: not received within {self.timeout_s:g} s"}]})
        else:
            body = dumps({"detail": [{"loc": ["header", "content-length"],
                                      "msg": "content-length: not a valid length",
                                      "type": "value_error"}]})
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


def is_view_path(path: str) -> bool:
    """True for the 3D view's page, assets and websocket (``/viser``, ``/viser/...``)."""
    return path == "/viser" or path.startswith("/viser/")


class ViewStartGate:
    """Hold ``/viser/`` requests (HTTP and websocket) while the 3D view starts.

    The lifespan starts the view in the background, so the server answers ``/api/health`` (and
    the dashboard) without waiting for viser; ``app.state.view_started`` is set once the view runs
    or failed to start. A request for the view meanwhile waits for it, at most
    :data:`VIEW_START_WAIT_S`, and then goes on to the proxy (which answers 503 if there is no
    view). Every other request passes at once.

    Parameters
    ----------
    app : ASGI application
        The wrapped application.
    """

    def __init__(self, app: ASGIApp) -> None:
        self.app = app

    async def __call__(self, scope: Scope, receive: Receive, send: Send) -> None:
        if scope["type"] in ("http", "websocket") and is_view_path(scope.get("path", "")):
            started: asyncio.Event | None = getattr(scope["app"].state, "view_started", None)
            if started is not None and not started.is_set():
                with contextlib.suppress(TimeoutError):
                    await asyncio.wait_for(started.wait(), VIEW_START_WAIT_S)
        await self.app(scope, receive, send)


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
                                           "type": "too_large"}]}, status_code=413,
                              headers={"connection": "close"})
    headers = getattr(exc, "headers", None)
    if exc.status_code == 405:
        headers = {**(headers or {}), "allow": ", ".join(allowed_methods(request))}
    detail = exc.detail
    if not isinstance(detail, list):  # e.g. Starlette's own 404 / 405: the documented form
        where = "path" if exc.status_code in (404, 405) else "request"
        text = {404: "path: not found", 405: "method: not allowed"}.get(
            exc.status_code, f"{where}: {str(detail).lower()}")
        detail = [{"loc": [where], "msg": text, "type": "http_error"}]
    return OrjsonResponse({"detail": detail}, status_code=exc.status_code, headers=headers)


def flat_routes(routes: Iterable[Any]) -> list[Any]:
    """The application's routes, those of included routers among them (newer FastAPI keeps an
    included router as one entry and resolves its routes on demand)."""
    if iter_route_contexts is None:
        return list(routes)
    return list(iter_route_contexts(list(routes)))


def allowed_methods(request: Request) -> list[str]:
    """Every method some route serves at ``request``'s path (a 405's ``Allow``).

    Starlette names only the methods of the first route whose path matches; GET and PATCH of
    ``/api/params`` (or GET and POST of ``/api/sweeps``) are two routes.
    """
    methods: set[str] = set()
    path = request.scope.get("path", "")
    for route in flat_routes(request.app.routes):
        regex = getattr(route, "path_regex", None)
        if regex is not None and regex.match(path):
            methods.update(getattr(route, "methods", None) or ())
    if "GET" in methods:
        methods.add("HEAD")
    return sorted(methods)


def exact_openapi(app: FastAPI) -> Callable[[], dict[str, Any]]:
    """``app.openapi`` with each route's ``openapi_extra`` as given, integers exact.

    FastAPI passes the document through its pydantic ``OpenAPI`` model, whose ``maximum`` is a
    float: the seed's 2**63 - 1 came out as 9.223372036854776e+18, above what the server accepts.
    The bodies the routes document themselves (``openapi_extra``) are merged in again afterwards.
    """
    generate = app.openapi

    def openapi() -> dict[str, Any]:
        if app.openapi_schema is not None:
            return app.openapi_schema
        schema = generate()
        for route in flat_routes(app.routes):
            extra = getattr(route, "openapi_extra", None)
            if not extra or not getattr(route, "include_in_schema", False):
                continue
            operations = schema.get("paths", {}).get(route.path_format, {})
            for method in getattr(route, "methods", ()):
                if method.lower() in operations:
                    _deep_update(operations[method.lower()], extra)
        return schema

    return openapi


def _deep_update(target: dict[str, Any], source: Mapping[str, Any]) -> None:
    for key, value in source.items():
        if isinstance(value, Mapping) and isinstance(target.get(key), dict):
            _deep_update(target[key], value)
        else:
            target[key] = copy.deepcopy(value)


async def _client_disconnect(request: Request, exc: Exception) -> Response:
    """The client went away mid-request: nothing to answer, nothing to report."""
    log.debug("client went away during %s %s", request.method, request.url.path)
    return Response(status_code=400)


_errors_log = RateLimitedLog(log)


async def _internal_error(request: Request, exc: Exception) -> OrjsonResponse:
    _errors_log.warn("500", "unhandled error on %s %s: %r", request.method,
                     request.url.path[:100], exc, level=logging.ERROR)
    log.debug("traceback of the unhandled error", exc_info=exc)
    return OrjsonResponse({"detail": [{"loc": ["server"], "msg": "server: internal error",
                                       "type": "internal"}]}, status_code=500)


class RoleSlots:
    """Per-role connection caps for the 3D view's websockets (``/ws`` counts in the hub)."""

    def __init__(self, limits: Mapping[str, int]) -> None:
        self.limits = dict(limits)
        self.counts = dict.fromkeys(self.limits, 0)

    def admit(self, websocket: WebSocket, can_control: bool) -> Callable[[], None] | None:
        """A release callable if the connection fits its role's cap, else None."""
        role = "controller" if can_control else "viewer"
        if self.counts.get(role, 0) >= self.limits.get(role, 0):
            return None
        self.counts[role] = self.counts.get(role, 0) + 1
        released = False

        def release() -> None:
            nonlocal released
            if not released:
                released = True
                self.counts[role] -= 1

        return release


def create_app(settings: Settings | None = None, *,
               lab_options: dict[str, Any] | None = None) -> FastAPI:
    """Build the application; its lifespan wires the :class:`~app.lab.Lab` and starts its loop.

    With ``settings.viser`` (the default) the lifespan also starts the viser 3D view on an internal
    loopback port, subscribed to the lab's hub, and ``/viser/`` serves it; it starts in the
    background once the server answers (``/api/health``'s ``view``, :class:`ViewStartGate`).
    When ``settings.host`` is not a loopback address and no token is configured, a token is
    generated and logged (``tetherlab serve`` generates and prints it before calling this).

    Parameters
    ----------
    settings : Settings, optional
        Deployment settings (default: from ``TETHERLAB_*`` environment variables).
    lab_options : dict, optional
        Keyword arguments of :class:`~app.lab.Lab` (e.g. ``running=False`` for tests).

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
    options = dict(lab_options or {})
    warn = RateLimitedLog(log)
    # Open mode: every client controls, the one loopback user gets the viewers' cap.
    limits = {"viewer": settings.max_viewers,
              "controller": settings.max_controllers if settings.token else settings.max_viewers}
    viser_pages = UpstreamPages()
    viser_slots = RoleSlots(limits)

    @asynccontextmanager
    async def lifespan(app: FastAPI) -> AsyncIterator[None]:
        lab = Lab(**{"running": settings.autostart, **options})  # (lab) --autostart
        lab.hub.set_limits(limits)
        app.state.lab = lab
        await lab.start()
        # The 3D view (importing viser, starting its server: a few tenths of a second) starts
        # once the server answers; until then health says "starting" and ViewStartGate holds
        # requests for it.
        app.state.view_state = "starting" if settings.viser else "off"
        started = app.state.view_started = asyncio.Event()

        async def bring_up_view() -> None:
            try:
                bridge = await start_view(lab, internal_port=settings.viser_port)
                app.state.view = bridge
                app.state.view_state = "ready" if bridge is not None else "failed"
            finally:
                started.set()

        view_task = asyncio.get_running_loop().create_task(bring_up_view(), name="view-start") \
            if settings.viser else None
        if view_task is None:
            started.set()
        try:
            yield
        finally:
            if view_task is not None:
                # A view still starting finishes first, so that it is stopped, not orphaned.
                with contextlib.suppress(Exception):
                    await view_task
            bridge = app.state.view
            app.state.view = None
            await viser_pages.aclose()
            await stop_view(lab, bridge)
            await lab.stop()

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

    app.openapi = exact_openapi(app)  # type: ignore[method-assign]
    app.state.settings = settings
    app.state.csv_downloads = 0
    app.state.view = None
    app.state.view_state = "starting" if settings.viser else "off"
    app.state.warn = warn.warn
    app.state.viser_pages = viser_pages
    # add_middleware wraps: the last added runs first.
    if settings.viser:
        app.add_middleware(ViewStartGate)
    app.add_middleware(TokenCookieMiddleware, token=settings.token)
    app.add_middleware(BodySizeLimitMiddleware, max_bytes=MAX_BODY_BYTES,
                       own_limits=replay_routes.UPLOAD_PATHS)  # (lab) the replay's upload
    app.add_middleware(SecurityHeadersMiddleware)
    app.add_middleware(HostGuardMiddleware, settings=settings, warn=warn)
    app.add_exception_handler(RequestValidationError, _validation_error)
    app.add_exception_handler(StarletteHTTPException, _http_error)
    app.add_exception_handler(ClientDisconnect, _client_disconnect)
    app.add_exception_handler(Exception, _internal_error)
    for module in (health, params, spec, control, telemetry, figures, lesson_routes,
                   timeline_routes, replay_routes):
        app.include_router(module.router, prefix="/api")
    app.include_router(sweep_routes.router, prefix="/api")
    app.include_router(control_view_routes.router, prefix="/api")
    app.include_router(ws.router)
    if settings.viser:
        app.include_router(make_viser_router(
            lambda: _view_port(app), authorize=origin_ok, can_control=token_ok,
            upstream_headers=lambda: _view_headers(app), pages=viser_pages,
            admit=viser_slots.admit, warn=warn.warn))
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
