"""Coalesced broadcasts phase by phase: a ``state`` or ``params`` broadcast goes to the
controllers (and local subscribers) when it is built and to the viewers of each phase when
``Hub.flush`` is given that phase, every client exactly once, encoded once; a newer broadcast
replaces one on its way; ``flush()`` finishes at once, as does a change of phases; a viewer is not
given a broadcast older than its hello. And the lab: a change made while running reaches the
controller at once and every viewer right after its next frames; paused, every viewer at once."""

from __future__ import annotations

import asyncio
import json
from typing import Any

from app.hub import MIN_BROADCAST_INTERVAL_S, Client, Hub
from app.lab import MESSAGE_PERIOD_S, Lab


async def _unpumped(text: str) -> None:  # these clients' queues are read, never sent
    raise AssertionError("no pump runs in these tests")


class Setup:
    """A hub of ``phases`` phases on a hand-moved clock, whose ``n``-th state or params broadcast
    says ``n``."""

    def __init__(self, phases: int) -> None:
        self.now = 10.0
        self.built = {"state": 0, "params": 0}
        self.hub = Hub({"state": lambda: self._build("state"),
                        "params": lambda: self._build("params")}, clock=lambda: self.now)
        self.hub.set_phases(phases)

    def _build(self, kind: str) -> dict[str, Any]:
        self.built[kind] += 1
        return {"type": kind, kind: {"n": self.built[kind]}}

    def clients(self, n: int, role: str = "viewer") -> list[Client]:
        return [self.hub.connect(_unpumped, lambda: {"type": "hello"}, role=role)
                for _ in range(n)]

    def params_due(self, phases: tuple[int, ...]) -> None:
        """Ask for a params broadcast once its interval has passed, and flush ``phases``."""
        self.hub.mark("params")
        self.now += 2 * MIN_BROADCAST_INTERVAL_S
        self.hub.flush(phases)


def _got(client: Client, kind: str) -> list[int]:
    """The ``n`` of each ``kind`` message queued to ``client``, oldest first."""
    return [m[kind]["n"] for m in map(json.loads, client.queued()) if m["type"] == kind]


def test_a_broadcast_reaches_the_controllers_at_once_and_each_phase_with_its_flush() -> None:
    setup = Setup(phases=3)
    hub, built = setup.hub, setup.built
    viewers = setup.clients(9)
    controller, = setup.clients(1, role="controller")
    assert sorted(c.phase for c in viewers) == [0, 0, 0, 1, 1, 1, 2, 2, 2]
    hub.mark("params")
    encodings = hub.encodings
    hub.flush(())
    assert _got(controller, "params") == [1]
    assert not any(_got(c, "params") for c in viewers)
    served: set[int] = set()
    for phase in (2, 0, 1):
        hub.flush((phase,))
        served.add(phase)
        assert [bool(_got(c, "params")) for c in viewers] == [c.phase in served for c in viewers]
    assert all(_got(c, "params") == [1] for c in [*viewers, controller])  # each exactly once
    assert built["params"] == 1 and hub.encodings == encodings + 2  # params and state, once each
    assert not hub.pending()


def test_only_the_phases_flushed_are_given_it() -> None:
    setup = Setup(phases=3)
    hub = setup.hub
    viewers = setup.clients(6)
    hub.flush()
    setup.params_due((1,))
    assert [bool(_got(c, "params")) for c in viewers] == [c.phase == 1 for c in viewers]
    assert hub.pending()
    hub.flush((1,))  # already given: nothing more
    assert all(len(_got(c, "params")) == (c.phase == 1) for c in viewers)
    hub.flush((0, 2))
    assert all(_got(c, "params") == [1] for c in viewers) and not hub.pending()


def test_a_newer_broadcast_replaces_one_on_its_way_and_flush_all_finishes_it() -> None:
    setup = Setup(phases=2)
    hub = setup.hub
    viewers = setup.clients(6)
    hub.flush()
    setup.params_due((0,))  # params 1 to phase 0
    setup.params_due((1,))  # params 2 takes over: phase 1 never gets params 1
    assert hub.pending()
    hub.flush()
    assert not hub.pending()
    for c in viewers:
        assert _got(c, "params") == ([1, 2] if c.phase == 0 else [2])


def test_a_change_of_phases_first_sends_what_waits() -> None:
    setup = Setup(phases=2)
    hub = setup.hub
    viewers = setup.clients(4)
    hub.flush()
    setup.params_due(())
    hub.set_phases(1)
    assert all(_got(c, "params") == [1] for c in viewers) and not hub.pending()


