"""The 3D view of the real server (``tetherlab serve`` subprocess), reached through its one public
port: a Python client speaking viser's protocol on ``/viser``, the dashboard's ``/ws`` and REST.
"""

from __future__ import annotations

import contextlib
import json
import time
import urllib.request
from collections.abc import Callable, Iterator
from typing import Any

import numpy as np
import pytest
from viser_client import SUBPROTOCOL, ViserTestClient, wait_gui
from websockets.sync.client import connect
from ws_helpers import ws_until

from app.view3d import CONTROL_LABELS, FOLLOW_LABEL
from sim_core.params import SPEC

DENSITY = CONTROL_LABELS["tether_density_kg_per_m"]


@pytest.fixture
def reset_live(reset_live: Callable[[], Any]) -> Iterator[Callable[[], Any]]:
    """The shared server back to the paper preset, x1, running, before and after the test."""
    yield reset_live
    reset_live()


def get_json(base_url: str, path: str) -> dict[str, Any]:
    with urllib.request.urlopen(base_url + path, timeout=10) as resp:
        return json.loads(resp.read())


def patch(base_url: str, changes: dict[str, Any]) -> dict[str, Any]:
    req = urllib.request.Request(base_url + "/api/params", data=json.dumps(changes).encode(),
                                 method="PATCH", headers={"Content-Type": "application/json"})
    with urllib.request.urlopen(req, timeout=10) as resp:
        assert resp.status == 200
        return json.loads(resp.read())


@contextlib.contextmanager
def viser_client(base_url: str, **kwargs: Any) -> Iterator[ViserTestClient]:
    client = ViserTestClient(base_url.replace("http://", "ws://", 1) + "/viser", **kwargs)
    try:
        client.send_camera()  # a browser's first message: viser registers the client on it
        yield client
    finally:
        client.close()






def test_viser_page_through_the_public_port(live_server: str) -> None:
    with urllib.request.urlopen(live_server + "/viser/", timeout=10) as resp:
        assert resp.status == 200
        assert resp.headers["content-type"].startswith("text/html")
        assert b"<html" in resp.read().lower()


def test_scene_is_live(live_server: str, reset_live: Callable[[], Any]) -> None:
    with viser_client(live_server) as client:
        assert client.subprotocol == SUBPROTOCOL
        wanted = {"/quad", "/quad/body", *(f"/quad/rotor_{i}" for i in range(1, 5)), "/tether",
                  "/wind", "/trail"}
        assert client.wait_for(lambda c: wanted <= set(c.nodes)), sorted(wanted - set(client.nodes))
        assert client.nodes["/tether"].type == "LineSegmentsMessage"
        assert client.nodes["/wind"].type == "ArrowMessage"
        assert client.nodes["/trail"].type == "LineSegmentsMessage"
        assert client.wait_for(lambda c: len(c.nodes["/quad"].positions) >= 5)
        first = client.nodes["/quad"].positions[-1]
        time.sleep(1.0)
        with client._cond:
            quad = client.nodes["/quad"]
            last = quad.positions[-1]
            assert len(quad.positions) >= 30  # about 50 a second
            assert quad.visible is True
            assert abs(last[2] - first[2]) > 0.05, (first, last)  # the paper flight climbs
            tether = np.asarray(client.nodes["/tether"].props["points"]).reshape(-1, 2, 3)
        assert np.allclose(tether[0, 1], last, atol=0.05)
        # A REST change shows in the scene: wind makes the arrow appear.
        patch(live_server, {"wind_speed_mps": 4.0})
        assert client.wait_for(lambda c: c.nodes["/wind"].visible is True)


def quad_position(client: ViserTestClient) -> np.ndarray | None:
    with client._cond:
        quad = client.nodes.get("/quad")
        return None if quad is None or quad.position is None else np.array(quad.position)


def distance_to_path(point: np.ndarray, path: np.ndarray) -> float:
    """Distance from ``point`` to the polyline through ``path`` (n x 3)."""
    a, b = path[:-1], path[1:]
    ab = b - a
    length2 = np.maximum((ab * ab).sum(axis=1), 1e-12)
    s = np.clip(((point - a) * ab).sum(axis=1) / length2, 0.0, 1.0)
    return float(np.linalg.norm(a + s[:, None] * ab - point, axis=1).min())


