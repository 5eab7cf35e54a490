"""``GET /api/control_view`` on the real server (uvicorn in a subprocess), held to the frames.

A heavy-tether flight: at t = 0 every loop is the design; later the fixed gain's loop gain ratio is
M0/M* of the newest frame (its twin_M over its M_ideal, and sqrt(m/m0) on roll), the adaptive
one's M/M*, and the fixed roll loop leaves the unit circle once the mass passes m0 g_high^2.
"""

from __future__ import annotations

import contextlib
import json
import math
import time
import urllib.error
import urllib.request
from collections.abc import Iterator
from concurrent.futures import ThreadPoolExecutor
from typing import Any

import numpy as np
import pytest
from websockets.sync.client import connect

from app.routes.control_view import MIN_REFRESH_S, ControlViewResponse
from sim_core import loop_analysis as la
from sim_core import scenarios
from sim_core.params import CHANNELS


def _call(base: str, method: str, path: str, body: dict[str, Any] | None = None) -> bytes:
    data = None if body is None else json.dumps(body).encode()
    req = urllib.request.Request(base + path, data=data, method=method,
                                 headers={"Content-Type": "application/json"})
    with urllib.request.urlopen(req, timeout=30) as resp:
        return resp.read()


def _json(base: str, method: str, path: str, body: dict[str, Any] | None = None) -> Any:
    return json.loads(_call(base, method, path, body))


def _view(base: str) -> dict[str, Any]:
    view = _json(base, "GET", "/api/control_view")
    ControlViewResponse.model_validate(view)  # the documented schema
    return view


def _fly_to(base: str, t_s: float) -> dict[str, float]:
    """Fly until ``t_s``, pause, and return the newest frame as a websocket client saw it."""
    with connect(base.replace("http://", "ws://", 1) + "/ws") as ws:
        hello = json.loads(ws.recv(timeout=10))
        names = [f["name"] for f in hello["schema"]]
        last: list[float] | None = None
        _json(base, "POST", "/api/control", {"action": "start"})
        deadline = time.monotonic() + 120.0
        while last is None or last[0] < t_s:
            assert time.monotonic() < deadline, "the lab does not reach the time asked for"
            msg = json.loads(ws.recv(timeout=10))
            if msg["type"] == "frames" and msg["schema_id"] == hello["schema_id"]:
                last = msg["rows"][-1]
        _json(base, "POST", "/api/control", {"action": "pause"})
        with contextlib.suppress(TimeoutError):  # the rows flushed at the pause, then silence
            while True:
                msg = json.loads(ws.recv(timeout=1.0))
                if msg["type"] == "frames" and msg["schema_id"] == hello["schema_id"]:
                    last = msg["rows"][-1]
    return dict(zip(names, last, strict=True))


@pytest.fixture(scope="module")
def server(serve: Any) -> Iterator[str]:
    # The 3D view off: the control view's own subscription to the frames is what is tested.
    with serve("control_view_server", {"TETHERLAB_VISER": "0"}) as base:
        _json(base, "POST", "/api/control", {"action": "pause"})
        _json(base, "POST", "/api/preset", {"name": "heavy-tether", "seed": 0})
        _json(base, "POST", "/api/control", {"action": "pause"})
        _json(base, "PATCH", "/api/params", {"speed": 10})
        yield base


def test_at_t0_every_loop_is_the_design(server: str) -> None:
    _json(server, "POST", "/api/control", {"action": "reset"})
    view = _view(server)
    config = scenarios.get("heavy-tether")
    assert view["t_s"] == 0.0 and view["mass_kg"] == config.quad.mass0_kg
    assert view["sample_time_s"] == config.sample_time_s
    for ch in CHANNELS:
        loops = view["channels"][ch]["loops"]
        for name in la.LOOPS:
            assert loops[name]["gain_ratio"] == pytest.approx(1.0, rel=1e-12)
            np.testing.assert_allclose(loops[name]["poles_z"], loops["designed"]["poles_z"],
                                       atol=1e-9)
            assert loops[name]["stable"]


def test_the_poles_move_with_the_mass_as_the_frames_say(server: str) -> None:
    config = scenarios.get("heavy-tether")
    m0 = config.quad.mass0_kg
    g_high = la.gain_margins(config.gains, config.sample_time_s)[1]
    limit_kg = la.fixed_gain_limit_kg(config, "roll", g_high)
    _json(server, "POST", "/api/control", {"action": "reset"})
    radius = []
    for t_s in (30.0, 62.0):
        row = _fly_to(server, t_s)
        body = _call(server, "GET", "/api/control_view")
        # Paused: the same frame, the same (cached) answer.
        assert _call(server, "GET", "/api/control_view") == body
        view = _view(server)
        assert view["t_s"] == row["t_s"] and view["mass_kg"] == row["mass_kg"]
        for ch in CHANNELS:
            loops = view["channels"][ch]["loops"]
            fixed = loops["fixed"]["gain_ratio"]
            assert fixed == pytest.approx(row[f"twin_M_{ch}"] / row[f"M_ideal_{ch}"], rel=1e-12)
            assert loops["adaptive"]["gain_ratio"] == pytest.approx(
                row[f"M_{ch}"] / row[f"M_ideal_{ch}"], rel=1e-12)
            assert loops["fixed"]["stable"] == (fixed < g_high)
        roll = view["channels"]["roll"]["loops"]
        assert roll["fixed"]["gain_ratio"] == pytest.approx(math.sqrt(row["mass_kg"] / m0),
                                                            rel=1e-12)
        radius.append(max(math.hypot(*p) for p in roll["fixed"]["poles_z"]))
        # The adaptive M keeps the roll loop near the design.
        assert roll["adaptive"]["stable"]
    # Heavier, the fixed roll loop's poles have moved out, past the unit circle beyond m0 g_high^2.
    assert radius[1] > radius[0]
    assert row["mass_kg"] > limit_kg and radius[1] > 1.0


def test_many_viewers_share_one_analysis(server: str) -> None:
    _json(server, "POST", "/api/control", {"action": "start"})
    try:
        start = time.monotonic()
        with ThreadPoolExecutor(8) as pool:
            views = list(pool.map(lambda _: _json(server, "GET", "/api/control_view"), range(40)))
        elapsed = time.monotonic() - start
    finally:
        _json(server, "POST", "/api/control", {"action": "pause"})
    times = {v["t_s"] for v in views}
    # One analysis per MIN_REFRESH_S of wall time at most, however many viewers ask.
    assert len(times) <= 2 + elapsed / MIN_REFRESH_S
    assert len(times) < len(views)


def test_a_paused_labs_view_is_revalidated_without_its_body(server: str) -> None:
    with urllib.request.urlopen(server + "/api/control_view", timeout=30) as resp:
        etag = resp.headers["ETag"]
        assert resp.read() and etag
    req = urllib.request.Request(server + "/api/control_view", headers={"If-None-Match": etag})
    with pytest.raises(urllib.error.HTTPError) as info:
        urllib.request.urlopen(req, timeout=30)
    assert info.value.code == 304 and info.value.read() == b""
    req = urllib.request.Request(server + "/api/control_view", headers={"If-None-Match": '"x"'})
    with urllib.request.urlopen(req, timeout=30) as resp:
        assert resp.status == 200 and json.loads(resp.read())["channels"]
