"""Coalesced broadcasts spread over ticks: ``Hub.flush(spread=n)`` gives a ``state`` or ``params``
broadcast to ceil(N / n) clients per call, controllers first, every client exactly once, encoded
once; a newer broadcast replaces one on its way; ``spread=1`` finishes at once. And the lab: a
change made while running reaches every client over the ticks of one broadcast interval."""

from __future__ import annotations

import asyncio
import json
import math
from typing import Any

from app.hub import MIN_BROADCAST_INTERVAL_S, Client, Hub
from app.lab import Lab


async def _unpumped(text: str) -> None:  # these clients' queues are read, never sent
    raise AssertionError("no pump runs in these tests")


class Setup:
    """A hub on a hand-moved clock, whose ``n``-th state or params broadcast says ``n``."""

    def __init__(self) -> None:
        self.now = 10.0
        self.built = {"state": 0, "params": 0}
        self.hub = Hub({"state": lambda: self._build("state"),
                        "params": lambda: self._build("params")}, clock=lambda: self.now)

    def _build(self, kind: str) -> dict[str, Any]:
        self.built[kind] += 1
        return {"type": kind, kind: {"n": self.built[kind]}}

    def clients(self, n: int, role: str = "viewer") -> list[Client]:
        return [self.hub.connect(_unpumped, lambda: {"type": "hello"}, role=role)
                for _ in range(n)]

    def params_due(self, spread: int) -> None:
        """Ask for a params broadcast once its interval has passed, and flush."""
        self.hub.mark("params")
        self.now += 2 * MIN_BROADCAST_INTERVAL_S
        self.hub.flush(spread)


def _got(client: Client, kind: str) -> list[int]:
    """The ``n`` of each ``kind`` message queued to ``client``, oldest first."""
    return [m[kind]["n"] for m in map(json.loads, client.queued()) if m["type"] == kind]


def test_a_broadcast_reaches_a_share_of_the_clients_per_flush_controllers_first() -> None:
    setup = Setup()
    hub, built = setup.hub, setup.built
    viewers = setup.clients(9)
    controller, = setup.clients(1, role="controller")
    everyone = [*viewers, controller]
    hub.mark("params")
    encodings = hub.encodings
    spread = 4
    chunk = math.ceil(len(everyone) / spread)
    reached = []
    for _ in range(spread):
        hub.flush(spread)
        reached.append(sum(bool(_got(c, "params")) for c in everyone))
    assert _got(controller, "params") == [1]  # the controller is in the first share
    assert reached == [min(len(everyone), chunk * (i + 1)) for i in range(spread)]
    assert all(_got(c, "params") == [1] for c in everyone)  # each exactly once
    assert built["params"] == 1 and hub.encodings == encodings + 2  # params and state, once each
    assert not hub.pending()


def test_a_newer_broadcast_replaces_one_on_its_way_and_spread_one_finishes_it() -> None:
    setup = Setup()
    hub = setup.hub
    clients = setup.clients(6)
    hub.flush(3)
    setup.params_due(3)  # params 1 to two clients
    setup.params_due(3)  # params 2 takes over: two more clients, params 1 is no longer sent
    assert hub.pending()
    hub.flush(1)
    assert not hub.pending()
    got = [_got(c, "params") for c in clients]
    assert all(g[-1] == 2 for g in got), got  # everyone ends with the newest
    assert sum(g == [1, 2] for g in got) <= 2 and sum(g == [2] for g in got) >= 4, got


def test_a_client_gone_before_its_turn_is_skipped() -> None:
    setup = Setup()
    hub = setup.hub
    clients = setup.clients(4)
    hub.flush(1)
    setup.params_due(4)
    late = next(c for c in clients if not _got(c, "params"))
    hub.disconnect(late)
    before = late.queued()
    hub.flush(1)
    assert late.queued() == before
    assert all(_got(c, "params") == [1] for c in clients if c is not late)


def test_a_change_while_running_reaches_every_client_within_one_broadcast_interval() -> None:
    async def scenario() -> None:
        lab = Lab(running=True)
        await lab.start()
        try:
            clients = [lab.connect(_unpumped, role="viewer") for _ in range(20)]
            controller = lab.connect(_unpumped, role="controller")
            await asyncio.sleep(0.3)  # the connections' state broadcasts are out
            lab.update_params({"tether_density_kg_per_m": 0.4})

            def shown(c: Client) -> bool:
                return any(m["type"] == "params" and m["params"]["tether_density_kg_per_m"] == 0.4
                           for m in map(json.loads, c.queued()))

            assert shown(controller)  # its share goes out with the change itself
            ticks = math.floor(MIN_BROADCAST_INTERVAL_S / lab.pacer.period_s + 1e-9)
            start = lab.pacer.steps_total
            while not all(shown(c) for c in clients):
                await asyncio.sleep(lab.pacer.period_s)
                assert lab.pacer.steps_total - start <= ticks + 1, "not out within the interval"
        finally:
            await lab.stop()

    asyncio.run(scenario())
