"""One public port for the viser view: its page under ``/viser/`` and its websocket relayed.

The viser server (see :mod:`app.view3d`) listens on an internal loopback port; viser serves its
client (one self-contained ``index.html`` from ``viser/client/build``) and its websocket on that
same port. This router forwards both:

* ``GET /viser/{path}`` -> ``http://127.0.0.1:<port>/{path}``, fetched once per path (and
  encoding) through one shared httpx client and then served from memory with an ``ETag`` (a
  matching ``If-None-Match`` gets 304) and ``X-Cache: hit`` (``miss`` for the one fetch). viser's
  client is a static build, so the 818 KB page costs the internal server one request per
  process, not one per viewer. Paths with control characters or other bytes no URL may carry
  are answered 404 without going upstream.
* WebSocket ``/viser`` and ``/viser/{path}`` -> ``ws://127.0.0.1:<port>/``. The viser client
  builds its websocket URL from the page address (``http`` -> ``ws``, query dropped, trailing
  ``/`` stripped), so a page loaded from ``/viser/`` connects to ``/viser``. The client offers the
  subprotocol ``viser-v<version>``; it is forwarded upstream and the one viser selects is the one
  the browser's websocket is accepted with (viser closes with 1002 on a version mismatch, and that
  close code is relayed). Frames are binary both ways and relayed unchanged.

Each client->server frame is one msgpack map with a ``type`` field (the server->client direction
is zstd-compressed and needs no inspection). The relay passes only well-formed viser messages
(their fields, each of its declared type; a rate-limited warning for the rest) and drops, for
every client,
``ShareUrlRequest``/``ShareUrlDisconnect`` (they would open a tunnel through share.viser.studio)
and ``GuiUpdateMessage``s that touch anything but ``value`` (viser ``setattr``s every key it gets
onto its handle state); for a read-only client (``can_control`` false) it forwards only the view
messages in :data:`READ_ONLY_MESSAGES` (camera, render and storage replies, pointer clicks).
"""

from __future__ import annotations

import asyncio
import contextlib
import dataclasses
import functools
import hashlib
import inspect
import logging
import re
from collections import OrderedDict
from collections.abc import Awaitable, Callable, Mapping
from dataclasses import dataclass
from typing import TYPE_CHECKING
from urllib.parse import quote, urlsplit

import fastapi
import msgspec
import websockets
from fastapi import Request, WebSocket
from fastapi.responses import RedirectResponse, Response
from starlette.websockets import WebSocketDisconnect
from websockets.asyncio.client import ClientConnection, connect
from websockets.typing import Subprotocol

if TYPE_CHECKING:  # httpx is imported on the first page request, not with the application
    import httpx

logger = logging.getLogger(__name__)

SUBPROTOCOL_PREFIX = "viser-v"
CONTROL_HEADER = "x-tetherlab-control"
"""Upstream handshake header with the proxy's verdict: ``1`` may control, ``0`` read-only."""
RENDER_COOKIE = "tetherlab_render"
"""Cookie the dashboard sets (``software``) when its WebGL is drawn on the CPU."""
RENDER_HEADER = "x-tetherlab-render"
"""Upstream handshake header ``software`` when the client said so (:data:`RENDER_COOKIE`): the 3D
view then spares that client the shadow passes. Only that one value is ever forwarded."""

ALWAYS_DROPPED: frozenset[str] = frozenset({"ShareUrlRequest", "ShareUrlDisconnect"})
READ_ONLY_MESSAGES: frozenset[str] = frozenset({
    "ViewerCameraMessage",  # viser registers a client only after its first camera message
    "GetRenderResponseMessage",
    "LocalStorageGetItemResponseMessage",
    "FileTransferPartAck",
    "ScenePointerMessage",
    "SceneNodeClickMessage",
})
_PASSED_RESPONSE_HEADERS = ("content-type", "content-encoding", "cache-control", "last-modified")
#: Paths the proxy forwards: printable ASCII without backslash (anything else is a 404 here).
_SAFE_PATH = re.compile(r"[!-\[\]-~]{0,512}")
#: Distinct (path, encoding) answers kept in memory.
CACHE_ENTRIES = 32
#: Largest upstream body kept (viser's whole client is one 818 KB page).
CACHE_MAX_BYTES = 8 * 1024 * 1024

Check = Callable[[WebSocket], bool | Awaitable[bool]]


@dataclass(frozen=True)
class CachedAnswer:
    """One upstream answer, as served to every later request for the same path and encoding."""

    status: int
    headers: dict[str, str]
    body: bytes
    etag: str


