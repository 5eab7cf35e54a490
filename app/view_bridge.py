"""The viser 3D view wired into the live server: lifecycle, GUI changes in, access out.

:func:`start_view` runs in the FastAPI lifespan: it starts :class:`app.view3d.View3D` on an
internal loopback port (off the event loop), subscribes it to the lab's hub like any client
(:class:`ViewSubscriber`: the newest frame once per tick with the flight's epoch, every
``params`` and ``state`` broadcast) and returns a :class:`ViewBridge` whose ``submit_params`` /
``submit_control`` (called on viser's threads when a permitted client moves a control) hand the
change to the event loop, into the same validated path as ``PATCH /api/params`` and the
websocket's ``set`` (:meth:`Lab.update_params`, :meth:`Lab.run_control`). A refused change snaps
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
import importlib
import inspect
import io
import logging
import math
import secrets
from collections.abc import Callable, Coroutine, Mapping
from concurrent.futures import Future
from typing import TYPE_CHECKING, Any, Protocol

from .lab import Lab, LabUnavailableError

if TYPE_CHECKING:  # viser is imported when the view starts, not with the application
    from .view3d import ViewerClient

log = logging.getLogger(__name__)

#: Upstream handshake header carrying the proxy's per-process secret.
PROXY_SECRET_HEADER = "x-tetherlab-proxy"


class FrameView(Protocol):
    """What the hub feeds through :class:`ViewSubscriber` (:class:`app.view3d.View3D`).

    Each method is called on the loop's thread and must return quickly (well under a millisecond
    for ``update``).
    """

    def update(self, frame: Mapping[str, float], epoch: int | None = None) -> None:
        """Show one telemetry frame (field name -> value) of flight number ``epoch``.

        A view whose ``update`` also takes ``tether`` (:meth:`app.view3d.View3D.update`) is
        given the tethers' shapes too.
        """

    def apply_params(self, params: Mapping[str, Any]) -> None:
        """Show the current parameters (after every change, from any source)."""

    def apply_state(self, state: Mapping[str, Any]) -> None:
        """Show the run state (its ``epoch`` included)."""


class ViewSubscriber:
    """A :class:`FrameView` as a hub subscriber: ``frame`` -> ``update``, ``params`` ->
    ``apply_params``, ``state`` -> ``apply_state``; other kinds are not its business.

    Parameters
    ----------
    view : FrameView
        What shows the messages.
    epoch : callable, optional
        The lab's flight number now (:attr:`app.control.Control.epoch`). A frame is delivered
        on the loop's thread right after the step that made it, so the number read then is the
        frame's own: a new flight is known from it, never guessed from time going backwards.
    tether : callable, optional
        ``(flight, t_s) -> (points, tensions) | None``, the live tether of flight 0 (the twin:
        1) if the frame of time ``t_s`` is the newest (:meth:`app.lab.Lab.tether_geometry`).
        Given, and taken by the view's ``update``, each frame goes with ``tether=(flight, twin)``;
        the twin's is asked for only when the frame has a twin.
    """

    def __init__(self, view: FrameView, epoch: Callable[[], int] | None = None,
                 tether: Callable[[int, float], Any] | None = None) -> None:
        self.view = view
        self._epoch = epoch
        self._tether = tether if tether is not None and _takes_tether(view) else None

    def deliver(self, kind: str, message: Mapping[str, Any]) -> None:
        """Show one hub message (errors are the hub's to log)."""
        if kind == "frame":
            epoch = None if self._epoch is None else self._epoch()
            if self._tether is None:
                self.view.update(message, epoch)
            else:
                self.view.update(message, epoch, tether=self._tethers(message))  # type: ignore[call-arg]
        elif kind == "params":
            self.view.apply_params(message["params"])
        elif kind == "state":
            self.view.apply_state(message["state"])

    def _tethers(self, frame: Mapping[str, Any]) -> tuple[Any, Any]:
        """The flight's and the twin's live tethers for ``frame`` (None: draw it straight)."""
        assert self._tether is not None
        t_s = frame.get("t_s")
        if not isinstance(t_s, float | int) or not math.isfinite(t_s):
            return None, None
        twin_on = all(math.isfinite(_number(frame.get(f"twin_{n}"))) for n in ("x_m", "y_m",
                                                                                 "z_m"))
        return self._tether(0, t_s), (self._tether(1, t_s) if twin_on else None)


def _number(value: Any) -> float:
    """``value`` as a float; NaN when it is not a number."""
    try:
        return float(value)
    except (TypeError, ValueError):
        return math.nan


def _takes_tether(view: FrameView) -> bool:
    """Whether ``view.update`` takes a ``tether`` keyword (other views keep ``(frame, epoch)``)."""
    try:
        parameters = inspect.signature(view.update).parameters.values()
    except (TypeError, ValueError):
        return False
    return any((p.name == "tether" and p.kind in (p.KEYWORD_ONLY, p.POSITIONAL_OR_KEYWORD))
               or p.kind is p.VAR_KEYWORD for p in parameters)


def attach_view(lab: Lab, view: FrameView) -> ViewSubscriber:
    """Subscribe ``view`` to ``lab`` (shown the current params and state at once); a view that
    draws the tether's shape gets the live one (:meth:`Lab.tether_geometry`)."""
    subscriber = ViewSubscriber(view, epoch=lambda: lab.control.epoch,
                                tether=lab.tether_geometry)
    lab.subscribe(subscriber)
    return subscriber


class ViewBridge:
    """Connects one :class:`View3D` to the lab on the server's event loop.

    Parameters
    ----------
    lab : Lab
        The live lab.
    loop : asyncio.AbstractEventLoop
        The server's event loop (where the lab lives).
    internal_host, internal_port : str, int
        Where the viser server binds (loopback; port 0: any free one).
    """

    def __init__(self, lab: Lab, loop: asyncio.AbstractEventLoop, *,
                 internal_host: str = "127.0.0.1", internal_port: int = 0) -> None:
        self.lab = lab
        self.subscriber: ViewSubscriber | None = None
        self.loop = loop
        self.proxy_secret = secrets.token_urlsafe(24)
        from .view3d import View3D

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

    # -- GUI -> lab (called on viser's threads) ----------------------------------------------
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
            self.lab.update_params(changes)
        except (ValueError, LabUnavailableError) as exc:
            log.info("3D view: refused %s: %s", sorted(changes), exc)
            self.view.apply_params(self.lab.params())

    async def _control(self, command: dict[str, Any]) -> None:
        action = command.get("action")
        try:
            if not isinstance(action, str):
                raise ValueError("action: must be a string")
            self.lab.run_control(action)
        except (ValueError, LabUnavailableError) as exc:
            log.info("3D view: refused control %r: %s", action, exc)


def _log_failure(future: Future[None]) -> None:
    if not future.cancelled() and future.exception() is not None:
        log.error("3D view: a GUI change failed", exc_info=future.exception())


async def start_view(lab: Lab, *, internal_port: int = 0) -> ViewBridge | None:
    """Start the 3D view and subscribe it to ``lab``; None (logged) if viser cannot start.

    viser is imported, and its server started, in worker threads: the event loop keeps answering
    and stepping the lab meanwhile.
    """
    try:
        await asyncio.to_thread(importlib.import_module, "app.view3d")
        bridge = ViewBridge(lab, asyncio.get_running_loop(), internal_port=internal_port)
        port = await asyncio.to_thread(bridge.start)
    except Exception:
        log.exception("3D view: viser did not start; /viser/ is unavailable")
        return None
    bridge.subscriber = attach_view(lab, bridge.view)
    log.info("3D view: viser on internal port 127.0.0.1:%d, served under /viser/", port)
    return bridge


async def stop_view(lab: Lab, bridge: ViewBridge | None) -> None:
    """Unsubscribe and stop the 3D view (its blocking stop runs in a worker thread)."""
    if bridge is None:
        return
    if bridge.subscriber is not None:
        lab.hub.unsubscribe(bridge.subscriber)
        bridge.subscriber = None
    try:
        await asyncio.to_thread(bridge.stop)
    except Exception:
        log.exception("3D view: viser did not stop cleanly")
