"""One public port for the viser view: its page under ``/viser/`` and its websocket relayed.

The viser server (see :mod:`app.view3d`) listens on an internal loopback port; viser serves its
client (one self-contained ``index.html`` from ``viser/client/build``) and its websocket on that
same port. This router forwards both:

* ``GET /viser/{path}`` -> ``http://127.0.0.1:<port>/{path}`` (httpx; the body is relayed as is,
  with its ``content-type`` and ``content-encoding``: viser gzips when the browser accepts it).
* WebSocket ``/viser`` and ``/viser/{path}`` -> ``ws://127.0.0.1:<port>/``. The viser client
  builds its websocket URL from the page address (``http`` -> ``ws``, query dropped, trailing
  ``/`` stripped), so a page loaded from ``/viser/`` connects to ``/viser``. The client offers the
  subprotocol ``viser-v<version>``; it is forwarded upstream and the one viser selects is the one
  the browser's websocket is accepted with (viser closes with 1002 on a version mismatch, and that
  close code is relayed). Frames are binary both ways and relayed unchanged.

Each client->server frame is one msgpack map with a ``type`` field (the server->client direction
is zstd-compressed and needs no inspection). The relay drops, for every client,
``ShareUrlRequest``/``ShareUrlDisconnect`` (they would open a tunnel through share.viser.studio)
and ``GuiUpdateMessage``s that touch anything but ``value`` (viser ``setattr``s every key it gets
onto its handle state); for a read-only client (``can_control`` false) it forwards only the view
messages in :data:`READ_ONLY_MESSAGES` (camera, render and storage replies, pointer clicks).
"""

from __future__ import annotations

import asyncio
import contextlib
import inspect
import logging
from collections.abc import Awaitable, Callable, Mapping
from urllib.parse import urlsplit

import fastapi
import httpx
import msgspec
import websockets
from fastapi import Request, WebSocket
from fastapi.responses import RedirectResponse, Response
from starlette.websockets import WebSocketDisconnect
from websockets.asyncio.client import ClientConnection, connect
from websockets.typing import Subprotocol

logger = logging.getLogger(__name__)

SUBPROTOCOL_PREFIX = "viser-v"
CONTROL_HEADER = "x-tetherlab-control"
"""Upstream handshake header with the proxy's verdict: ``1`` may control, ``0`` read-only."""

ALWAYS_DROPPED: frozenset[str] = frozenset({"ShareUrlRequest", "ShareUrlDisconnect"})
READ_ONLY_MESSAGES: frozenset[str] = frozenset({
    "ViewerCameraMessage",  # viser registers a client only after its first camera message
    "GetRenderResponseMessage",
    "LocalStorageGetItemResponseMessage",
    "FileTransferPartAck",
    "ScenePointerMessage",
    "SceneNodeClickMessage",
})
_PASSED_RESPONSE_HEADERS = ("content-type", "content-encoding", "cache-control", "etag",
                            "last-modified")

Check = Callable[[WebSocket], bool | Awaitable[bool]]


def same_origin(websocket: WebSocket) -> bool:
    """An ``authorize`` check: true when the ``Origin`` header (if any) names this very host.

    Browsers always send ``Origin`` on websockets; a missing one means a non-browser client.
    """
    origin = websocket.headers.get("origin")
    if origin is None:
        return True
    return urlsplit(origin).netloc.lower() == websocket.headers.get("host", "").lower()


def client_message_allowed(data: bytes, *, can_control: bool) -> bool:
    """Whether one client->server frame (msgpack) may reach viser."""
    try:
        message = msgspec.msgpack.decode(data)
    except msgspec.DecodeError:
        return False
    if not isinstance(message, dict):
        return False
    kind = message.get("type")
    if not isinstance(kind, str) or kind in ALWAYS_DROPPED:
        return False
    if kind == "GuiUpdateMessage":
        updates = message.get("updates")
        if not isinstance(updates, dict) or set(updates) - {"value"}:
            return False
    return can_control or kind in READ_ONLY_MESSAGES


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
    """
    router = fastapi.APIRouter()
    prefix = "/" + prefix.strip("/")

    @router.get(prefix, include_in_schema=False)
    async def viser_root_redirect(request: Request) -> RedirectResponse:
        query = request.url.query
        return RedirectResponse(prefix + "/" + (f"?{query}" if query else ""), status_code=307)

    @router.get(prefix + "/{path:path}", include_in_schema=False)
    async def viser_http(request: Request, path: str = "") -> Response:
        url = f"http://{upstream_host}:{get_port()}/{path}"
        headers = {"accept-encoding": request.headers.get("accept-encoding", "identity")}
        try:
            async with httpx.AsyncClient(timeout=http_timeout_s) as client, \
                    client.stream("GET", url, headers=headers) as upstream:
                # The raw body: viser's gzip (if any) is passed through, not decoded.
                body = b"".join([chunk async for chunk in upstream.aiter_raw()])
        except httpx.HTTPError as exc:
            logger.warning("viser proxy: GET %s failed: %s", url, exc)
            return Response("viser view unavailable", status_code=503, media_type="text/plain")
        out = {k: upstream.headers[k] for k in _PASSED_RESPONSE_HEADERS if k in upstream.headers}
        out["vary"] = "Accept-Encoding"
        return Response(content=body, status_code=upstream.status_code, headers=out)

    async def viser_ws(websocket: WebSocket) -> None:
        if not await _check(authorize, websocket, True):
            await websocket.close(code=1008)
            return
        allowed = await _check(can_control, websocket, True)
        offered = [Subprotocol(p) for p in websocket.scope.get("subprotocols", [])]
        peer = websocket.client.host if websocket.client else ""
        extra = dict(upstream_headers()) if upstream_headers is not None else {}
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
            logger.warning("viser proxy: upstream websocket failed: %s", exc)
            await websocket.close(code=1011)
            return
        try:
            await websocket.accept(subprotocol=upstream.subprotocol)
            await _relay(websocket, upstream, allowed)
        finally:
            await upstream.close()

    router.add_api_websocket_route(prefix, viser_ws)
    router.add_api_websocket_route(prefix + "/{path:path}", viser_ws)
    return router


async def _relay(websocket: WebSocket, upstream: ClientConnection, allowed: bool) -> None:
    """Pump frames both ways until either side closes, then close the other."""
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
