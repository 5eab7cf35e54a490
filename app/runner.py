"""The live simulation loop and the fan-out of its telemetry to websocket clients.

One :class:`Runner` owns one :class:`~sim_core.Simulation` (always with the fixed-gain twin) and one
asyncio task that steps it in real time:

* ticks are scheduled on absolute deadlines ``t0 + k P`` (``P`` = the sample time, or
  ``T / speed`` below x1), so timing errors never accumulate; after an overrun the missed ticks
  are skipped rather than caught up in a burst;
* above x1 a tick does several steps (x10: ten per 20 ms tick), yielding to the event loop between
  steps so a tick never blocks it for more than one step (about a millisecond);
* every change (parameters, speed, control, preset) is a command queued by the API and executed by
  the loop between two steps; parameters are validated when they are submitted, so the API can
  refuse bad input at once, and the caller waits until the change is in effect;
* frames go out batched, at most 25 messages a second (x1: two frames every 40 ms), each message
  encoded once and the same text queued to every client. A client's queue holds at most
  :data:`CLIENT_QUEUE_MAX` messages and drops its oldest frames when full, so a stalled client costs
  a bounded amount of memory and never delays the loop or other clients;
* an attached view (:meth:`Runner.attach_view`, the viser 3D view) gets the newest frame once per
  tick (``view.update(frame)``, at most 50 Hz whatever the speed) and every ``params``/``state``
  broadcast (``apply_params``/``apply_state``); its errors are logged and never stop the loop.
"""

from __future__ import annotations

import asyncio
import contextlib
import dataclasses
import logging
import math
import time
from array import array
from collections import deque
from collections.abc import Awaitable, Callable, Iterator, Mapping
from dataclasses import dataclass, field
from typing import Any, Protocol

from sim_core import SimConfig, Simulation, scenarios
from sim_core import params as sim_params
from sim_core.params import apply_changes, flat_params

from .schemas import (
    ACTIONS,
    SEED_MAX,
    check_speed,
    dumps,
    presets_info,
    safe_text,
    spec_info,
    without_echo,
)

log = logging.getLogger(__name__)

#: Frames kept for ``GET /api/telemetry.csv``: ten minutes at 50 Hz.
HISTORY_FRAMES: int = 30_000
#: Messages a client's send queue holds before it drops its oldest frames.
CLIENT_QUEUE_MAX: int = 50
#: Bytes a client's send queue holds at most (the oldest frames go first beyond it).
CLIENT_QUEUE_MAX_BYTES: int = 1024 * 1024
#: Websocket clients served at once per role by default; more are refused (close code 1013,
#: try again later). The server sets its own caps per role (:meth:`Runner.set_limits`).
MAX_CLIENTS: int = 200
#: Client roles: ``viewer`` (no control) and ``controller``; each has its own cap.
ROLES: tuple[str, ...] = ("viewer", "controller")
#: Integers beyond this magnitude are out of range for every parameter (checked before any float
#: conversion, which would overflow).
_INT_LIMIT: int = 2**63
#: Shortest interval between two ``frames`` messages (25 per second at most).
MESSAGE_PERIOD_S: float = 0.04
#: A ``state`` message goes out at least this often while running.
STATE_PERIOD_S: float = 0.5
#: ``state`` and ``params`` broadcasts are coalesced to at most one per this interval.
MIN_BROADCAST_INTERVAL_S: float = 0.1
#: Tick lateness samples kept for the percentile (10 s at x1).
LATENESS_WINDOW: int = 500
#: Window of the real-time-factor measurement.
RTF_WINDOW_S: float = 2.0
#: How long an API call waits for the loop to execute its command.
COMMAND_TIMEOUT_S: float = 5.0

#: A failing view is logged on its first error and then every this many errors.
VIEW_ERROR_LOG_EVERY: int = 1000

Sender = Callable[[str], Awaitable[None]]