class UpstreamPages:
    """The viser server's HTTP answers, fetched once through one shared client, kept in memory.

    Concurrent first requests for one key share a single upstream fetch. The cache is keyed by
    internal port too, so a restarted view is fetched again.

    Parameters
    ----------
    timeout_s : float
        Upstream request timeout.
    """

    def __init__(self, timeout_s: float = 10.0) -> None:
        self.timeout_s = timeout_s
        self._client: httpx.AsyncClient | None = None
        self._cache: OrderedDict[tuple[int, str, str], CachedAnswer] = OrderedDict()
        self._inflight: dict[tuple[int, str, str], asyncio.Future[CachedAnswer]] = {}
        self.upstream_requests = 0

    def client(self) -> httpx.AsyncClient:
        """The shared client (created on first use, on the running loop)."""
        import httpx

        if self._client is None or self._client.is_closed:
            self._client = httpx.AsyncClient(timeout=self.timeout_s, trust_env=False)
        return self._client

    async def aclose(self) -> None:
        """Close the shared client (the lifespan calls this at shutdown)."""
        client, self._client = self._client, None
        if client is not None:
            await client.aclose()
        self._cache.clear()

    async def get(self, url: str, port: int, path: str, encoding: str) -> CachedAnswer:
        """The answer for ``path`` (raises ``httpx.HTTPError`` if upstream fails)."""
        key = (port, path, encoding)
        cached = self._cache.get(key)
        if cached is not None:
            self._cache.move_to_end(key)
            return cached
        pending = self._inflight.get(key)
        if pending is not None:
            return await asyncio.shield(pending)
        fut: asyncio.Future[CachedAnswer] = asyncio.get_running_loop().create_future()
        self._inflight[key] = fut
        try:
            answer = await self._fetch(url, encoding)
        except BaseException as exc:
            fut.set_exception(exc)
            fut.exception()  # retrieved: waiters re-raise it
            raise
        finally:
            self._inflight.pop(key, None)
        fut.set_result(answer)
        if len(answer.body) <= CACHE_MAX_BYTES and answer.status == 200:
            self._cache[key] = answer
            while len(self._cache) > CACHE_ENTRIES:
                self._cache.popitem(last=False)
        return answer

    async def _fetch(self, url: str, encoding: str) -> CachedAnswer:
        import httpx

        self.upstream_requests += 1
        async with self.client().stream("GET", url, headers={"accept-encoding": encoding}
                                        ) as upstream:
            # The raw body: viser's gzip (if any) is passed through, not decoded.
            chunks: list[bytes] = []
            size = 0
            async for chunk in upstream.aiter_raw():
                size += len(chunk)
                if size > CACHE_MAX_BYTES:
                    raise httpx.DecodingError("viser answer larger than expected")
                chunks.append(chunk)
        body = b"".join(chunks)
        headers = {k: upstream.headers[k] for k in _PASSED_RESPONSE_HEADERS
                   if k in upstream.headers}
        headers["vary"] = "Accept-Encoding"
        headers.setdefault("cache-control", "no-cache")
        digest = hashlib.sha256(body).hexdigest()[:32]
        etag = f'"{digest}-gz"' if encoding == "gzip" else f'"{digest}"'
        return CachedAnswer(upstream.status_code, headers, body, etag)

def same_origin(websocket: WebSocket) -> bool:
    """An ``authorize`` check: true when the ``Origin`` header (if any) names this very host.

    Browsers always send ``Origin`` on websockets; a missing one means a non-browser client.
    """
    origin = websocket.headers.get("origin")
    if origin is None:
        return True
    return urlsplit(origin).netloc.lower() == websocket.headers.get("host", "").lower()


@functools.cache
def _message_shape(kind: str) -> tuple[frozenset[str], frozenset[str], type | None] | None:
    """``(fields, required fields, class to convert to or None)`` of viser's message ``kind``.

    None if viser has no such message. The class is None when msgspec cannot convert to it (then
    only the field names are checked).
    """
    from viser import _messages

    cls = _messages.Message._subclass_from_type_string().get(kind)
    if cls is None or not dataclasses.is_dataclass(cls):
        return None
    init = [f for f in dataclasses.fields(cls) if f.init]
    names = frozenset(f.name for f in init)
    required = frozenset(f.name for f in init if f.default is dataclasses.MISSING
                         and f.default_factory is dataclasses.MISSING)
    try:
        msgspec.convert({}, type=cls)
    except msgspec.ValidationError:
        pass  # convertible: an empty map lacks the required fields
    except Exception:  # a field type msgspec does not know: names only
        return names, required, None
    return names, required, cls


