"""The hub: bounded per-client queues that drop the oldest frames, one encoding per message,
coalesced broadcasts, per-role caps, and local subscribers (the 3D view) fed like clients."""

from __future__ import annotations

import asyncio
import json
from collections.abc import Mapping
from typing import Any

from app.hub import MIN_BROADCAST_INTERVAL_S, Client, Hub


async def _never(text: str) -> None:  # a client whose pump is never run: a stalled one
    raise AssertionError("not pumped in these tests")


class Clock:
    def __init__(self) -> None:
        self.now = 10.0

    def __call__(self) -> float:
        return self.now


class Recorder:
    def __init__(self, fail: bool = False) -> None:
        self.got: list[tuple[str, dict[str, Any]]] = []
        self.fail = fail

    def deliver(self, kind: str, message: Mapping[str, Any]) -> None:
        self.got.append((kind, dict(message)))
        if self.fail:
            raise RuntimeError("subscriber broke")


def _hub(**kwargs: Any) -> tuple[Hub, dict[str, int]]:
    built = {"state": 0, "params": 0}

    def state() -> dict[str, Any]:
        built["state"] += 1
        return {"type": "state", "state": {"n": built["state"]}}

    def params() -> dict[str, Any]:
        built["params"] += 1
        return {"type": "params", "params": {"n": built["params"]}}

    return Hub({"state": state, "params": params}, **kwargs), built


def _hello() -> dict[str, Any]:
    return {"type": "hello"}


def test_a_message_is_encoded_once_and_the_same_text_queued_to_every_client() -> None:
    hub, _ = _hub()
    clients = [hub.connect(_never, _hello) for _ in range(5)]
    hub.publish("frames", {"type": "frames", "rows": [[1.0, float("nan")]]})
    assert hub.encodings == 1
    texts = [c.queued()[-1] for c in clients]
    assert all(t is texts[0] for t in texts)  # one string object, not five equal ones
    assert json.loads(texts[0]) == {"type": "frames", "rows": [[1.0, None]]}


def test_nothing_is_encoded_without_clients() -> None:
    hub, _ = _hub()
    hub.publish("frames", {"type": "frames", "rows": []})
    assert hub.encodings == 0


def test_a_stalled_client_drops_its_oldest_frames_and_costs_nobody_else() -> None:
    hub, _ = _hub(client_queue=5)
    stalled = hub.connect(_never, _hello)
    other = hub.connect(_never, _hello)
    for i in range(20):
        hub.publish("frames", {"type": "frames", "i": i})
        other.queued()  # a reader would drain it; here the queue bound is what is checked
    assert len(stalled) == 5
    # The hello (not a frame) is kept; the frames left are the newest.
    assert [json.loads(t).get("i") for t in stalled.queued()] == [None, 16, 17, 18, 19]
    assert stalled.dropped == 16 and hub.dropped == 32  # both queues were bounded


def test_a_queue_full_of_non_frames_drops_its_oldest_message() -> None:
    c = Client(_never, maxsize=3)
    for i in range(5):
        c.offer("state", f"s{i}")
    assert c.queued() == ["s2", "s3", "s4"] and c.dropped == 2


def test_a_full_queue_keeps_the_messages_that_name_the_fields() -> None:
    # Rows carry no names: losing a hello or schema would leave the rows after it unreadable.
    c = Client(_never, maxsize=3)
    c.offer("hello", "h")
    c.offer("schema", "s")
    for i in range(4):
        c.offer("state", f"s{i}")
    assert c.queued() == ["h", "s", "s3"] and c.dropped == 3
    c.offer("frames", "f")  # no frames queued: the state goes
    assert c.queued() == ["h", "s", "f"]
    c.offer("schema", "s2")  # frames first
    assert c.queued() == ["h", "s", "s2"] and c.dropped == 5


def test_pump_delivers_in_order() -> None:
    sent: list[str] = []

    async def send(text: str) -> None:
        sent.append(text)

    async def scenario() -> None:
        c = Client(send)
        task = asyncio.create_task(c.pump())
        for i in range(3):
            c.offer("frames", f"f{i}")
        await asyncio.sleep(0.01)
        task.cancel()

    asyncio.run(scenario())
    assert sent == ["f0", "f1", "f2"]