class FrameView(Protocol):
    """What the loop feeds (the viser 3D view, :class:`app.view3d.View3D`).

    Each method is called on the loop's thread and must return quickly (well under a millisecond
    for ``update``).
    """

    def update(self, frame: Mapping[str, float]) -> None:
        """Show one telemetry frame (field name -> value)."""

    def apply_params(self, params: Mapping[str, Any]) -> None:
        """Show the current parameters (after every change, from any source)."""

    def apply_state(self, state: Mapping[str, Any]) -> None:
        """Show the run state."""


class RunnerUnavailableError(RuntimeError):
    """The loop is not running or did not take a command in time."""


def encode(obj: Any) -> str:
    """One outgoing message as JSON text (NaN and infinities as ``null``)."""
    return dumps(obj).decode()


def live_config(name: str) -> SimConfig:
    """The preset ``name`` as the live server flies it: with the fixed-gain twin."""
    return dataclasses.replace(scenarios.get(name), twin=True)


# --------------------------------------------------------------------------------------------
# one client
# --------------------------------------------------------------------------------------------


class Client:
    """A websocket client's bounded outgoing queue and the coroutine that drains it.

    Parameters
    ----------
    send : callable
        ``await send(text)`` delivers one message (the websocket's ``send_text``).
    maxsize : int
        Queue length; when full, the oldest ``frames`` message is dropped (or, if the queue holds
        none, the oldest message of any kind).
    maxbytes : int
        The same rule applies while the queued text exceeds this many characters.
    """

    def __init__(self, send: Sender, maxsize: int = CLIENT_QUEUE_MAX,
                 maxbytes: int = CLIENT_QUEUE_MAX_BYTES) -> None:
        self._send = send
        self._items: deque[tuple[str, str]] = deque()
        self._ready = asyncio.Event()
        self.maxsize = maxsize
        self.maxbytes = maxbytes
        self.queued_bytes = 0
        self.dropped = 0
        self.sent = 0
        self.role = "controller"
        # Error replies: at most one waits in the queue; refusals meanwhile are counted and
        # reported in one "N messages refused: <reason>" message after it is sent.
        self._error_waiting = False
        self._refused = 0
        self._refused_last = ""
        self.refused_total = 0

    def __len__(self) -> int:
        return len(self._items)

    def offer(self, kind: str, text: str) -> bool:
        """Queue one message without ever waiting.

        Parameters
        ----------
        kind : str
            The message's ``type`` (``frames`` are the first to be dropped).
        text : str
            The encoded message.

        Returns
        -------
        bool
            True if an older message had to be dropped to make room.
        """
        dropped = False
        while self._items and (len(self._items) >= self.maxsize
                               or self.queued_bytes + len(text) > self.maxbytes):
            self._drop_one()
            dropped = True
        self._items.append((kind, text))
        self.queued_bytes += len(text)
        self._ready.set()
        return dropped

    def refuse(self, message: Mapping[str, Any]) -> None:
        """Queue an ``error`` reply; while one is still waiting, count this one instead.

        A flood of bad messages thus gets every refusal accounted for: the waiting reply, then one
        ``{"type": "error", "error": "N messages refused: <last reason>"}`` once it has been sent,
        and so on. Nothing is dropped silently, and the queue holds at most one error.
        """
        self.refused_total += 1
        if self._error_waiting:
            self._refused += 1
            self._refused_last = str(message.get("error", ""))
            return
        self._error_waiting = True
        self.offer("error", encode(dict(message)))

    def _after_error_sent(self) -> None:
        self._error_waiting = False
        if self._refused:
            n, self._refused = self._refused, 0
            self.refused_total -= 1  # the summary is not itself a refusal
            self.refuse({"type": "error",
                         "error": f"{n} messages refused: {self._refused_last}"[:300]})

    def _drop_one(self) -> None:
        """Drop the oldest ``frames`` message, or the oldest message if there is none."""
        for i, (k, queued) in enumerate(self._items):
            if k == "frames":
                kind, text = k, queued
                del self._items[i]
                break
        else:
            kind, text = self._items.popleft()
        self.queued_bytes -= len(text)
        self.dropped += 1
        if kind == "error":  # only when the queue holds nothing else: counted, not lost
            self._error_waiting = False
            self._refused += 1
            self._refused_last = self._refused_last or "message refused"

    async def pump(self) -> None:
        """Send queued messages in order, forever (cancel to stop; send errors propagate)."""
        while True:
            while not self._items:
                self._ready.clear()
                await self._ready.wait()
            kind, text = self._items.popleft()
            self.queued_bytes -= len(text)
            await self._send(text)
            self.sent += 1
            if kind == "error":
                self._after_error_sent()