def test_a_client_gone_before_its_turn_is_skipped() -> None:
    setup = Setup(phases=2)
    hub = setup.hub
    viewers = setup.clients(4)
    hub.flush()
    setup.params_due((0,))
    late = next(c for c in viewers if c.phase == 1)
    hub.disconnect(late)
    before = late.queued()
    hub.flush()
    assert late.queued() == before
    assert all(_got(c, "params") == [1] for c in viewers if c is not late)


def test_a_viewer_connected_after_a_broadcast_was_built_is_not_given_it() -> None:
    setup = Setup(phases=2)
    hub = setup.hub
    early = setup.clients(2)
    hub.flush()
    setup.params_due(())
    late, = setup.clients(1)  # its hello is newer than params 1
    hub.flush()
    assert all(_got(c, "params") == [1] for c in early)
    assert _got(late, "params") == []
    setup.params_due(())
    hub.flush()
    assert _got(late, "params") == [2]


def _shown(c: Client) -> bool:
    return any(m["type"] == "params" and m["params"]["tether_density_kg_per_m"] == 0.4
               for m in map(json.loads, c.queued()))


def test_a_change_while_running_reaches_every_viewer_with_its_next_frames() -> None:
    async def scenario() -> None:
        lab = Lab(running=True)
        await lab.start()
        try:
            viewers = [lab.connect(_unpumped, role="viewer") for _ in range(20)]
            controller = lab.connect(_unpumped, role="controller")
            await asyncio.sleep(0.3)  # the connections' state broadcasts are out
            lab.update_params({"tether_density_kg_per_m": 0.4})
            assert _shown(controller)  # with the change itself
            assert not any(_shown(c) for c in viewers)  # the viewers' go with their frames
            ticks = round(MESSAGE_PERIOD_S / lab.pacer.period_s)  # one tick per phase
            start = lab.pacer.steps_total
            while not all(_shown(c) for c in viewers):
                assert lab.pacer.steps_total - start <= ticks + 1, "not out with the next frames"
                await asyncio.sleep(lab.pacer.period_s / 4)
        finally:
            await lab.stop()

    asyncio.run(scenario())


async def _take_tick(lab: Lab) -> None:
    """One step and its tick's fan-out, then the callbacks the tick deferred (the broadcasts)."""
    lab._step()
    lab._after_tick(True)
    await asyncio.sleep(0)


def test_a_tick_gives_its_phase_the_broadcast_after_that_ticks_frames() -> None:
    async def scenario() -> None:
        lab = Lab(running=True)  # not started: the test takes the ticks
        viewers = [lab.connect(_unpumped, role="viewer") for _ in range(4)]
        lab.hub.flush()  # the connections' state
        await _take_tick(lab)  # tick 0 splits the viewers into the two phases
        lab.control.apply({"tether_density_kg_per_m": 0.4})
        lab.hub.mark("params")
        await _take_tick(lab)  # tick 1: phase 1's frames now, its broadcast after their sends
        assert sorted(c.phase for c in viewers) == [0, 0, 1, 1]
        for c in viewers:
            kinds = [json.loads(t)["type"] for t in c.queued()]
            if c.phase == 1:
                assert kinds[-2:] == ["frames", "params"], kinds
            else:
                assert "params" not in kinds, kinds

    asyncio.run(scenario())


def test_a_paused_lab_gives_every_viewer_a_change_at_once() -> None:
    async def scenario() -> None:
        lab = Lab(running=False)
        await lab.start()
        try:
            viewers = [lab.connect(_unpumped, role="viewer") for _ in range(6)]
            lab.hub.set_phases(2)
            await asyncio.sleep(0.3)
            lab.update_params({"tether_density_kg_per_m": 0.4})
            assert all(_shown(c) for c in viewers)
        finally:
            await lab.stop()

    asyncio.run(scenario())


def test_a_broadcast_that_fails_after_a_tick_pauses_the_lab_with_its_error() -> None:
    async def scenario() -> None:
        lab = Lab(running=True)  # not started: the test takes the ticks
        lab.connect(_unpumped, role="viewer")
        await _take_tick(lab)
        await asyncio.sleep(MIN_BROADCAST_INTERVAL_S * 1.1)  # the next state is due

        def broken() -> dict[str, Any]:
            raise RuntimeError("the state cannot be built")

        lab.state = broken  # type: ignore[method-assign]
        lab.hub.mark("state")
        await _take_tick(lab)
        assert not lab.pacer.running
        assert lab.error == "RuntimeError: the state cannot be built"

    asyncio.run(scenario())
