"""The live lab: one object that wires the pacer, the hub, the history and the control.

The four parts do not know each other. Here the pacer's step advances :attr:`Control.sim` and
hands the row to the history and to the next ``frames`` message. Each client gets the rows every
40 ms (:data:`MESSAGE_PERIOD_S`, two ticks at x1); the clients are split into as many phases
(:meth:`Hub.set_phases`) and each tick sends to one phase only, so the sends that follow a tick
are half of them, not all of them every other tick. Once per tick, after those sends, the newest
frame goes to the hub's local subscribers (the 3D view), and a waiting ``state`` or ``params``
broadcast to the viewers of the tick's phase.

A ``frames`` message carries rows only (values in schema order): the field names travel once, in
``hello`` and in a ``schema`` message whenever they change. Each layout of fields has a number,
:attr:`Lab.schema_id`, sent with the names and with every ``frames`` message, so a client maps a
row to names only with the layout the row was written in.
Changes from the API go straight to :class:`~app.control.Control`, between two steps; their
``params`` (and the ``state``) broadcasts reach the controllers at once and each phase of viewers
with its next ``frames`` message (:meth:`Hub.flush`). A restart
(reset or preset) is known by :attr:`Control.epoch` and handled in :meth:`Lab._restarted` only.
"""

from __future__ import annotations

import asyncio
import contextlib
import logging
import math
import time
from collections.abc import Mapping
from typing import Any

from .control import Control, check_action, check_seed
from .history import HISTORY_FRAMES, History
from .hub import CLIENT_QUEUE_MAX, MIN_BROADCAST_INTERVAL_S, Client, Hub, Sender, Subscriber
from .pacer import Pacer
from .schemas import presets_info, safe_text, spec_info

log = logging.getLogger(__name__)

#: Shortest interval between two ``frames`` messages (25 per second at most).
MESSAGE_PERIOD_S: float = 0.04
#: A ``state`` message goes out at least this often while running.
STATE_PERIOD_S: float = 0.5


class LabUnavailableError(RuntimeError):
    """The loop is not running."""