# --------------------------------------------------------------------------------------------
# the loop
# --------------------------------------------------------------------------------------------


@dataclass
class _Command:
    kind: str
    args: dict[str, Any]
    future: asyncio.Future[Any] = field(repr=False)


def _retrieve(fut: asyncio.Future[Any]) -> None:
    """Mark a command's exception as retrieved (its caller may have given up waiting)."""
    if not fut.cancelled():
        fut.exception()


class Runner:
    """The real-time loop around one simulation, its history and its websocket clients.

    Parameters
    ----------
    preset : str
        Scenario to start from (see :data:`sim_core.scenarios.NAMES`).
    seed : int
        Initial random seed.
    running : bool
        Start stepping as soon as :meth:`start` is called (otherwise paused).
    history_frames : int
        Frames kept for :meth:`history`.
    client_queue : int
        Per-client send queue length.
    """

    def __init__(self, *, preset: str = "paper", seed: int = 0, running: bool = True,
                 history_frames: int = HISTORY_FRAMES,
                 client_queue: int = CLIENT_QUEUE_MAX) -> None:
        self._sim = Simulation(live_config(preset), seed=seed)
        self._preset = preset
        self._speed = 1.0
        self._running = running
        self._epoch = 0
        self._error: str | None = None
        self._client_queue = client_queue
        self._clients: set[Client] = set()
        self._limits: dict[str, int] = dict.fromkeys(ROLES, MAX_CLIENTS)
        self._history: deque[array[float]] = deque(maxlen=history_frames)
        self._pending_rows: list[list[float]] = []
        self._newest_wall_s = 0.0
        self._latest: list[float] | None = None
        self._commands: deque[_Command] = deque()
        self._projected_config = self._sim.config
        self._wake = asyncio.Event()
        self._task: asyncio.Task[None] | None = None
        self._view: FrameView | None = None
        self._view_errors = 0
        # schedule
        self._t0 = 0.0
        self._k = 0
        self._period = self._sim.config.sample_time_s
        self._ticks_per_msg = 2
        self._ticks_since_msg = 0
        self._schedule_gen = 0
        # measurements
        self._lateness: deque[float] = deque(maxlen=LATENESS_WINDOW)
        self._rtf_samples: deque[tuple[float, int]] = deque()
        self._steps_total = 0
        self._skipped = 0
        self._dropped = 0
        # broadcasts
        self._state_dirty = False
        self._params_dirty = False
        self._last_state_s = -math.inf
        self._last_params_s = -math.inf
        self._set_fields()

    # -- lifecycle ----------------------------------------------------------------------------
    async def start(self) -> None:
        """Start the loop task on the running event loop."""
        if self._task is None or self._task.done():
            self._task = asyncio.create_task(self._main(), name="tetherlab-runner")
            log.info("simulation loop started (preset %s, seed %d)", self._preset, self._sim.seed)

    async def stop(self) -> None:
        """Cancel the loop task and fail any command still waiting."""
        task, self._task = self._task, None
        if task is not None:
            task.cancel()
            with contextlib.suppress(asyncio.CancelledError):
                await task
        while self._commands:
            cmd = self._commands.popleft()
            if not cmd.future.done():
                cmd.future.set_exception(RunnerUnavailableError("server: shutting down"))
        log.info("simulation loop stopped")

    @property
    def alive(self) -> bool:
        """True while the loop task runs."""
        return self._task is not None and not self._task.done()

    # -- reading --------------------------------------------------------------------------------
    @property
    def field_names(self) -> tuple[str, ...]:
        """Names of the frame's fields, in column order."""
        return self._fields

    @property
    def clients(self) -> int:
        """Number of connected websocket clients."""
        return len(self._clients)

    def schema(self) -> list[dict[str, str]]:
        """The frame's fields as ``{name, unit, meaning}`` dictionaries."""
        return self._sim.schema()

    def params(self) -> dict[str, Any]:
        """Every flat parameter of the flight, plus ``speed``."""
        return {**flat_params(self._sim.config), "speed": self._speed}

    def state(self) -> dict[str, Any]:
        """Running flag, time, speed, measured real-time factor, clients, faults and timing."""
        latest = self._latest
        return {
            "running": self._running,
            "t_s": float(self._sim.t_s),
            "speed": self._speed,
            "rtf": self._rtf(),
            "clients": len(self._clients),
            "fault": self._fault_bits(latest, self._fault_idx),
            "twin_fault": self._fault_bits(latest, self._twin_fault_idx),
            "preset": self._preset,
            "seed": self._sim.seed,
            "epoch": self._epoch,
            "error": self._error,
            "frames": len(self._history),
            "sample_time_s": self._sim.config.sample_time_s,
            "lateness_p99_ms": self.lateness_p99_ms(),
            "skipped_ticks": self._skipped,
            "dropped": self._dropped,
            "notices": self._notices(),
        }

    def _notices(self) -> list[str]:
        notices = getattr(self._sim, "notices", None)
        if notices is None:
            return []
        try:
            return [safe_text(str(n)) for n in notices()]
        except Exception:  # a notice is commentary: it never breaks the state
            log.debug("notices() failed", exc_info=True)
            return []

    def hello(self) -> dict[str, Any]:
        """The first message a websocket client receives."""
        return {"type": "hello", "schema": self.schema(), "params": self.params(),
                "state": self.state(), "presets": presets_info(), "spec": spec_info()}

    def history(self) -> tuple[tuple[str, ...], list[array[float]]]:
        """A snapshot of the field names and the buffered frames (oldest first).

        The rows are shared, never modified, so the snapshot costs one list of references.
        """
        return self._fields, list(self._history)

    def lateness_p99_ms(self) -> float:
        """99th percentile of tick lateness over the last :data:`LATENESS_WINDOW` ticks, ms."""
        if not self._lateness:
            return 0.0
        ordered = sorted(self._lateness)
        return 1e3 * ordered[max(0, math.ceil(0.99 * len(ordered)) - 1)]

    # -- commands -------------------------------------------------------------------------------
    async def update_params(self, changes: Mapping[str, Any]) -> dict[str, Any]:
        """Validate flat parameter changes now, apply them between two steps.

        Parameters
        ----------
        changes : mapping
            Flat parameter names (:data:`sim_core.params.FLAT_PARAMS`, ``wind_dir_deg``) and/or
            ``speed`` mapped to new values.

        Returns
        -------
        dict
            :meth:`params` once the change is in effect.

        Raises
        ------
        ValueError
            ``"<field>: <reason>"``; nothing is changed then.
        RunnerUnavailableError
            The loop did not take the change.
        """
        speed, sim_changes, new = self._validate_params(changes)
        self._projected_config = new
        return await self._submit("params", speed=speed, changes=sim_changes)

    async def control(self, action: str, seed: int | None = None) -> dict[str, Any]:
        """``start``, ``pause``, ``step`` or ``reset`` (optionally with a new seed).

        Returns
        -------
        dict
            :meth:`state` after the action.

        Raises
        ------
        ValueError
            ``"action: ..."`` or ``"seed: ..."`` for bad arguments.
        """
        if action not in ACTIONS:
            raise ValueError(f"action: must be one of {', '.join(ACTIONS)}")
        _check_seed(seed)
        return await self._submit("control", action=action, seed=seed)

    async def preset(self, name: str, seed: int | None = None) -> dict[str, Any]:
        """Restart the flight from the named scenario (with the twin), keeping the seed by default.

        Returns
        -------
        dict
            :meth:`state` after the restart.

        Raises
        ------
        ValueError
            ``"name: ..."`` for an unknown preset, ``"seed: ..."`` for a bad seed.
        """
        if name not in scenarios.NAMES:
            raise ValueError(f"name: must be one of {', '.join(scenarios.NAMES)}")
        _check_seed(seed)
        self._projected_config = live_config(name)
        return await self._submit("preset", name=name, seed=seed)

    def _validate_params(self, changes: Mapping[str, Any]
                         ) -> tuple[float | None, dict[str, Any], SimConfig]:
        if not isinstance(changes, Mapping):
            raise ValueError("params: must be a JSON object mapping parameter names to values")
        base = self._projected_config
        known = _known_names(base)
        for name, value in changes.items():
            # An unknown name is never repeated (it may hold anything, lone surrogates included).
            if not isinstance(name, str) or name not in known:
                raise ValueError("params: unknown parameter name")
            if isinstance(value, int) and not isinstance(value, bool) \
                    and not -_INT_LIMIT <= value <= _INT_LIMIT:
                raise ValueError(f"{name}: out of range")
        sim_changes = dict(changes)
        speed = check_speed(sim_changes.pop("speed")) if "speed" in sim_changes else None
        try:
            new = apply_changes(base, sim_changes) if sim_changes else base
        except ValueError as exc:
            raise ValueError(without_echo(str(exc))) from None
        except Exception as exc:  # a defect in a check must not become a 500 or crash the loop
            log.exception("unexpected error validating %s", sorted(sim_changes))
            field = next(iter(sim_changes)) if len(sim_changes) == 1 else "params"
            raise ValueError(f"{field}: cannot be applied ({type(exc).__name__})") from None
        if not new.twin:
            raise ValueError("twin: the live server always flies the fixed-gain twin")
        if new.sample_time_s != base.sample_time_s:
            raise ValueError("sample_time_s: cannot change during a run")
        return speed, sim_changes, new

    async def _submit(self, kind: str, **args: Any) -> dict[str, Any]:
        if not self.alive:
            self._projected_config = self._sim.config
            raise RunnerUnavailableError("server: the simulation loop is not running")
        fut: asyncio.Future[Any] = asyncio.get_running_loop().create_future()
        fut.add_done_callback(_retrieve)
        self._commands.append(_Command(kind, args, fut))
        self._wake.set()
        try:
            return await asyncio.wait_for(asyncio.shield(fut), COMMAND_TIMEOUT_S)
        except TimeoutError:
            raise RunnerUnavailableError("server: the simulation loop did not respond") from None

    # -- the attached view ----------------------------------------------------------------------
    def attach_view(self, view: FrameView | None) -> None:
        """Feed ``view`` from now on (None detaches); it is shown the current params and state."""
        self._view = view
        self._view_errors = 0
        if view is None:
            return
        self._view_call(view.apply_params, self.params())
        self._view_call(view.apply_state, self.state())
        self._feed_view()

    def _view_call(self, method: Callable[[Any], None], arg: Any) -> None:
        try:
            method(arg)
        except Exception:
            self._view_errors += 1
            if self._view_errors % VIEW_ERROR_LOG_EVERY == 1:
                log.exception("3D view: %s failed (%d errors so far); the loop goes on",
                              getattr(method, "__name__", "call"), self._view_errors)

    def _feed_view(self) -> None:
        """Show the newest frame in the attached view (once per tick, after stepping)."""
        view, row = self._view, self._latest
        if view is None or row is None:
            return
        self._view_call(view.update, dict(zip(self._fields, row, strict=False)))

    # -- websocket clients ----------------------------------------------------------------------
    @property
    def full(self) -> bool:
        """True when no role has room left."""
        return not any(self.has_room(role) for role in ROLES)

    def set_limits(self, limits: Mapping[str, int]) -> None:
        """Websocket clients served at once, per role (``viewer``, ``controller``)."""
        self._limits.update({k: int(v) for k, v in limits.items() if k in ROLES})

    def role_count(self, role: str) -> int:
        """Connected clients of ``role``."""
        return sum(1 for c in self._clients if c.role == role)

    def has_room(self, role: str) -> bool:
        """True while fewer than the cap of ``role`` are connected."""
        return self.role_count(role) < self._limits.get(role, MAX_CLIENTS)

    def connect(self, send: Sender, *, hello_extra: Mapping[str, Any] | None = None,
                role: str = "controller") -> Client:
        """Register a websocket client; its queue starts with the ``hello`` message.

        Parameters
        ----------
        send : callable
            ``await send(text)`` for one message.
        hello_extra : mapping, optional
            Keys added to this client's ``hello`` (e.g. its ``access``).

        Returns
        -------
        Client
            Run ``await client.pump()`` to deliver its messages; call :meth:`disconnect` at the end.
        """
        client = Client(send, self._client_queue)
        client.role = role
        self._clients.add(client)  # first, so that the hello's client count includes it
        hello = self.hello()
        if hello_extra:
            hello.update(hello_extra)
        client.offer("hello", encode(hello))
        self._state_dirty = True
        self._wake.set()
        return client

    def disconnect(self, client: Client) -> None:
        """Forget a client (idempotent)."""
        if client in self._clients:
            self._clients.discard(client)
            self._state_dirty = True
            self._wake.set()

    def send_to(self, client: Client, message: dict[str, Any]) -> None:
        """Queue a message for one client only (``error`` replies via :meth:`Client.refuse`)."""
        if message.get("type") == "error":
            client.refuse(message)
            return
        if client.offer(str(message.get("type", "")), encode(message)):
            self._dropped += 1

    def _broadcast(self, kind: str, text: str) -> None:
        for client in self._clients:
            if client.offer(kind, text):
                self._dropped += 1

    # -- the loop -------------------------------------------------------------------------------
    async def _main(self) -> None:
        self._reanchor(time.monotonic())
        while True:
            try:
                if self._running:
                    await self._tick()
                else:
                    await self._idle()
            except asyncio.CancelledError:
                raise
            except Exception as exc:
                log.exception("simulation loop error; pausing")
                self._fail(exc)

    async def _idle(self) -> None:
        self._drain()
        self._housekeeping(time.monotonic())
        if self._running:
            return
        self._wake.clear()
        if self._commands:
            return
        dirty = self._state_dirty or self._params_dirty
        with contextlib.suppress(TimeoutError):
            await asyncio.wait_for(self._wake.wait(),
                                   MIN_BROADCAST_INTERVAL_S if dirty else STATE_PERIOD_S)

    async def _tick(self) -> None:
        deadline = self._t0 + self._k * self._period
        while (delay := deadline - time.monotonic()) > 0:
            await asyncio.sleep(delay)
        now = time.monotonic()
        late = now - deadline
        if late >= self._period:  # overrun: skip the missed ticks instead of bursting
            missed = int(late / self._period)
            self._k += missed
            self._skipped += missed
            late -= missed * self._period
        self._lateness.append(late)
        gen = self._schedule_gen
        steps_before = self._steps_total
        n = self._steps_in_tick(self._k)
        for i in range(n):
            self._drain()
            if not self._running or gen != self._schedule_gen:
                break
            self._step_once()
            if i + 1 < n:
                await asyncio.sleep(0)
        self._k += 1
        self._ticks_since_msg += 1
        if self._ticks_since_msg >= self._ticks_per_msg:
            self._flush_frames()
        if self._steps_total != steps_before:
            self._feed_view()
        self._housekeeping(time.monotonic())

    def _steps_in_tick(self, k: int) -> int:
        s = self._speed
        if s <= 1.0:
            return 1
        return math.floor((k + 1) * s + 1e-9) - math.floor(k * s + 1e-9)

    def _reanchor(self, now: float) -> None:
        """Restart the schedule at ``now`` (resume, speed change, reset)."""
        T = self._sim.config.sample_time_s
        self._period = T if self._speed >= 1.0 else T / self._speed
        self._ticks_per_msg = max(1, round(MESSAGE_PERIOD_S / self._period))
        self._t0 = now
        self._k = 0
        self._ticks_since_msg = 0
        self._schedule_gen += 1

    def _step_once(self) -> None:
        row = self._sim.step_row()
        self._newest_wall_s = time.time()
        self._history.append(array("d", row))
        self._pending_rows.append(row)
        self._latest = row
        self._steps_total += 1

    def _flush_frames(self) -> None:
        self._ticks_since_msg = 0
        if not self._pending_rows:
            return
        rows, self._pending_rows = self._pending_rows, []
        if self._clients:
            self._broadcast("frames", encode({
                "type": "frames", "epoch": self._epoch, "fields": self._fields_list,
                "rows": rows, "sent_wall_s": self._newest_wall_s,
            }))

    def _housekeeping(self, now: float) -> None:
        if self._running:
            self._rtf_samples.append((now, self._steps_total))
            while self._rtf_samples and now - self._rtf_samples[0][0] > RTF_WINDOW_S:
                self._rtf_samples.popleft()
            if now - self._last_state_s >= STATE_PERIOD_S:
                self._state_dirty = True
        if self._params_dirty and now - self._last_params_s >= MIN_BROADCAST_INTERVAL_S:
            self._params_dirty = False
            self._last_params_s = now
            params = self.params()
            self._broadcast("params", encode({"type": "params", "params": params}))
            if self._view is not None:
                self._view_call(self._view.apply_params, params)
        if self._state_dirty and now - self._last_state_s >= MIN_BROADCAST_INTERVAL_S:
            self._state_dirty = False
            self._last_state_s = now
            state = self.state()
            self._broadcast("state", encode({"type": "state", "state": state}))
            if self._view is not None:
                self._view_call(self._view.apply_state, state)

    def _rtf(self) -> float:
        if not self._running or len(self._rtf_samples) < 2:
            return 0.0
        (w0, n0), (w1, n1) = self._rtf_samples[0], self._rtf_samples[-1]
        if w1 - w0 < 0.2:
            return 0.0
        return (n1 - n0) * self._sim.config.sample_time_s / (w1 - w0)

    def _fail(self, exc: BaseException) -> None:
        self._error = f"{type(exc).__name__}: {exc}"[:300]
        self._running = False
        self._rtf_samples.clear()
        self._state_dirty = True
        with contextlib.suppress(Exception):
            self._flush_frames()

    # -- command execution (in the loop, between steps) ----------------------------------------
    def _drain(self) -> None:
        if not self._commands:
            return
        while self._commands:
            cmd = self._commands.popleft()
            try:
                result = self._execute(cmd)
            except ValueError as exc:
                if not cmd.future.done():
                    cmd.future.set_exception(exc)
            except Exception as exc:
                log.exception("command %s failed", cmd.kind)
                if not cmd.future.done():
                    cmd.future.set_exception(RunnerUnavailableError(f"server: {cmd.kind} failed"))
                self._fail(exc)
            else:
                if not cmd.future.done():
                    cmd.future.set_result(result)
        self._projected_config = self._sim.config
        self._housekeeping(time.monotonic())

    def _execute(self, cmd: _Command) -> dict[str, Any]:
        args = cmd.args
        if cmd.kind == "params":
            if args["changes"]:
                self._sim.set_params(**args["changes"])
            speed = args["speed"]
            if speed is not None and speed != self._speed:
                self._speed = speed
                if self._running:
                    self._reanchor(time.monotonic())
                self._state_dirty = True
            self._params_dirty = True
            return self.params()
        if cmd.kind == "preset":
            seed = self._sim.seed if args["seed"] is None else args["seed"]
            self._sim = Simulation(live_config(args["name"]), seed=seed)
            self._preset = args["name"]
            self._restarted()
            self._params_dirty = True
            return self.state()
        action, seed = args["action"], args["seed"]
        if action == "start":
            if not self._running:
                self._running = True
                self._error = None
                self._rtf_samples.clear()
                self._reanchor(time.monotonic())
        elif action == "pause":
            if self._running:
                self._running = False
                self._rtf_samples.clear()
                self._flush_frames()
        elif action == "step":
            if self._running:
                self._running = False
                self._rtf_samples.clear()
            self._flush_frames()
            try:
                self._step_once()
            except Exception as exc:
                log.exception("single step failed")
                self._fail(exc)
            self._flush_frames()
            self._feed_view()
        elif action == "reset":
            self._sim.reset(seed)
            self._restarted()
        self._state_dirty = True
        return self.state()

    def _restarted(self) -> None:
        """After a reset or preset: new epoch, empty history, schema broadcast if it changed."""
        self._epoch += 1
        self._history.clear()
        self._pending_rows = []
        self._latest = None
        self._error = None
        old = self._fields
        self._set_fields()
        if self._fields != old:
            self._broadcast("schema", encode({"type": "schema", "schema": self.schema()}))
        if self._running:
            self._reanchor(time.monotonic())
        self._state_dirty = True

    def _set_fields(self) -> None:
        self._fields = tuple(self._sim.field_names)
        self._fields_list = list(self._fields)
        index = {name: i for i, name in enumerate(self._fields)}
        self._fault_idx = index.get("fault")
        self._twin_fault_idx = index.get("twin_fault")

    @staticmethod
    def _fault_bits(row: list[float] | None, idx: int | None) -> int:
        if row is None or idx is None:
            return 0
        value = row[idx]
        return int(value) if math.isfinite(value) else 0