def test_camera_follows_the_flight(live_server: str, reset_live: Callable[[], Any]) -> None:
    with viser_client(live_server) as client:
        follow = wait_gui(client, FOLLOW_LABEL)
        assert follow.value is True  # by default
        # The paper flight climbs to 10 m: wait until it is well off the ground.
        assert client.wait_for(lambda c: (p := quad_position(c)) is not None and p[2] > 2.0,
                               timeout=30), quad_position(client)
        for _ in range(3):  # a browser reports the poses it is given; none of them is a drag
            client.echo_camera()
            time.sleep(0.3)
        with client._cond:
            quad = quad_position(client)
            look_at = client.camera["look_at"].copy()
            recent = np.array(client.nodes["/quad"].positions[-25:])  # its last 0.5 s
        # The camera aims at the quad as it was at the last camera update (12 a second): on its
        # recent path (viser sends only the newest pose of each message window, so the path's
        # points are sparse: the distance is to its segments).
        miss = distance_to_path(look_at, recent)
        assert miss < 0.05, (look_at, recent[-1], miss)
        assert client.sees(quad, margin=0.2)
        assert client.sees((0.0, 0.0, 0.0), margin=0.9)  # the anchor, so the tether, in view
        assert client.gui[follow.uuid].value is True
        # Unticked, the camera stays where it is while the quad flies on.
        client.set_gui_value(follow.uuid, False)
        time.sleep(0.5)
        with client._cond:
            moves, position = len(client.camera_moves), client.camera["position"].copy()
        time.sleep(1.5)
        assert len(client.camera_moves) == moves
        assert np.array_equal(client.camera["position"], position)
        assert np.linalg.norm(quad_position(client) - quad) > 0.1  # the quad did move


def test_gui_slider_changes_the_simulation(live_server: str,
                                           reset_live: Callable[[], Any]) -> None:
    ws_url = live_server.replace("http://", "ws://", 1) + "/ws"
    with viser_client(live_server) as client, connect(ws_url) as ws:
        hello = json.loads(ws.recv(timeout=5))
        assert hello["access"] == {"control": True, "token_required": False}
        names = [f["name"] for f in hello["schema"]]
        idx = names.index("tether_density_kg_per_m")
        slider = wait_gui(client, DENSITY)
        assert slider.props["disabled"] is False
        client.set_gui_value(slider.uuid, 0.45)  # what the browser sends when the slider moves
        msg = ws_until(ws, lambda m: m["type"] == "params"
                       and m["params"]["tether_density_kg_per_m"] == 0.45)
        assert msg["params"]["tether_density_kg_per_m"] == 0.45
        ws_until(ws, lambda m: m["type"] == "frames" and m["rows"][-1][idx] == 0.45)
        assert get_json(live_server, "/api/params")["tether_density_kg_per_m"] == 0.45


def test_rest_change_moves_the_slider(live_server: str, reset_live: Callable[[], Any]) -> None:
    with viser_client(live_server) as a, viser_client(live_server) as b:
        slider_a, slider_b = wait_gui(a, DENSITY), wait_gui(b, DENSITY)
        patch(live_server, {"tether_density_kg_per_m": 0.3})
        for client, slider in ((a, slider_a), (b, slider_b)):  # every open page follows
            assert client.wait_for(lambda c, s=slider: (s.uuid, {"value": 0.3}) in c.gui_updates)
            assert client.gui[slider.uuid].value == 0.3
        # The slider's own update is never echoed back as a change: nothing else moves.
        time.sleep(0.5)
        assert get_json(live_server, "/api/params")["tether_density_kg_per_m"] == 0.3


def test_refused_gui_change_snaps_back(live_server: str, reset_live: Callable[[], Any]) -> None:
    before = get_json(live_server, "/api/params")["tether_density_kg_per_m"]
    with viser_client(live_server) as client:
        slider = wait_gui(client, DENSITY)
        # beyond the spec's range (a client that ignores the slider's max)
        client.set_gui_value(slider.uuid, SPEC["tether_density_kg_per_m"].hi + 1.0)
        assert client.wait_for(lambda c: c.gui[slider.uuid].value == before
                               and (slider.uuid, {"value": before}) in c.gui_updates)
    assert get_json(live_server, "/api/params")["tether_density_kg_per_m"] == before


def test_gui_button_controls_the_run(live_server: str, reset_live: Callable[[], Any]) -> None:
    with viser_client(live_server) as client:
        button = wait_gui(client, "Pause")
        client.set_gui_value(button.uuid, True)
        deadline = time.monotonic() + 5
        while get_json(live_server, "/api/state")["running"] and time.monotonic() < deadline:
            time.sleep(0.05)
        assert get_json(live_server, "/api/state")["running"] is False
