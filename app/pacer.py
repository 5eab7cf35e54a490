"""The 50 Hz clock: ticks on absolute deadlines, speed, pause, single steps.

A :class:`Pacer` knows nothing of simulations, clients or history. It calls ``step()`` as many
times per tick as the speed asks (x10: ten per 20 ms tick, yielding to the event loop between
steps so a tick never blocks it for more than one step), then ``after_tick()``; while paused it
calls ``idle()`` and sleeps until woken or until the timeout ``idle()`` returned.

* Tick ``k`` is due at ``t0 + k P`` (``P`` = the sample time, or ``T / speed`` below x1), so timing
  errors never accumulate. After an overrun the missed ticks are skipped (and counted), never
  caught up in a burst.
* Lateness (how late each tick started) and the real-time factor (simulated seconds per wall
  second over the last :data:`RTF_WINDOW_S`) are measured here.
* An exception from a callback pauses the clock and goes to ``on_error``; the clock goes on.
"""

from __future__ import annotations

import asyncio
import contextlib
import logging
import math
import time
from collections import deque
from collections.abc import Awaitable, Callable

log = logging.getLogger(__name__)

#: Tick lateness samples kept for the percentile (10 s at x1).
LATENESS_WINDOW: int = 500
#: Window of the real-time-factor measurement, s.
RTF_WINDOW_S: float = 2.0


class Pacer:
    """Real-time stepping on absolute deadlines.

    Parameters
    ----------
    step : callable
        Advances the simulation by one sample time (synchronous, about a millisecond).
    sample_time_s : float
        Simulated seconds per step.
    after_tick, idle : callable, optional
        ``after_tick(stepped)`` once per tick (``stepped``: at least one step was taken);
        ``idle()`` while paused, returning how long to sleep at most (s).
    on_error : callable, optional
        Called with the exception of a failing callback (the clock has paused by then).
    running : bool
        Start stepping as soon as :meth:`run` runs.
    clock, sleep : callable
        ``time.monotonic`` and ``asyncio.sleep`` unless a test gives its own.
    """

    def __init__(self, step: Callable[[], None], sample_time_s: float, *,
                 after_tick: Callable[[bool], None] = lambda stepped: None,
                 idle: Callable[[], float] = lambda: 0.5,
                 on_error: Callable[[BaseException], None] = lambda exc: None,
                 running: bool = True,
                 clock: Callable[[], float] = time.monotonic,
                 sleep: Callable[[float], Awaitable[None]] = asyncio.sleep) -> None:
        self._step = step
        self._after_tick = after_tick
        self._idle = idle
        self._on_error = on_error
        self._clock = clock
        self._sleep = sleep
        self.sample_time_s = sample_time_s
        self.speed = 1.0
        self.running = running
        self.period_s = sample_time_s
        self.steps_total = 0
        self.skipped = 0
        self._t0 = 0.0
        self._k = 0
        self._gen = 0
        self._lateness: deque[float] = deque(maxlen=LATENESS_WINDOW)
        self._rtf: deque[tuple[float, int]] = deque()
        self._wake = asyncio.Event()

    # -- control (call between two steps, i.e. from any coroutine on the loop) -----------------
    def start(self) -> None:
        """Resume real-time stepping (a new schedule from now)."""
        if not self.running:
            self.running = True
            self._rtf.clear()
            self.reanchor()
            self.wake()

    def pause(self) -> None:
        """Stop stepping after the step in progress (if any)."""
        if self.running:
            self.running = False
            self._rtf.clear()

    def set_speed(self, speed: float) -> None:
        """Real-time factor (validated by the caller); the schedule restarts from now."""
        if speed != self.speed:
            self.speed = speed
            self.reanchor()

    def set_sample_time(self, sample_time_s: float) -> None:
        """Simulated seconds per step (a preset may change it); the schedule restarts."""
        self.sample_time_s = sample_time_s
        self.reanchor()

    def reanchor(self) -> None:
        """Restart the schedule at now; steps still due in the current tick are dropped."""
        T = self.sample_time_s
        self.period_s = T if self.speed >= 1.0 else T / self.speed
        self._t0 = self._clock()
        self._k = 0
        self._gen += 1

    def step_once(self) -> None:
        """One step outside the schedule (the ``step`` action: the caller pauses first)."""
        self._step()
        self.steps_total += 1

    def wake(self) -> None:
        """End an idle sleep early (something changed that should be broadcast soon)."""
        self._wake.set()

    # -- measurements ---------------------------------------------------------------------------
    def rtf(self) -> float:
        """Measured simulated seconds per wall second over the last ~2 s (0 when paused)."""
        if not self.running or len(self._rtf) < 2:
            return 0.0
        (w0, n0), (w1, n1) = self._rtf[0], self._rtf[-1]
        if w1 - w0 < 0.2:
            return 0.0
        return (n1 - n0) * self.sample_time_s / (w1 - w0)

    def lateness_p99_ms(self) -> float:
        """99th percentile of tick lateness over the last :data:`LATENESS_WINDOW` ticks, ms."""
        if not self._lateness:
            return 0.0
        ordered = sorted(self._lateness)
        return 1e3 * ordered[max(0, math.ceil(0.99 * len(ordered)) - 1)]

    def steps_in_tick(self, k: int) -> int:
        """Steps due in tick ``k``: 1 up to x1, else so that ``k`` ticks hold ``k * speed``."""
        s = self.speed
        if s <= 1.0:
            return 1
        return math.floor((k + 1) * s + 1e-9) - math.floor(k * s + 1e-9)

    # -- the loop -------------------------------------------------------------------------------
    async def run(self) -> None:
        """Tick while running, idle while paused, forever (cancel to stop)."""
        self.reanchor()
        while True:
            try:
                if self.running:
                    await self.tick()
                else:
                    await self._idle_once()
            except asyncio.CancelledError:
                raise
            except Exception as exc:
                log.exception("simulation loop error; pausing")
                self.pause()
                self._on_error(exc)

    async def tick(self) -> None:
        """Wait for the next deadline, then take that tick's steps."""
        deadline = self._t0 + self._k * self.period_s
        while (delay := deadline - self._clock()) > 0:
            await self._sleep(delay)
        late = self._clock() - deadline
        if late >= self.period_s:  # overrun: skip the missed ticks instead of bursting
            missed = int(late / self.period_s)
            self._k += missed
            self.skipped += missed
            late -= missed * self.period_s
        self._lateness.append(late)
        gen, before = self._gen, self.steps_total
        n = self.steps_in_tick(self._k)
        for i in range(n):
            if not self.running or gen != self._gen:
                break
            self.step_once()
            if i + 1 < n:
                await self._sleep(0)
        if gen == self._gen:
            self._k += 1
        now = self._clock()
        self._rtf.append((now, self.steps_total))
        while self._rtf and now - self._rtf[0][0] > RTF_WINDOW_S:
            self._rtf.popleft()
        self._after_tick(self.steps_total != before)

    async def _idle_once(self) -> None:
        timeout = self._idle()
        if self.running:
            return
        self._wake.clear()
        # asyncio.timeout, not wait_for: 3.11's wait_for loses a cancel that races the wake.
        with contextlib.suppress(TimeoutError):
            async with asyncio.timeout(timeout):
                await self._wake.wait()