def client_message_allowed(data: bytes, *, can_control: bool) -> bool:
    """Whether one client->server frame (msgpack) may reach viser.

    Only well-formed messages pass: a map whose ``type`` is a viser message, with exactly its
    fields, each of its declared type (a camera's ``wxyz`` four numbers, ...). viser itself
    constructs and uses whatever it is sent, and a malformed message costs a traceback in its
    handler.
    """
    try:
        message = msgspec.msgpack.decode(data)
    except msgspec.DecodeError:
        return False
    if not isinstance(message, dict):
        return False
    kind = message.get("type")
    if not isinstance(kind, str) or kind in ALWAYS_DROPPED:
        return False
    if not (can_control or kind in READ_ONLY_MESSAGES):
        return False
    if kind == "GuiUpdateMessage":
        updates = message.get("updates")
        if not isinstance(updates, dict) or set(updates) - {"value"}:
            return False
    shape = _message_shape(kind)
    if shape is None:
        return False
    names, required, cls = shape
    fields = {k: v for k, v in message.items() if k != "type"}
    if set(fields) - names or required - set(fields):
        return False
    if cls is not None:
        try:
            msgspec.convert(fields, type=cls)
        except (msgspec.ValidationError, TypeError, ValueError):
            return False
    return True


async def _check(fn: Check | None, websocket: WebSocket, default: bool) -> bool:
    if fn is None:
        return default
    result = fn(websocket)
    if inspect.isawaitable(result):
        result = await result
    return bool(result)


def _close_code(code: int | None) -> int:
    """A close code the browser side may be sent (1005/1006/1015 are reserved for reporting)."""
    if code is None or code in (1005, 1006, 1015):
        return 1011 if code in (1006, 1015) else 1000
    return code


def make_viser_router(
    get_port: Callable[[], int],
    *,
    authorize: Check | None = None,
    can_control: Check | None = None,
    prefix: str = "/viser",
    upstream_host: str = "127.0.0.1",
    upstream_headers: Callable[[], Mapping[str, str]] | None = None,
    http_timeout_s: float = 10.0,
    open_timeout_s: float = 5.0,
    pages: UpstreamPages | None = None,
    admit: Callable[[WebSocket, bool], Callable[[], None] | None] | None = None,
    warn: Callable[..., None] | None = None,
) -> fastapi.APIRouter:
    """Routes that put the internal viser server behind the app's own port.

    Parameters
    ----------
    get_port : callable
        Returns the internal viser port (``View3D.port``); read on every request.
    authorize : callable, optional
        ``(WebSocket) -> bool`` (or awaitable): false refuses the websocket handshake (HTTP 403)
        before anything reaches viser. :func:`same_origin` is a ready-made origin check.
    can_control : callable, optional
        ``(WebSocket) -> bool`` (or awaitable), evaluated once per connection, e.g. a cookie or
        a ``?token=`` on the websocket URL. The viser client builds that URL from the page URL
        *without* its query, so ``/viser/?token=x`` does not carry the token; the page
        ``/viser/?websocket=<url-encoded ws://host/viser?token=x>`` does (viser's client takes
        its server from the ``websocket`` search parameter). False makes the connection
        read-only (its control messages
        are dropped here) and tells viser so through the ``x-tetherlab-control: 0`` handshake
        header, which :class:`app.view3d.View3D` reads to disable that client's panel. Default:
        every connection may control.
    upstream_headers : callable, optional
        Returns extra headers for the upstream handshake (read per connection), e.g. a secret
        that lets the viser side tell proxied connections from direct ones. Clients' own headers
        are never forwarded.
    pages : UpstreamPages, optional
        The shared client and page cache (default: a new one; close it with ``aclose``).
    admit : callable, optional
        ``admit(websocket, can_control)`` returns a release callable if the connection fits the
        per-role caps, None to refuse it (close 1013 after accepting).
    warn : callable, optional
        ``warn(key, fmt, *args)`` for rate-limited warnings (default: the module logger).
    """
    router = fastapi.APIRouter()
    prefix = "/" + prefix.strip("/")
    pages = pages if pages is not None else UpstreamPages(http_timeout_s)
    router.viser_pages = pages  # type: ignore[attr-defined]

    def _warn(key: str, fmt: str, *args: object) -> None:
        if warn is not None:
            warn(key, fmt, *args)
        else:
            logger.warning(fmt, *args)

    @router.get(prefix, include_in_schema=False)
    async def viser_root_redirect(request: Request) -> RedirectResponse:
        query = request.url.query
        return RedirectResponse(prefix + "/" + (f"?{query}" if query else ""), status_code=307)

    @router.get(prefix + "/{path:path}", include_in_schema=False)
    async def viser_http(request: Request, path: str = "") -> Response:
        if not _SAFE_PATH.fullmatch(path):
            return Response("not found", status_code=404, media_type="text/plain")
        port = get_port()
        if port <= 0:
            return Response("viser view unavailable", status_code=503, media_type="text/plain")
        encoding = "gzip" if "gzip" in request.headers.get("accept-encoding", "") else "identity"
        url = f"http://{upstream_host}:{port}/{quote(path, safe='/')}"
        import httpx

        fetched = pages.upstream_requests
        try:
            answer = await pages.get(url, port, path, encoding)
        except (httpx.HTTPError, httpx.InvalidURL, OSError) as exc:
            _warn("viser-http", "viser proxy: GET /%s failed: %s", path[:80], type(exc).__name__)
            return Response("viser view unavailable", status_code=503, media_type="text/plain")
        # x-cache: whether this answer came from memory (hit) or cost the viser server a request.
        headers = {**answer.headers, "etag": answer.etag,
                   "x-cache": "miss" if pages.upstream_requests != fetched else "hit"}
        if answer.status == 200 and answer.etag in request.headers.get("if-none-match", ""):
            return Response(status_code=304, headers={"etag": answer.etag,
                                                      "vary": "Accept-Encoding"})
        return Response(content=answer.body, status_code=answer.status, headers=headers)

    async def viser_ws(websocket: WebSocket) -> None:
        if not await _check(authorize, websocket, True):
            await websocket.close(code=1008)
            return
        allowed = await _check(can_control, websocket, True)
        release = admit(websocket, allowed) if admit is not None else (lambda: None)
        if release is None:
            await websocket.accept()
            await websocket.close(code=1013, reason="too many clients")
            return
        try:
            await _serve_ws(websocket, allowed)
        finally:
            release()

    async def _serve_ws(websocket: WebSocket, allowed: bool) -> None:
        offered = [Subprotocol(p) for p in websocket.scope.get("subprotocols", [])]
        peer = websocket.client.host if websocket.client else ""
        extra = dict(upstream_headers()) if upstream_headers is not None else {}
        if websocket.cookies.get(RENDER_COOKIE) == "software":
            extra[RENDER_HEADER] = "software"
        try:
            upstream = await connect(
                f"ws://{upstream_host}:{get_port()}/",
                subprotocols=offered or None,
                additional_headers={**extra, CONTROL_HEADER: "1" if allowed else "0",
                                    "x-forwarded-for": peer},
                max_size=None,
                compression=None,
                open_timeout=open_timeout_s,
            )
        except (OSError, TimeoutError, websockets.exceptions.InvalidHandshake) as exc:
            _warn("viser-ws", "viser proxy: upstream websocket failed: %s", type(exc).__name__)
            await websocket.close(code=1011)
            return
        try:
            await websocket.accept(subprotocol=upstream.subprotocol)
            await _relay(websocket, upstream, allowed, dropped=lambda: _warn(
                "viser-dropped", "viser proxy: dropped a client message that is malformed or "
                "not allowed for this client"))
        finally:
            await upstream.close()

    router.add_api_websocket_route(prefix, viser_ws)
    router.add_api_websocket_route(prefix + "/{path:path}", viser_ws)
    return router


