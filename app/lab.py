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
(reset, preset, lesson, replay) is known by :attr:`Control.epoch` and handled in
:meth:`Lab._restarted` only.

Lessons (:mod:`sim_core.lessons`): a fresh, paused lab has the default lesson loaded, ``ready`` at
t = 0. It runs when started (or by :meth:`Lab.run_lesson`) and pauses in the step whose next
time reaches the lesson's ``duration_s``: the rows are those of ``tetherlab run --duration D``.
Its summary (:func:`sim_core.summary.summarize_lesson`) is computed in a thread, off the loop;
the lesson is ``done`` once it is in. A parameter change keeps the lesson running and is marked
(the summary says ``"changed": true``); a preset, a replay, or a reset to another seed or
changed parameters ends it (no lesson: ``idle``); a reset of the lesson's own flight makes it
``ready`` again.

The timeline (:class:`~app.history.Marks`) marks parameter changes, lesson start and end,
resets and presets; while paused, :meth:`Lab.show_time` shows a buffered frame in the 3D view.
A replay (:class:`~app.control.Replay`) steps a recorded file's rows in place of the simulation.
"""

from __future__ import annotations

import asyncio
import contextlib
import logging
import math
import time
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from sim_core import SimConfig, lessons
from sim_core.params import flat_params
from sim_core.summary import summarize_lesson

from .control import Control, Replay, check_action, check_seed
from .history import HISTORY_FRAMES, History, Marks, Snapshot
from .hub import CLIENT_QUEUE_MAX, MIN_BROADCAST_INTERVAL_S, Client, Hub, Sender, Subscriber
from .pacer import Pacer
from .schemas import presets_info, safe_text, spec_info

log = logging.getLogger(__name__)

#: Shortest interval between two ``frames`` messages (25 per second at most).
MESSAGE_PERIOD_S: float = 0.04
#: A ``state`` message goes out at least this often while running.
STATE_PERIOD_S: float = 0.5


#: Where the finished lesson's report is served.
REPORT_URL = "/api/lessons/current/report.html"
#: The preset and seed of a lab without a default lesson.
FALLBACK_PRESET, FALLBACK_SEED = "paper", 0


class LabUnavailableError(RuntimeError):
    """The loop is not running."""


class LabConflictError(RuntimeError):
    """A request that the lab's present state rules out (``"<field>: <reason>"``; 409)."""


@dataclass(eq=False)
class LessonRun:
    """One lesson on the live flight.

    ``state`` is ``ready`` (t = 0, not started), ``running``, ``paused`` or ``done`` (the summary
    is in). ``ending`` is set at the lesson's last step, while its summary is computed.
    """

    lesson: lessons.Lesson
    state: str = "ready"
    changed: bool = False
    ending: bool = False
    summary: dict[str, Any] | None = None
    error: str | None = None
    flight: dict[str, Any] = field(default_factory=dict)  # columns, config, params of the end
    report: asyncio.Future[str] | None = None


def _lesson_summary(lesson: lessons.Lesson, snap: Snapshot, config: SimConfig
                    ) -> tuple[dict[str, Any], dict[str, Any]]:
    """The flight's columns and its lesson summary (run in a worker thread)."""
    columns = snap.columns()
    return columns, summarize_lesson(columns, config, lesson)


