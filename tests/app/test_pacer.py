"""The pacer on a virtual clock: absolute deadlines, skip-ahead after an overrun, speed, pause,
lateness and the real-time factor."""

from __future__ import annotations

import asyncio
import contextlib
import itertools
import math

import pytest

from app.pacer import Pacer

T = 0.02


class VirtualClock:
    """``clock()`` and ``await sleep(d)`` on virtual time (a sleep advances the clock)."""

    def __init__(self) -> None:
        self.now = 100.0

    def __call__(self) -> float:
        return self.now

    async def sleep(self, delay: float) -> None:
        self.now += max(delay, 0.0)
        await asyncio.sleep(0)


def _pacer(clock: VirtualClock, step_cost_s: float = 0.0,
           costs: dict[int, float] | None = None) -> tuple[Pacer, list[float]]:
    """A pacer whose n-th step takes ``costs.get(n, step_cost_s)`` of virtual time."""
    step_times: list[float] = []

    def step() -> None:
        step_times.append(clock.now)
        clock.now += (costs or {}).get(len(step_times) - 1, step_cost_s)

    pacer = Pacer(step, T, clock=clock, sleep=clock.sleep)
    pacer.reanchor()
    return pacer, step_times


def _ticks(pacer: Pacer, n: int) -> None:
    async def run() -> None:
        for _ in range(n):
            await pacer.tick()

    asyncio.run(run())


def test_ticks_fall_on_absolute_deadlines_whatever_each_step_costs() -> None:
    clock = VirtualClock()
    t0 = clock.now
    pacer, times = _pacer(clock, step_cost_s=0.013)  # most of a period, every step
    _ticks(pacer, 50)
    assert len(times) == 50
    for k, t in enumerate(times):
        assert t == pytest.approx(t0 + k * T, abs=1e-9)  # no drift after 50 ticks
    assert pacer.skipped == 0 and pacer.lateness_p99_ms() == pytest.approx(0.0, abs=1e-6)


def test_an_overrun_skips_the_missed_ticks_instead_of_bursting() -> None:
    clock = VirtualClock()
    t0 = clock.now
    pacer, times = _pacer(clock, costs={3: 0.075})  # step 3 (due at 0.06) ends at 0.135
    _ticks(pacer, 10)
    # Ticks 4 and 5 (due at 0.08 and 0.10) are skipped, tick 6 (0.12) runs late at once...
    assert pacer.skipped == 2
    assert times[4] == pytest.approx(t0 + 0.135)
    # ... and the schedule is back on the original grid t0 + k T, without a catch-up burst.
    assert times[5:] == pytest.approx([t0 + k * T for k in range(7, 12)], abs=1e-9)
    assert pacer.lateness_p99_ms() < 1e3 * T  # the remainder of the overrun, under a period


@pytest.mark.parametrize(("speed", "ticks", "steps"), [(10.0, 5, 50), (2.5, 4, 10), (1.0, 7, 7)])
def test_above_x1_a_tick_takes_several_steps(speed: float, ticks: int, steps: int) -> None:
    clock = VirtualClock()
    pacer, times = _pacer(clock)
    pacer.set_speed(speed)
    _ticks(pacer, ticks)
    assert len(times) == steps
    assert pacer.period_s == T
    assert clock.now - times[0] == pytest.approx((ticks - 1) * T, abs=1e-9)


def test_below_x1_the_period_stretches() -> None:
    clock = VirtualClock()
    pacer, times = _pacer(clock)
    pacer.set_speed(0.25)
    _ticks(pacer, 4)
    assert pacer.period_s == pytest.approx(T / 0.25)
    assert [b - a for a, b in itertools.pairwise(times)] == pytest.approx([0.08] * 3)


def test_real_time_factor_is_measured_on_the_clock() -> None:
    clock = VirtualClock()
    pacer, _ = _pacer(clock)
    pacer.set_speed(2.0)
    _ticks(pacer, 60)
    assert pacer.rtf() == pytest.approx(2.0, rel=0.05)
    pacer.pause()
    assert pacer.rtf() == 0.0


def test_a_reanchor_mid_tick_drops_the_rest_of_the_tick() -> None:
    clock = VirtualClock()
    pacer: Pacer
    count = 0

    def step() -> None:
        nonlocal count
        count += 1
        if count == 3:
            pacer.reanchor()  # e.g. a reset between two steps of an x10 tick

    pacer = Pacer(step, T, clock=clock, sleep=clock.sleep)
    pacer.set_speed(10.0)
    _ticks(pacer, 1)
    assert count == 3


def test_pause_stops_stepping_and_start_resumes_on_a_new_schedule() -> None:
    async def scenario() -> tuple[int, int, int]:
        steps = 0

        def step() -> None:
            nonlocal steps
            steps += 1

        idles = 0

        def idle() -> float:
            nonlocal idles
            idles += 1
            return 0.05

        pacer = Pacer(step, T, idle=idle, running=True)
        task = asyncio.create_task(pacer.run())
        await asyncio.sleep(0.2)
        pacer.pause()
        await asyncio.sleep(0.05)
        paused_at = steps
        await asyncio.sleep(0.2)
        still = steps
        pacer.start()
        await asyncio.sleep(0.2)
        task.cancel()
        with contextlib.suppress(asyncio.CancelledError):
            await task
        return paused_at, still, steps - still

    paused_at, still, resumed = asyncio.run(scenario())
    assert paused_at > 0 and still == paused_at
    assert resumed >= 3  # load may slow it; it must resume


def test_a_failing_step_pauses_and_reports() -> None:
    errors: list[BaseException] = []

    def step() -> None:
        raise RuntimeError("engine broke")

    async def scenario() -> Pacer:
        pacer = Pacer(step, T, on_error=errors.append, idle=lambda: 0.01)
        task = asyncio.create_task(pacer.run())
        await asyncio.sleep(0.1)
        task.cancel()
        with contextlib.suppress(asyncio.CancelledError):
            await task
        return pacer

    pacer = asyncio.run(scenario())
    assert not pacer.running
    assert len(errors) == 1 and "engine broke" in str(errors[0])


def test_cancel_stops_a_paused_pacer_even_when_woken_at_the_same_time() -> None:
    async def scenario() -> bool:
        pacer = Pacer(lambda: None, T, running=False, idle=lambda: 10.0)
        task = asyncio.create_task(pacer.run())
        await asyncio.sleep(0.01)
        pacer.wake()
        task.cancel()
        try:
            await asyncio.wait_for(task, 2.0)
        except asyncio.CancelledError:
            return True
        return False

    assert asyncio.run(scenario())


def test_steps_per_tick_hold_the_speed_exactly() -> None:
    pacer = Pacer(lambda: None, T)
    pacer.speed = 2.5
    assert sum(pacer.steps_in_tick(k) for k in range(100)) == 250
    pacer.speed = 0.5
    assert {pacer.steps_in_tick(k) for k in range(10)} == {1}
    assert math.isclose(T, pacer.sample_time_s)