def test_state_and_params_are_coalesced_to_one_per_interval() -> None:
    clock = Clock()
    hub, built = _hub(clock=clock)
    c = hub.connect(_never, _hello)  # marks state (the client count changed)
    for _ in range(10):
        hub.mark("state")
        hub.mark("params")
    hub.flush()
    assert built == {"state": 1, "params": 1}
    hub.mark("state")
    clock.now += MIN_BROADCAST_INTERVAL_S / 2
    hub.flush()
    assert built["state"] == 1 and hub.pending()  # too soon: still waiting, not lost
    clock.now += MIN_BROADCAST_INTERVAL_S
    hub.flush()
    assert built["state"] == 2 and not hub.pending()
    kinds = [json.loads(t)["type"] for t in c.queued()]
    assert kinds == ["hello", "params", "state", "state"]


def test_clients_are_capped_per_role() -> None:
    hub, _ = _hub()
    hub.set_limits({"viewer": 2, "controller": 1})
    viewers = [hub.connect(_never, _hello, role="viewer") for _ in range(2)]
    assert not hub.has_room("viewer") and hub.has_room("controller")
    ctl = hub.connect(_never, _hello, role="controller")
    assert hub.full and hub.role_count("viewer") == 2 and len(hub) == 3
    hub.disconnect(viewers[0])
    hub.disconnect(viewers[0])  # idempotent
    assert hub.has_room("viewer") and not hub.has_room("controller") and len(hub) == 2
    hub.disconnect(ctl)
    assert hub.has_room("controller")


def test_hello_counts_the_new_client() -> None:
    hub, _ = _hub()
    c = hub.connect(_never, lambda: {"type": "hello", "clients": len(hub)})
    assert json.loads(c.queued()[0]) == {"type": "hello", "clients": 1}


def test_subscribers_get_every_message_and_the_per_tick_frame_clients_never_see() -> None:
    hub, _ = _hub()
    c = hub.connect(_never, _hello)
    sub = Recorder()
    hub.subscribe(sub)
    hub.publish("frame", {"t_s": 0.5})
    hub.publish("frames", {"type": "frames", "rows": []})
    hub.flush()
    assert [k for k, _ in sub.got] == ["frame", "frames", "state"]
    assert [json.loads(t)["type"] for t in c.queued()] == ["hello", "frames", "state"]
    hub.unsubscribe(sub)
    hub.publish("frame", {"t_s": 0.52})
    assert len(sub.got) == 3


def test_a_failing_subscriber_never_stops_the_fan_out() -> None:
    hub, _ = _hub()
    broken, fine = Recorder(fail=True), Recorder()
    hub.subscribe(broken)
    hub.subscribe(fine)
    c = hub.connect(_never, _hello)
    for i in range(3):
        hub.publish("frames", {"type": "frames", "i": i})
    assert len(fine.got) == 3 and len(c) == 4 and hub.subscriber_errors == 3


def test_a_phase_message_reaches_only_its_clients_and_phases_stay_even() -> None:
    hub, _ = _hub()
    hub.set_phases(2)
    clients = [hub.connect(_never, _hello) for _ in range(5)]
    assert sorted(c.phase for c in clients) == [0, 0, 0, 1, 1]
    sub = Recorder()
    hub.subscribe(sub)
    hub.publish("frames", {"type": "frames", "i": 0}, phase=0)
    hub.publish("frames", {"type": "frames", "i": 1}, phase=1)
    for c in clients:
        assert [json.loads(t).get("i") for t in c.queued()] == [None, c.phase]
    assert hub.encodings == 2
    assert [m["i"] for _, m in sub.got] == [0]  # a subscriber follows phase 0: each row once
    hub.publish("schema", {"type": "schema"})  # no phase: everyone
    assert all(json.loads(c.queued()[-1])["type"] == "schema" for c in clients)
    hub.set_phases(3)
    assert sorted(c.phase for c in clients) == [0, 0, 1, 1, 2]
    hub.set_phases(1)
    assert {c.phase for c in clients} == {0}


def test_error_replies_coalesce_into_one_count() -> None:
    hub, _ = _hub()
    c = hub.connect(_never, _hello)
    for _ in range(50):
        hub.send_to(c, {"type": "error", "error": "noise_deg: must be finite"})
    assert [json.loads(t)["type"] for t in c.queued()] == ["hello", "error"]
    assert c.refused_total == 50
