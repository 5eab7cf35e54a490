"""The timeline: marks of the flight's events, and a buffered moment shown while paused.

In the lab (a recording subscriber stands for the 3D view), through the API in process, and on the
real server with a websocket client.
"""

from __future__ import annotations

import asyncio
import json
import math
import time
from collections.abc import Iterator, Mapping
from typing import Any

import httpx
import numpy as np
import pytest
from fastapi.testclient import TestClient
from viser_client import ViserTestClient
from websockets.sync.client import connect
from ws_helpers import ws_until

from app.lab import Lab, LabConflictError
from app.main import create_app
from app.settings import Settings

BASE = "http://127.0.0.1:8000"
TOKEN = "timeline-token-0123456789"


class Recorder:
    """A local subscriber: what the 3D view would be shown."""

    def __init__(self) -> None:
        self.frames: list[dict[str, float]] = []

    def deliver(self, kind: str, message: Mapping[str, Any]) -> None:
        if kind == "frame":
            self.frames.append(dict(message))


def test_a_paused_lab_shows_the_buffered_frame_nearest_a_time() -> None:
    async def scenario() -> None:
        lab = Lab()
        await lab.start()
        view = Recorder()
        try:
            for _ in range(20):
                lab.run_control("step")
            rows = lab.history.snapshot().array()
            lab.subscribe(view)
            view.frames.clear()
            state = lab.show_time(0.101)  # nearest frame: t = 0.1, the sixth
            assert state["cursor_t_s"] == pytest.approx(0.1)
            assert len(view.frames) == 1
            shown = view.frames[0]
            assert [shown[n] for n in lab.field_names] == pytest.approx(rows[5].tolist(),
                                                                        nan_ok=True)
            assert lab.state()["t_s"] == pytest.approx(0.4)  # the flight itself did not move
            assert lab.run_control("step")["cursor_t_s"] is None  # flying again: the live end
            lab.show_time(0.0)
            assert lab.run_control("start")["cursor_t_s"] is None
            with pytest.raises(LabConflictError, match=r"^t_s: "):
                lab.show_time(0.0)
        finally:
            await lab.stop()

    asyncio.run(scenario())


@pytest.mark.parametrize("bad", [math.nan, math.inf, -0.5, 99.0, "1.0", True, None, [1.0],
                                 10**400])
def test_a_time_outside_the_buffered_flight_is_refused_and_changes_nothing(bad: Any) -> None:
    async def scenario() -> None:
        lab = Lab()
        await lab.start()
        view = Recorder()
        try:
            for _ in range(5):
                lab.run_control("step")
            lab.show_time(0.04)
            lab.subscribe(view)
            view.frames.clear()
            with pytest.raises(ValueError, match=r"^t_s: must be (a number|a finite number|"
                                                 r"within the buffered flight, 0 to 0.08 s$)"):
                lab.show_time(bad)
            assert lab.cursor_t_s == pytest.approx(0.04) and view.frames == []
        finally:
            await lab.stop()

    asyncio.run(scenario())


def test_marks_follow_the_flight_and_travel_with_params() -> None:
    async def scenario() -> None:
        lab = Lab()
        await lab.start()
        try:
            for _ in range(10):
                lab.run_control("step")
            lab.update_params({"wind_speed_mps": 2.5, "speed": 2})
            lab.update_params({"wind_speed_mps": 2.5})  # no change, no mark
            marks = lab.timeline()["marks"]
            assert marks[-1] == {"t_s": pytest.approx(0.2), "kind": "param",
                                 "text": "wind_speed_mps = 2.5"}
            assert lab._params_message()["marks"] == marks
            lab.preset("excitation", 3)
            assert lab.timeline() == {"t0_s": 0.0, "t1_s": 0.0, "marks": [
                {"t_s": 0.0, "kind": "preset", "text": "preset excitation, seed 3"}]}
            lab.run_control("step")
            lab.run_control("step")
            lab.run_control("reset", 4)
            assert [m["kind"] for m in lab.timeline()["marks"]] == ["reset"]
        finally:
            await lab.stop()

    asyncio.run(scenario())


# -- the API in process ------------------------------------------------------------------------------


def _settings(**kwargs: Any) -> Settings:
    return Settings(**{"host": "127.0.0.1", "token": None, "allowed_origins": [], "viser": False,
                       **kwargs})


@pytest.fixture(scope="module")
def client() -> Iterator[TestClient]:
    with TestClient(create_app(_settings(), lab_options={"running": False}), base_url=BASE) as c:
        yield c


