"""The viser 3D view wired into the live server: lifecycle, GUI changes in, access out.

:func:`start_view` runs in the FastAPI lifespan: it starts :class:`app.view3d.View3D` on an
internal loopback port (off the event loop), attaches it to the :class:`~app.runner.Runner` (frames,
params and state in) and returns a :class:`ViewBridge` whose ``submit_params`` /
``submit_control`` (called on viser's threads when a permitted client moves a control) hand the
change to the event loop, into the same validated path as ``PATCH /api/params`` and the
websocket's ``set`` (:meth:`Runner.update_params`, :meth:`Runner.control`). A refused change snaps
every panel back to the current parameters.

Who may control through the 3D view is decided by the proxy (:mod:`app.viser_proxy`) from the
websocket handshake (token header, query or cookie, see :mod:`app.routes.deps`) and passed to viser
on the upstream handshake. The proxy also sends a per-process secret (:data:`PROXY_SECRET_HEADER`):
a connection without it (someone connecting to the internal port directly, bypassing the proxy)
is read-only.
"""

from __future__ import annotations

import asyncio
import contextlib
import io
import logging
import secrets
from collections.abc import Coroutine, Mapping
from concurrent.futures import Future
from typing import Any

from .runner import Runner, RunnerUnavailableError
from .view3d import View3D, ViewerClient

log = logging.getLogger(__name__)

#: Upstream handshake header carrying the proxy's per-process secret.
PROXY_SECRET_HEADER = "x-tetherlab-proxy"


class ViewBridge:
    """Connects one :class:`View3D` to the runner on the server's event loop.

    Parameters
    ----------
    runner : Runner
        The live loop.
    loop : asyncio.AbstractEventLoop
        The server's event loop (where the runner lives).
    internal_host, internal_port : str, int
        Where the viser server binds (loopback; port 0: any free one).
    """

    def __init__(self, runner: Runner, loop: asyncio.AbstractEventLoop, *,
                 internal_host: str = "127.0.0.1", internal_port: int = 0) -> None:
        self.runner = runner
        self.loop = loop
        self.proxy_secret = secrets.token_urlsafe(24)
        self.view = View3D(submit_params=self.submit_params,
                           submit_control=self.submit_control,
                           host=internal_host, port=internal_port,
                           client_can_control=self.client_can_control)

    @property
    def port(self) -> int:
        """The internal port viser actually bound (0 before :meth:`start`)."""
        return self.view.port if self.view.server is not None else 0

    @property
    def upstream_headers(self) -> dict[str, str]:
        """Headers the proxy adds to its upstream handshake."""
        return {PROXY_SECRET_HEADER: self.proxy_secret}

    # -- lifecycle (blocking: call off the event loop) ------------------------------------------
    def start(self) -> int:
        """Start viser (its banner, which names the internal port, is not printed)."""
        with contextlib.redirect_stdout(io.StringIO()):
            return self.view.start()

    def stop(self) -> None:
        """Stop viser; blocks while its threads wind down."""
        with contextlib.redirect_stdout(io.StringIO()):
            self.view.stop()

    # -- access ---------------------------------------------------------------------------------
    def client_can_control(self, client: ViewerClient) -> bool:
        """A viser client controls only through the proxy, and only if the proxy said so."""
        given = client.headers.get(PROXY_SECRET_HEADER, "")
        if not given or not secrets.compare_digest(given.encode(), self.proxy_secret.encode()):
            return False
        return client.proxy_can_control is True

    # -- GUI -> runner (called on viser's threads) ----------------------------------------------
    def submit_params(self, changes: Mapping[str, Any]) -> None:
        """Hand a GUI parameter change to the event loop (never blocks the viser thread)."""
        self._schedule(self._apply_params(dict(changes)))

    def submit_control(self, command: Mapping[str, Any]) -> None:
        """Hand a GUI button (``{"action": ...}``) to the event loop."""
        self._schedule(self._control(dict(command)))

    def _schedule(self, coro: Coroutine[Any, Any, None]) -> None:
        try:
            future = asyncio.run_coroutine_threadsafe(coro, self.loop)
        except RuntimeError:  # the loop is closed: the server is shutting down
            coro.close()
            return
        future.add_done_callback(_log_failure)

    async def _apply_params(self, changes: dict[str, Any]) -> None:
        try:
            await self.runner.update_params(changes)
        except (ValueError, RunnerUnavailableError) as exc:
            log.info("3D view: refused %s: %s", sorted(changes), exc)
            self.view.apply_params(self.runner.params())

    async def _control(self, command: dict[str, Any]) -> None:
        action = command.get("action")
        try:
            if not isinstance(action, str):
                raise ValueError("action: must be a string")
            await self.runner.control(action)
        except (ValueError, RunnerUnavailableError) as exc:
            log.info("3D view: refused control %r: %s", action, exc)


def _log_failure(future: Future[None]) -> None:
    if not future.cancelled() and future.exception() is not None:
        log.error("3D view: a GUI change failed", exc_info=future.exception())


async def start_view(runner: Runner, *, internal_port: int = 0) -> ViewBridge | None:
    """Start the 3D view and attach it to ``runner``; None (logged) if viser cannot start."""
    bridge = ViewBridge(runner, asyncio.get_running_loop(), internal_port=internal_port)
    try:
        port = await asyncio.to_thread(bridge.start)
    except Exception:
        log.exception("3D view: viser did not start; /viser/ is unavailable")
        return None
    runner.attach_view(bridge.view)
    log.info("3D view: viser on internal port 127.0.0.1:%d, served under /viser/", port)
    return bridge


async def stop_view(runner: Runner, bridge: ViewBridge | None) -> None:
    """Detach and stop the 3D view (its blocking stop runs in a worker thread)."""
    if bridge is None:
        return
    runner.attach_view(None)
    try:
        await asyncio.to_thread(bridge.stop)
    except Exception:
        log.exception("3D view: viser did not stop cleanly")