class Lab:
    """One live flight, its clock, its history and its audience.

    Parameters
    ----------
    preset, seed : str, int, optional
        The flight to start from; by default the default lesson's (:data:`sim_core.lessons.DEFAULT`),
        which a paused lab has loaded, ``ready``.
    running : bool
        Step as soon as :meth:`start` is called (a free flight, no lesson); otherwise paused.
    history_frames, client_queue : int
        Bounds of the history and of each client's queue.
    """

    def __init__(self, *, preset: str | None = None, seed: int | None = None,
                 running: bool = False, history_frames: int = HISTORY_FRAMES,
                 client_queue: int = CLIENT_QUEUE_MAX) -> None:
        default = lessons.LESSONS.get(lessons.DEFAULT)
        own = (default.preset, default.seed) if default else (FALLBACK_PRESET, FALLBACK_SEED)
        self.control = Control(preset or own[0], own[1] if seed is None else seed)
        self.history = History(history_frames)
        self.marks = Marks()
        #: The lesson on the live flight (None: a free flight, ``idle``).
        self.lesson: LessonRun | None = None
        if default and not running and preset is None and seed in (None, default.seed):
            self.lesson = LessonRun(default)
        # The buffered row the timeline shows while paused (None: the newest frame).
        self._cursor_row: Sequence[float] | None = None
        self._tasks: set[asyncio.Task[None]] = set()
        self.pacer = Pacer(self._step, self.control.sample_time_s,
                           after_tick=self._after_tick, idle=self._idle, on_error=self._fail,
                           running=running)
        self.hub = Hub({"params": self._params_message, "state": self._state_message},
                       client_queue=client_queue, on_change=self.pacer.wake)
        self.error: str | None = None
        self._task: asyncio.Task[None] | None = None
        # Rows not yet sent, per phase of the fan-out (see _after_tick).
        self._pending: list[list[np.ndarray]] = [[]]
        self._tick = 0
        self._latest: np.ndarray | None = None
        self._newest_wall_s = 0.0
        self._fields: tuple[str, ...] = ()
        #: Number of the current layout of fields (bumped whenever the names change).
        self.schema_id = -1
        self._set_fields()
        self.marks.add("preset", self.control.source.t_s,  # (no one to tell yet)
                       f"preset {self.control.preset_name}, seed {self.control.sim.seed}")

    # -- lifecycle ----------------------------------------------------------------------------
    async def start(self) -> None:
        """Start the loop task on the running event loop."""
        if self._task is None or self._task.done():
            self._task = asyncio.create_task(self.pacer.run(), name="tetherlab-lab")
            log.info("simulation loop started (preset %s, seed %d)", self.control.preset_name,
                     self.control.sim.seed)

    async def stop(self) -> None:
        """Cancel the loop task (and a lesson summary being computed)."""
        for pending in list(self._tasks):
            pending.cancel()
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
        return self.control.source.schema()

    @property
    def cursor_t_s(self) -> float | None:
        """Time of the frame the timeline shows (None: live, the newest frame)."""
        row = self._cursor_row
        return None if row is None else float(row[self._fields.index("t_s")])

    def shown_frame(self) -> dict[str, float] | None:
        """The frame the lab shows now, by field name: the timeline's chosen one while paused,
        else the newest (None before the flight's first step)."""
        row = self._cursor_row if self._cursor_row is not None else self._latest
        return None if row is None else self._frame_dict(row)

    def _frame_dict(self, row: Sequence[float] | np.ndarray) -> dict[str, float]:
        """A row by field name, as Python floats."""
        values = row.tolist() if isinstance(row, np.ndarray) else row
        return dict(zip(self._fields, values, strict=False))

    def tether_geometry(self, flight: int = 0, t_s: float | None = None) -> tuple[Any, Any] | None:
        """The live tether of ``flight`` (0 the flight, 1 the twin) for the 3D view, as
        :meth:`sim_core.Simulation.tether_nodes` gives it: points (k, 3), m, world frame, anchor
        first, and the k - 1 segments' tensions, N. The simulation is at the newest frame's
        state or one step on (a frame holds the state at its step's start).

        None during a replay, while the timeline shows an older frame, when ``t_s`` (the time of
        the frame to draw, s) is not the newest frame's, and when the simulation cannot say (no
        twin, a failure).
        """
        latest = self._latest
        if self.control.replay is not None or self._cursor_row is not None or (
                t_s is not None and (latest is None or latest[self._fields.index("t_s")] != t_s)):
            return None
        try:
            return self.control.sim.tether_nodes(flight)
        except Exception:  # the drawing falls back to the straight line; the flight goes on
            log.debug("tether_nodes(%d) failed", flight, exc_info=True)
            return None

    def run_description(self) -> dict[str, Any] | None:
        """The run the buffered frames come from, for a recording's metadata: the live flight's
        preset, seed and present parameters, or what the replayed file described (None if it
        did not)."""
        control = self.control
        if control.replay is not None:
            return control.replay.run
        return {"scenario": control.preset_name, "seed": control.sim.seed,
                "params": control.params()}

    def params(self) -> dict[str, Any]:
        """Every flat parameter of the flight, plus ``speed``."""
        return {**self.control.params(), "speed": self.pacer.speed}

    def state(self) -> dict[str, Any]:
        """Running flag, time, speed, measured real-time factor, clients, faults and timing."""
        control, pacer = self.control, self.pacer
        run = self.lesson
        return {
            "running": pacer.running, "t_s": float(control.source.t_s), "speed": pacer.speed,
            "rtf": pacer.rtf(), "clients": len(self.hub),
            "fault": self._fault_bits(self._fault_idx),
            "twin_fault": self._fault_bits(self._twin_fault_idx),
            "preset": control.preset_name, "seed": control.sim.seed, "epoch": control.epoch,
            "error": self.error, "frames": len(self.history),
            "sample_time_s": control.sample_time_s,
            "lateness_p99_ms": pacer.lateness_p99_ms(), "skipped_ticks": pacer.skipped,
            "dropped": self.hub.dropped, "notices": self._notices(),
            "mode": control.mode,
            "lesson": None if run is None else {"name": run.lesson.name,
                                                "duration_s": run.lesson.duration_s,
                                                "state": run.state},
            "replay": self._replay_state(),
            "cursor_t_s": self.cursor_t_s,
        }

    def _replay_state(self) -> dict[str, Any] | None:
        replay = self.control.replay
        if replay is None:
            return None
        if replay.done:
            state = "done"
        elif self.pacer.running:
            state = "running"
        else:
            state = "ready" if replay.position == 0 else "paused"
        run = replay.run or {}
        return {"name": replay.name, "rows": len(replay), "t0_s": replay.t0_s,
                "t1_s": replay.t1_s, "state": state, "scenario": run.get("scenario"),
                "seed": run.get("seed")}

    def lesson_current(self) -> dict[str, Any]:
        """The lesson on the flight: name, title, t_s, duration_s, state; its summary once done."""
        run, t_s = self.lesson, float(self.control.source.t_s)
        if run is None:
            return {"name": None, "title": None, "t_s": t_s, "duration_s": None,
                    "state": "idle"}
        out: dict[str, Any] = {"name": run.lesson.name, "title": run.lesson.title, "t_s": t_s,
                               "duration_s": run.lesson.duration_s, "state": run.state,
                               "changed": run.changed}
        if run.summary is not None:
            out["summary"] = run.summary
            out["report_url"] = REPORT_URL
        if run.error is not None:
            out["error"] = run.error
        return out

    def timeline(self) -> dict[str, Any]:
        """The buffered flight's time range and its marks."""
        span = self.history.snapshot().t_range()
        t_s = float(self.control.source.t_s)
        t0_s, t1_s = span if span is not None else (t_s, t_s)
        return {"t0_s": t0_s, "t1_s": t1_s, "marks": self.marks.list()}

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
        before = self.control.params()
        speed = self.control.apply(changes)
        if speed is not None and speed != self.pacer.speed:
            self.pacer.set_speed(speed)
            self.hub.mark("state")
        after = self.control.params()
        changed = {name: value for name, value in after.items() if before.get(name) != value}
        if changed:
            self.marks.add_params(self.control.source.t_s, changed)
            run = self.lesson
            if run is not None and run.state != "done" and not run.ending:
                run.changed = True
                self.hub.mark("state")
        self.hub.mark("params")
        self._housekeeping()
        return self.params()

    def run_control(self, action: str, seed: int | None = None) -> dict[str, Any]:
        """``start``, ``pause``, ``step`` or ``reset`` (optionally with a new seed); :meth:`state`."""
        self._require_alive()
        check_action(action)
        check_seed(seed)
        replay = self.control.replay
        at_end = replay is not None and replay.done  # a finished replay waits for a reset
        if action == "start":
            if not self.pacer.running and not at_end:
                self.error = None
                self._cursor_row = None
                self._lesson_goes("running")
                self.pacer.start()
        elif action == "pause":
            self.pacer.pause()
            self._flush_frames()
            if self.lesson is not None and self.lesson.state == "running":
                self._lesson_goes("paused")
        elif action == "step":
            self.pacer.pause()
            self._flush_frames()
            self._cursor_row = None
            if not at_end:
                self._lesson_goes("paused")
                try:
                    self.pacer.step_once()
                except Exception as exc:
                    log.exception("single step failed")
                    self._fail(exc)
            self._flush_frames()
            self._publish_frame()
        else:
            run = self.lesson
            keep = (run is not None and not run.changed and self.control.replay is None
                    and seed in (None, run.lesson.seed))
            self.control.reset(seed)
            self._restarted("reset", "reset" if self.control.replay is not None
                            else f"reset, seed {self.control.sim.seed}")
            if keep and run is not None:
                self.lesson = LessonRun(run.lesson)
                if self.pacer.running:
                    self._lesson_goes("running")
        self.hub.mark("state")
        self._housekeeping()
        return self.state()

    def preset(self, name: str, seed: int | None = None) -> dict[str, Any]:
        """Restart from the named scenario (with the twin), keeping the seed by default.

        Ends a lesson or a replay.
        """
        self._require_alive()
        self.control.preset(name, seed)
        self._restarted("preset", f"preset {name}, seed {self.control.sim.seed}")
        self._housekeeping()
        return self.state()

    def run_lesson(self, name: str) -> dict[str, Any]:
        """Restart at t = 0 with the lesson's preset and seed and run it (at the current speed)
        until its ``duration_s``; :meth:`lesson_current` after the start.

        Raises ``ValueError("name: ...")`` for an unknown lesson (nothing changed).
        """
        self._require_alive()
        lesson = lessons.LESSONS.get(name) if isinstance(name, str) else None
        if lesson is None:
            raise ValueError(f"name: must be one of {', '.join(lessons.NAMES)}")
        self.control.preset(lesson.preset, lesson.seed)
        self._restarted("preset", f"preset {lesson.preset}, seed {lesson.seed}")
        self.lesson = LessonRun(lesson)
        self.error = None
        self._lesson_goes("running")
        self.pacer.start()
        self.hub.mark("state")
        self._housekeeping()
        return self.lesson_current()

    async def lesson_report(self) -> str:
        """The finished lesson's report.html (built once, in a worker thread).

        Raises
        ------
        LookupError
            ``"lesson: ..."`` if no lesson is done.
        """
        run = self.lesson
        if run is None or run.summary is None:
            raise LookupError("lesson: no finished lesson (its report comes with its summary)")
        if run.report is None:
            from .report import render_html  # plotly: only once a report is asked for

            lesson, flight = run.lesson, run.flight
            description = {"lesson": lesson.name, "scenario": lesson.preset, "seed": lesson.seed,
                           "duration_s": run.summary.get("duration_s"),
                           "frames": len(flight["columns"].get("t_s", ())),
                           "changed during the lesson": run.changed, **flight["params"]}
            run.report = asyncio.ensure_future(asyncio.to_thread(
                render_html, flight["columns"], run.summary,
                title=f"tetherlab lesson: {lesson.title}", config_description=description))
        report = run.report
        try:
            return await asyncio.shield(report)
        except Exception:
            run.report = None  # a later request tries again
            raise

    # -- the timeline ---------------------------------------------------------------------------
    def show_time(self, t_s: Any) -> dict[str, Any]:
        """While paused: show the buffered frame nearest ``t_s`` in the 3D view; :meth:`state`.

        Raises
        ------
        ValueError
            ``"t_s: ..."`` unless ``t_s`` is a finite number inside the buffered flight.
        LabConflictError
            While running.
        """
        self._require_alive()
        if isinstance(t_s, bool) or not isinstance(t_s, int | float):
            raise ValueError("t_s: must be a number of seconds")
        try:
            t = float(t_s)
        except OverflowError:  # an integer beyond any float
            t = math.inf
        if not math.isfinite(t):
            raise ValueError("t_s: must be a finite number of seconds")
        if self.pacer.running:
            raise LabConflictError("t_s: the timeline shows a moment only while paused")
        snap = self.history.snapshot()
        span = snap.t_range()
        if span is None:
            raise ValueError("t_s: no frames are buffered yet")
        if not span[0] <= t <= span[1]:
            raise ValueError(f"t_s: must be within the buffered flight, {span[0]:g} to "
                             f"{span[1]:g} s")
        row = snap.nearest(t)
        assert row is not None
        self._cursor_row = row
        if self.hub.has_subscribers:
            self.hub.publish("frame", self._frame_dict(row))
        self.hub.mark("state")
        self._housekeeping()
        return self.state()

    # -- replay ---------------------------------------------------------------------------------
    def start_replay(self, replay: Replay) -> dict[str, Any]:
        """Step ``replay``'s rows instead of the simulation, paused at its first row; :meth:`state`.

        Ends a lesson; speed, start, pause, step and reset work on the file.
        """
        self._require_alive()
        self.pacer.pause()
        self._flush_frames()
        self.control.start_replay(replay)
        self._restarted("reset", f"replay {replay.name}")
        self._housekeeping()
        return self.state()

    def stop_replay(self) -> dict[str, Any]:
        """Back to the live flight: the default lesson, paused at t = 0; :meth:`state`.

        Raises :class:`LabConflictError` when no replay runs.
        """
        self._require_alive()
        if self.control.replay is None:
            raise LabConflictError("replay: no replay is running")
        self.pacer.pause()
        self._flush_frames()
        default = lessons.LESSONS.get(lessons.DEFAULT)
        preset, seed = (default.preset, default.seed) if default else (FALLBACK_PRESET,
                                                                      FALLBACK_SEED)
        self.control.preset(preset, seed)
        self._restarted("preset", f"preset {preset}, seed {seed}")
        if default is not None:
            self.lesson = LessonRun(default)
        self._housekeeping()
        return self.state()

    # -- restarts and lessons ---------------------------------------------------------------------
    def _restarted(self, kind: str, text: str) -> None:
        """After a restart (a new epoch): empty history, schema broadcast if changed, no lesson,
        the timeline's first mark."""
        self._pending = [[] for _ in self._pending]
        self._latest = None
        self.error = None
        self.lesson = None
        self._cursor_row = None
        old = self.schema_id
        self._set_fields()
        if self.schema_id != old:  # queued before any row of the new layout
            self.hub.publish("schema", {"type": "schema", "schema": self.schema(),
                                        "schema_id": self.schema_id})
        self.pacer.set_sample_time(self.control.sample_time_s)
        self._mark_restart(kind, text)
        self.hub.mark("state")

    def _mark_restart(self, kind: str, text: str) -> None:
        self.marks.clear()
        self.marks.add(kind, self.control.source.t_s, safe_text(text))
        self.hub.mark("params")

    def _lesson_goes(self, state: str) -> None:
        """``running`` or ``paused``: the lesson follows the clock (until its last step); from
        ``ready`` either starts it (a step starts it paused)."""
        run = self.lesson
        if run is None or run.state == "done" or run.ending or run.state == state:
            return
        if run.state == "ready":
            self.marks.add("lesson", self.control.source.t_s,
                           safe_text(f"lesson starts: {run.lesson.title}"))
            self.hub.mark("params")
        run.state = "running" if state == "running" else "paused"
        self.hub.mark("state")

    def _end_lesson(self, run: LessonRun) -> None:
        """The lesson's last step: pause, send every row, compute the summary in a thread."""
        self.pacer.pause()
        self._flush_frames()
        run.ending = True
        t_s = self.control.source.t_s
        self.marks.add("lesson", t_s, safe_text(f"lesson ends: {run.lesson.title}"))
        self.hub.mark("params")
        self.hub.mark("state")
        config = self.control.sim.config
        run.flight["params"] = flat_params(config)
        task = asyncio.get_running_loop().create_task(
            self._summarize(run, self.history.snapshot(), config), name="tetherlab-lesson")
        self._tasks.add(task)
        task.add_done_callback(self._tasks.discard)

    async def _summarize(self, run: LessonRun, snap: Snapshot, config: SimConfig) -> None:
        try:
            columns, summary = await asyncio.to_thread(_lesson_summary, run.lesson, snap, config)
        except Exception as exc:
            log.exception("lesson summary failed")
            run.error = safe_text(f"summary: {type(exc).__name__}: {exc}")
        else:
            run.flight["columns"] = columns
            run.summary = {**summary, "changed": run.changed}
        run.state = "done"
        if self.lesson is run:
            self.hub.mark("state")
            self._housekeeping()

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
                                self._frame_dict(self._latest))

    # -- the pacer's callbacks ------------------------------------------------------------------
    def _step(self) -> None:
        control = self.control
        row = control.source.step_row()
        self._newest_wall_s = time.time()
        self.history.append(row)
        for rows in self._pending:
            rows.append(row)
        self._latest = row
        run = self.lesson
        if run is not None and run.state in ("running", "paused") and not run.ending \
                and control.sim.t_s >= run.lesson.duration_s - 0.5 * control.sample_time_s:
            self._end_lesson(run)
        elif control.replay is not None and control.replay.done:
            self.pacer.pause()
            self._flush_frames()
            self.hub.mark("state")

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
            self.hub.publish("frame", self._frame_dict(self._latest))

    # -- helpers --------------------------------------------------------------------------------
    def _params_message(self) -> dict[str, Any]:
        return {"type": "params", "params": self.params(), "marks": self.marks.list()}

    def _state_message(self) -> dict[str, Any]:
        return {"type": "state", "state": self.state()}

    def _set_fields(self) -> None:
        fields = tuple(self.control.source.field_names)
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
        if self.control.replay is not None:  # the physics' commentary is of the live flight
            return []
        try:
            return [safe_text(str(n)) for n in self.control.sim.notices()]
        except Exception:  # a notice is commentary: it never breaks the state
            log.debug("notices() failed", exc_info=True)
            return []