async def _relay(websocket: WebSocket, upstream: ClientConnection, allowed: bool,
                 dropped: Callable[[], None] | None = None) -> None:
    """Pump frames both ways until either side closes, then close the other (``dropped()`` is
    called for each client frame that may not reach viser)."""
    close_code, close_reason = 1000, ""

    async def down_to_up() -> None:
        while True:
            message = await websocket.receive()
            if message["type"] == "websocket.disconnect":
                return
            data = message.get("bytes")
            if data is None:  # viser speaks binary only
                continue
            if client_message_allowed(data, can_control=allowed):
                await upstream.send(data)
            elif dropped is not None:
                dropped()

    async def up_to_down() -> None:
        nonlocal close_code, close_reason
        try:
            async for data in upstream:
                if isinstance(data, bytes):
                    await websocket.send_bytes(data)
                else:
                    await websocket.send_text(data)
        finally:
            close_code = _close_code(upstream.close_code)
            close_reason = upstream.close_reason or ""

    tasks = [asyncio.create_task(down_to_up()), asyncio.create_task(up_to_down())]
    try:
        await asyncio.wait(tasks, return_when=asyncio.FIRST_COMPLETED)
    finally:
        for task in tasks:
            task.cancel()
        results = await asyncio.gather(*tasks, return_exceptions=True)
    for result in results:
        if isinstance(result, Exception) and not isinstance(
                result, WebSocketDisconnect | websockets.exceptions.ConnectionClosed
                | asyncio.CancelledError | RuntimeError):
            logger.warning("viser proxy: relay error: %r", result)
    await upstream.close()
    with contextlib.suppress(RuntimeError, WebSocketDisconnect, OSError):
        await websocket.close(code=close_code, reason=close_reason)