class Lab:
    """One live flight, its clock, its history and its audience.

    Parameters
    ----------
    preset, seed : str, int
        The flight to start from.
    running : bool
        Step as soon as :meth:`start` is called (otherwise paused).
    history_frames, client_queue : int
        Bounds of the history and of each client's queue.
    """

    def __init__(self, *, preset: str = "paper", seed: int = 0, running: bool = True,
                 history_frames: int = HISTORY_FRAMES,
                 client_queue: int = CLIENT_QUEUE_MAX) -> None:
        self.control = Control(preset, seed)
        self.history = History(history_frames)
        self.pacer = Pacer(self._step, self.control.sim.config.sample_time_s,
                           after_tick=self._after_tick, idle=self._idle, on_error=self._fail,
                           running=running)
        self.hub = Hub({"params": self._params_message, "state": self._state_message},
                       client_queue=client_queue, on_change=self.pacer.wake)
        self.error: str | None = None
        self._task: asyncio.Task[None] | None = None
        # Rows not yet sent, per phase of the fan-out (see _after_tick).
        self._pending: list[list[list[float]]] = [[]]
        self._tick = 0
        self._latest: list[float] | None = None
        self._newest_wall_s = 0.0
        self._fields: tuple[str, ...] = ()
        #: Number of the current layout of fields (bumped whenever the names change).
        self.schema_id = -1
        self._set_fields()

    # -- lifecycle ----------------------------------------------------------------------------
    async def start(self) -> None:
        """Start the loop task on the running event loop."""
        if self._task is None or self._task.done():
            self._task = asyncio.create_task(self.pacer.run(), name="tetherlab-lab")
            log.info("simulation loop started (preset %s, seed %d)", self.control.preset_name,
                     self.control.sim.seed)

    async def stop(self) -> None:
        """Cancel the loop task."""
        task, self._task = self._task, None
        if task is not None:
            task.cancel()
            with contextlib.suppress(asyncio.CancelledError):
                await task
            log.info("simulation loop stopped")

    @property
    def alive(self) -> bool:
        """True while the loop task runs."""
        return self._task is not None and not self._task.done()

    def _require_alive(self) -> None:
        if not self.alive:
            raise LabUnavailableError("server: the simulation loop is not running")

    # -- reading --------------------------------------------------------------------------------
    @property
    def field_names(self) -> tuple[str, ...]:
        """Names of the frame's fields, in column order."""
        return self._fields

    def schema(self) -> list[dict[str, str]]:
        """The frame's fields as ``{name, unit, meaning}`` dictionaries."""
        return self.control.sim.schema()

    def params(self) -> dict[str, Any]:
        """Every flat parameter of the flight, plus ``speed``."""
        return {**self.control.params(), "speed": self.pacer.speed}

    def state(self) -> dict[str, Any]:
        """Running flag, time, speed, measured real-time factor, clients, faults and timing."""
        sim, pacer = self.control.sim, self.pacer
        return {
            "running": pacer.running, "t_s": float(sim.t_s), "speed": pacer.speed,
            "rtf": pacer.rtf(), "clients": len(self.hub),
            "fault": self._fault_bits(self._fault_idx),
            "twin_fault": self._fault_bits(self._twin_fault_idx),
            "preset": self.control.preset_name, "seed": sim.seed, "epoch": self.control.epoch,
            "error": self.error, "frames": len(self.history),
            "sample_time_s": sim.config.sample_time_s,
            "lateness_p99_ms": pacer.lateness_p99_ms(), "skipped_ticks": pacer.skipped,
            "dropped": self.hub.dropped, "notices": self._notices(),
        }

    def hello(self) -> dict[str, Any]:
        """The first message a websocket client receives (the names of the rows to come)."""
        return {"type": "hello", "schema": self.schema(), "schema_id": self.schema_id,
                "params": self.params(), "state": self.state(), "presets": presets_info(),
                "spec": spec_info()}

    # -- changes (applied at once: we are between two steps) ----------------------------------
    def update_params(self, changes: Mapping[str, Any]) -> dict[str, Any]:
        """Apply flat parameter changes and/or ``speed``; :meth:`params` after them.

        Raises ``ValueError("<field>: <reason>")`` (nothing changed) or
        :class:`LabUnavailableError`.
        """
        self._require_alive()
        speed = self.control.apply(changes)
        if speed is not None and speed != self.pacer.speed:
            self.pacer.set_speed(speed)
            self.hub.mark("state")
        self.hub.mark("params")
        self._housekeeping()
        return self.params()

    def run_control(self, action: str, seed: int | None = None) -> dict[str, Any]:
        """``start``, ``pause``, ``step`` or ``reset`` (optionally with a new seed); :meth:`state`."""
        self._require_alive()
        check_action(action)
        check_seed(seed)
        if action == "start":
            if not self.pacer.running:
                self.error = None
                self.pacer.start()
        elif action == "pause":
            self.pacer.pause()
            self._flush_frames()
        elif action == "step":
            self.pacer.pause()
            self._flush_frames()
            try:
                self.pacer.step_once()
            except Exception as exc:
                log.exception("single step failed")
                self._fail(exc)
            self._flush_frames()
            self._publish_frame()
        else:
            self.control.reset(seed)
            self._restarted()
        self.hub.mark("state")
        self._housekeeping()
        return self.state()

    def preset(self, name: str, seed: int | None = None) -> dict[str, Any]:
        """Restart from the named scenario (with the twin), keeping the seed by default."""
        self._require_alive()
        self.control.preset(name, seed)
        self._restarted()
        self.hub.mark("params")
        self._housekeeping()
        return self.state()

    def _restarted(self) -> None:
        """After a reset or preset (a new epoch): empty history, schema broadcast if changed."""
        self._pending = [[] for _ in self._pending]
        self._latest = None
        self.error = None
        old = self.schema_id
        self._set_fields()
        if self.schema_id != old:  # queued before any row of the new layout
            self.hub.publish("schema", {"type": "schema", "schema": self.schema(),
                                        "schema_id": self.schema_id})
        self.pacer.set_sample_time(self.control.sim.config.sample_time_s)
        self.hub.mark("state")

    # -- websocket clients ----------------------------------------------------------------------
    def connect(self, send: Sender, *, hello_extra: Mapping[str, Any] | None = None,
                role: str = "controller") -> Client:
        """Register a websocket client; its queue starts with ``hello`` (plus ``hello_extra``)."""
        return self.hub.connect(send, lambda: {**self.hello(), **(hello_extra or {})}, role)

    def subscribe(self, subscriber: Subscriber) -> None:
        """Add a local subscriber (the 3D view): like a client's hello, it is shown the current
        params, state and newest frame at once, then everything the hub publishes."""
        self.hub.subscribe(subscriber)
        self.hub.deliver_to(subscriber, "params", self._params_message())
        self.hub.deliver_to(subscriber, "state", self._state_message())
        if self._latest is not None:
            self.hub.deliver_to(subscriber, "frame",
                                dict(zip(self._fields, self._latest, strict=False)))

    # -- the pacer's callbacks ------------------------------------------------------------------
    def _step(self) -> None:
        row = self.control.sim.step_row()
        self._newest_wall_s = time.time()
        self.history.append(row)
        for rows in self._pending:
            rows.append(row)
        self._latest = row

    def _after_tick(self, stepped: bool) -> None:
        # A client gets a frames message every n ticks (MESSAGE_PERIOD_S); the clients are split
        # into n phases, one phase's message per tick, so the fan-out that follows a tick (each
        # client's own send) is 1/n of the clients, not all of them every n-th tick.
        n = max(1, round(MESSAGE_PERIOD_S / self.pacer.period_s))
        if n != len(self._pending):
            self._flush_frames()
            self._pending = [[] for _ in range(n)]
            self.hub.set_phases(n)
        phase = self._tick % n
        self._flush_frames(phase)
        self._tick += 1
        # Called after the clients' pumps were woken, so these run after their sends: the 3D
        # view's update and a state or params broadcast to this phase's viewers never delay the
        # frames (queued at once, a broadcast would go out between one viewer's frames and the
        # next's).
        loop = asyncio.get_running_loop()
        if stepped:
            loop.call_soon(self._publish_frame)
        loop.call_soon(self._housekeeping_after_tick, phase)

    def _idle(self) -> float:
        self._housekeeping()
        return MIN_BROADCAST_INTERVAL_S if self.hub.pending() else STATE_PERIOD_S

    def _fail(self, exc: BaseException) -> None:
        self.error = safe_text(f"{type(exc).__name__}: {exc}")
        self.pacer.pause()
        self.hub.mark("state")
        with contextlib.suppress(Exception):
            self._flush_frames()

    def _housekeeping_after_tick(self, phase: int) -> None:
        # Called from the event loop, outside the pacer: a failure is the loop's, as in a tick.
        try:
            self._housekeeping(phase)
        except Exception as exc:
            log.exception("broadcast after a tick failed; pausing")
            self._fail(exc)

    def _housekeeping(self, phase: int | None = None) -> None:
        """Ask for the periodic ``state``; send the coalesced broadcasts that are due.

        Running, the viewers of the tick's phase get them after their frames (none between
        ticks: a change from the API reaches the controllers at once and the viewers with their
        next frames); sent to 200 viewers at once, they cost a tick's worth of sends on top of its
        frames, and the next tick starts late. Paused, everything goes at once.

        Parameters
        ----------
        phase : int, optional
            The tick's phase of the fan-out; None between ticks.
        """
        running = self.pacer.running
        if running and time.monotonic() - self.hub.last_sent("state") >= STATE_PERIOD_S:
            self.hub.mark("state")
        if not running:
            self.hub.flush()
        else:
            self.hub.flush(() if phase is None else (phase,))

    def _flush_frames(self, phase: int | None = None) -> None:
        """Send the rows not yet sent to the clients of ``phase`` (None: to every client)."""
        for p in range(len(self._pending)) if phase is None else (phase,):
            rows = self._pending[p]
            if rows:
                self._pending[p] = []
                self.hub.publish("frames", {
                    "type": "frames", "epoch": self.control.epoch, "schema_id": self.schema_id,
                    "rows": rows, "sent_wall_s": self._newest_wall_s}, phase=p)

    def _publish_frame(self) -> None:
        if self._latest is not None and self.hub.has_subscribers:
            self.hub.publish("frame", dict(zip(self._fields, self._latest, strict=False)))

    # -- helpers --------------------------------------------------------------------------------
    def _params_message(self) -> dict[str, Any]:
        return {"type": "params", "params": self.params()}

    def _state_message(self) -> dict[str, Any]:
        return {"type": "state", "state": self.state()}

    def _set_fields(self) -> None:
        fields = tuple(self.control.sim.field_names)
        if fields != self._fields:
            self._fields = fields
            self.schema_id += 1
        self.history.restart(self._fields)
        index = {name: i for i, name in enumerate(self._fields)}
        self._fault_idx = index.get("fault")
        self._twin_fault_idx = index.get("twin_fault")

    def _fault_bits(self, idx: int | None) -> int:
        row = self._latest
        if row is None or idx is None:
            return 0
        value = row[idx]
        return int(value) if math.isfinite(value) else 0

    def _notices(self) -> list[str]:
        try:
            return [safe_text(str(n)) for n in self.control.sim.notices()]
        except Exception:  # a notice is commentary: it never breaks the state
            log.debug("notices() failed", exc_info=True)
            return []