def _known_names(config: SimConfig) -> frozenset[str]:
    """Every name ``PATCH /api/params`` accepts: the flat parameters, their aliases, ``speed``."""
    aliases = getattr(sim_params, "DEGREE_ALIASES", {"wind_dir_deg": None})
    return frozenset({*flat_params(config), *sim_params.FLAT_PARAMS, *aliases, "speed"})


def _check_seed(seed: Any) -> None:
    if seed is None:
        return
    if isinstance(seed, bool) or not isinstance(seed, int):
        raise ValueError("seed: must be an integer")
    if not 0 <= seed <= SEED_MAX:
        raise ValueError(f"seed: must be between 0 and {SEED_MAX}")


def csv_lines(names: tuple[str, ...], rows: list[array[float]],
              chunk: int = 20) -> Iterator[str]:
    """CSV text in chunks of ``chunk`` rows: a header of field names, values at ``repr`` precision.

    The format is ``tetherlab run``'s ``telemetry.csv`` (NaN as ``nan``). A chunk of 20 twin
    frames takes about 1.5 ms to format, so streaming them with a yield in between keeps the loop's
    timing; the full ten-minute history takes about 2 s.
    """
    yield ",".join(names) + "\n"
    for i in range(0, len(rows), chunk):
        yield "".join(",".join(map(repr, row)) + "\n" for row in rows[i:i + chunk])
