"""The loop's side of the 3D view, in-process: newest frame once per tick, params and state after
every change, a failing view never stops the loop; the GUI bridge into the lab's params path;
who may control through the proxy."""

from __future__ import annotations

import asyncio
import itertools
import math
import threading
from collections.abc import Mapping
from typing import Any

from app.lab import Lab
from app.view3d import ViewerClient
from app.view_bridge import PROXY_SECRET_HEADER, ViewBridge, attach_view
from app.viser_proxy import CONTROL_HEADER


class FakeView:
    """Records what the loop shows; ``fail_every`` makes every n-th call raise."""

    def __init__(self, fail_every: int = 0) -> None:
        self.frames: list[dict[str, float]] = []
        self.epochs: list[int | None] = []
        self.params: list[dict[str, Any]] = []
        self.states: list[dict[str, Any]] = []
        self.fail_every = fail_every
        self.calls = 0
        self.thread_ids: set[int] = set()

    def _maybe_fail(self) -> None:
        self.calls += 1
        self.thread_ids.add(threading.get_ident())
        if self.fail_every and self.calls % self.fail_every == 0:
            raise RuntimeError("view broke")

    def update(self, frame: Mapping[str, float], epoch: int | None = None) -> None:
        self.frames.append(dict(frame))
        self.epochs.append(epoch)
        self._maybe_fail()

    def apply_params(self, params: Mapping[str, Any]) -> None:
        self.params.append(dict(params))
        self._maybe_fail()

    def apply_state(self, state: Mapping[str, Any]) -> None:
        self.states.append(dict(state))
        self._maybe_fail()


def test_view_gets_newest_frame_per_tick_and_every_change() -> None:
    async def scenario() -> None:
        lab = Lab(running=True)
        await lab.start()
        view = FakeView(fail_every=3)  # a third of the calls raise: the loop must not care
        subscriber = None
        try:
            subscriber = attach_view(lab, view)
            assert view.params and view.params[0] == lab.params()  # shown at once
            assert view.states
            lab.update_params({"speed": 10})
            view.frames.clear()
            await asyncio.sleep(1.0)
            frames = list(view.frames)
            # x10 is ten steps per 20 ms tick, but the view gets one frame per tick (50 Hz).
            assert 35 <= len(frames) <= 55, len(frames)
            times = [f["t_s"] for f in frames]
            steps = [round((b - a) / 0.02) for a, b in itertools.pairwise(times)]
            assert steps and sum(s == 10 for s in steps) >= 0.8 * len(steps), steps
            assert "x_m" in frames[-1] and "twin_z_m" in frames[-1]
            lab.update_params({"tether_density_kg_per_m": 0.4})
            await asyncio.sleep(0.3)
            assert view.params[-1]["tether_density_kg_per_m"] == 0.4
            lab.run_control("pause")
            await asyncio.sleep(0.3)
            assert view.states[-1]["running"] is False
            n = len(view.frames)
            lab.run_control("step")  # a single step while paused is shown too
            assert len(view.frames) == n + 1
            assert lab.alive and lab.state()["error"] is None
            assert view.thread_ids == {threading.get_ident()}  # all on the loop's thread
        finally:
            if subscriber is not None:
                lab.hub.unsubscribe(subscriber)
            await lab.stop()

    asyncio.run(scenario())


def test_each_frame_carries_its_flight_number() -> None:
    """A reset is known from the epoch, even when the new flight's frame has the old time."""
    async def scenario() -> None:
        lab = Lab(running=False)
        await lab.start()
        view = FakeView()
        subscriber = attach_view(lab, view)
        try:
            lab.run_control("step")
            lab.run_control("reset")  # while paused
            await asyncio.sleep(0.3)  # the coalesced state goes out
            assert view.states[-1]["epoch"] == 1
            lab.run_control("step")
            lab.preset("paper")  # a second restart, again to t = 0
            lab.run_control("step")
            times = [f["t_s"] for f in view.frames]
            assert len(times) == 3 and len(set(times)) == 1, times  # time cannot tell them apart
            assert view.epochs == [0, 1, 2]
        finally:
            lab.hub.unsubscribe(subscriber)
            await lab.stop()

    asyncio.run(scenario())


def test_bridge_hands_gui_changes_to_the_lab_and_snaps_back_refusals() -> None:
    async def scenario() -> None:
        lab = Lab(running=False)
        await lab.start()
        loop = asyncio.get_running_loop()
        bridge = ViewBridge(lab, loop)
        snapped: list[dict[str, Any]] = []
        bridge.view.apply_params = snapped.append  # type: ignore[method-assign]
        try:
            # Called from another thread, as viser's callbacks are.
            # The panel shows degrees and submits radians under the flat name.
            await asyncio.to_thread(bridge.submit_params, {"wind_dir_rad": math.pi / 2})
            for _ in range(50):
                if math.isclose(lab.params()["wind_dir_rad"], math.pi / 2):
                    break
                await asyncio.sleep(0.02)
            assert math.isclose(lab.params()["wind_dir_rad"], math.pi / 2)
            assert snapped == []
            before = lab.params()
            await asyncio.to_thread(bridge.submit_params, {"tether_density_kg_per_m": 6.0})
            for _ in range(50):
                if snapped:
                    break
                await asyncio.sleep(0.02)
            assert snapped == [before]  # refused: every panel is shown the current values
            assert lab.params() == before
            await asyncio.to_thread(bridge.submit_control, {"action": "start"})
            for _ in range(50):
                if lab.state()["running"]:
                    break
                await asyncio.sleep(0.02)
            assert lab.state()["running"] is True
            await asyncio.to_thread(bridge.submit_control, {"action": "warp"})  # logged, ignored
            await asyncio.sleep(0.1)
            assert lab.alive
        finally:
            await lab.stop()

    asyncio.run(scenario())


def test_only_the_proxy_can_grant_control_in_the_3d_view() -> None:
    lab = Lab(running=False)
    bridge = ViewBridge(lab, asyncio.new_event_loop())
    secret = bridge.upstream_headers[PROXY_SECRET_HEADER]

    def client(**headers: str) -> ViewerClient:
        return ViewerClient(client_id=1, headers=headers)

    assert bridge.client_can_control(client(**{PROXY_SECRET_HEADER: secret, CONTROL_HEADER: "1"}))
    assert not bridge.client_can_control(client(**{PROXY_SECRET_HEADER: secret,
                                                   CONTROL_HEADER: "0"}))
    # A direct connection to the internal port (no secret, or a guessed one) is read-only.
    assert not bridge.client_can_control(client(**{CONTROL_HEADER: "1"}))
    assert not bridge.client_can_control(client(**{PROXY_SECRET_HEADER: "guess",
                                                   CONTROL_HEADER: "1"}))
    assert not bridge.client_can_control(client())
    bridge.loop.close()