def test_the_api_refuses_bad_times_naming_t_s(client: TestClient) -> None:
    client.post("/api/control", json={"action": "reset"})
    for _ in range(3):
        client.post("/api/control", json={"action": "step"})
    for body in ({"t_s": "soon"}, {"t_s": 5.0}, {"t_s": -1}, {}, {"t_s": True}):
        r = client.post("/api/timeline", json=body)
        assert r.status_code == 422, (body, r.text)
        assert r.json()["detail"][0]["loc"] == ["body", "t_s"], r.text
        assert "soon" not in r.text
    r = client.post("/api/timeline", content=b'{"t_s": NaN}', headers={"content-type":
                                                                        "application/json"})
    assert r.status_code == 422 and r.json()["detail"][0]["msg"].startswith("t_s: ")
    r = client.post("/api/timeline", json={"t_s": 0.02, "x": 1})
    assert r.status_code == 422
    r = client.post("/api/timeline", json={"t_s": 0.02})
    assert r.status_code == 200 and r.json()["cursor_t_s"] == pytest.approx(0.02)
    assert client.get("/api/state").json()["cursor_t_s"] == pytest.approx(0.02)
    body = client.get("/api/timeline").json()
    assert body["t0_s"] == 0.0 and body["t1_s"] == pytest.approx(0.04)
    assert body["marks"][0]["kind"] == "reset"
    client.post("/api/control", json={"action": "start"})
    r = client.post("/api/timeline", json={"t_s": 0.02})
    assert r.status_code == 409 and r.json()["detail"][0]["msg"].startswith("t_s: ")
    client.post("/api/control", json={"action": "pause"})


def test_moving_the_timeline_needs_the_token() -> None:
    app = create_app(_settings(token=TOKEN), lab_options={"running": False})
    with TestClient(app, base_url=BASE) as c:
        auth = {"Authorization": f"Bearer {TOKEN}"}
        assert c.post("/api/control", json={"action": "step"}, headers=auth).status_code == 200
        r = c.post("/api/timeline", json={"t_s": 0.0})
        assert r.status_code == 403 and r.json()["detail"][0]["msg"].startswith("token: ")
        assert c.get("/api/state").json()["cursor_t_s"] is None
        assert c.get("/api/timeline").status_code == 200  # reading stays open
        r = c.post("/api/timeline", json={"t_s": 0.0}, headers=auth)
        assert r.status_code == 200 and r.json()["cursor_t_s"] == 0.0


# -- the real server -----------------------------------------------------------------------------------


@pytest.fixture(scope="module")
def paused_server(serve: Any) -> Iterator[str]:
    """A fresh server as a teacher meets it: waiting, paused, with the default lesson."""
    with serve("timeline", {"TETHERLAB_AUTOSTART": "0"}) as base:
        yield base


def test_on_the_real_server_the_cursor_comes_and_goes_with_the_state(paused_server: str) -> None:
    base = paused_server
    ws_url = base.replace("http://", "ws://", 1) + "/ws"
    with httpx.Client(base_url=base, timeout=10) as http, connect(ws_url) as ws:
        hello = json.loads(ws.recv(timeout=10))
        assert hello["state"]["running"] is False and hello["state"]["t_s"] == 0.0
        assert hello["state"]["lesson"]["state"] == "ready"
        for _ in range(10):
            assert http.post("/api/control", json={"action": "step"}).status_code == 200
        r = http.post("/api/timeline", json={"t_s": 0.047})
        assert r.status_code == 200 and r.json()["cursor_t_s"] == pytest.approx(0.04)
        ws_until(ws, lambda m: m["type"] == "state"
                 and m["state"]["cursor_t_s"] == pytest.approx(0.04))
        assert http.post("/api/timeline", json={"t_s": 1.0}).status_code == 422
        http.patch("/api/params", json={"noise_deg": 0.2})
        msg = ws_until(ws, lambda m: m["type"] == "params"
                       and any(k["kind"] == "param" for k in m["marks"]))
        assert {"t_s": pytest.approx(0.2), "kind": "param", "text": "noise_deg = 0.2"} \
            in msg["marks"]
        http.post("/api/control", json={"action": "step"})
        ws_until(ws, lambda m: m["type"] == "state" and m["state"]["cursor_t_s"] is None)


def _quad(client: ViserTestClient) -> np.ndarray | None:
    quad = client.nodes.get("/quad")
    return None if quad is None or quad.position is None else np.array(quad.position)


def test_on_the_real_server_the_3d_view_shows_the_chosen_moment(paused_server: str) -> None:
    base = paused_server
    with httpx.Client(base_url=base, timeout=10) as http:
        http.post("/api/preset", json={"name": "paper", "seed": 0})
        http.patch("/api/params", json={"speed": 10})
        http.post("/api/control", json={"action": "start"})
        deadline = time.monotonic() + 120
        while http.get("/api/state").json()["t_s"] < 20.0:  # the climb has begun
            assert time.monotonic() < deadline
            time.sleep(0.2)
        http.post("/api/control", json={"action": "pause"})
        client = ViserTestClient(base.replace("http://", "ws://", 1) + "/viser")
        try:
            client.send_camera()
            assert client.wait_for(lambda c: _quad(c) is not None, timeout=30)
            shown = {}
            for t in (1.0, 19.0, 1.0):
                before = len(client.nodes["/quad"].positions)
                r = http.post("/api/timeline", json={"t_s": t})
                assert r.status_code == 200 and r.json()["cursor_t_s"] == pytest.approx(t)
                assert client.wait_for(lambda c, n=before: len(c.nodes["/quad"].positions) > n)
                position = _quad(client)
                assert position is not None
                if t in shown:
                    assert np.array_equal(position, shown[t])  # the same moment, the same pose
                shown[t] = position
            assert np.linalg.norm(shown[19.0] - shown[1.0]) > 0.1  # another moment, elsewhere
        finally:
            client.close()
