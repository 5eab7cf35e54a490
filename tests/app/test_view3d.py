"""The viser 3D view and its proxy, end to end: real viser, real uvicorn, a protocol-level client."""

from __future__ import annotations

import contextlib
import dataclasses
import math
import socket
import threading
import time
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import Any

import httpx
import numpy as np
import pytest
import uvicorn
import viser
from fastapi import FastAPI
from viser_client import SUBPROTOCOL, Gui, ViserTestClient, wait_gui

import sim_core
from app.view3d import (
    BUTTON_LABELS,
    CONTROL_BY_NAME,
    CONTROL_LABELS,
    CONTROLS,
    FOLLOW_DEFAULT,
    FOLLOW_LABEL,
    HEALTH_FIELDS,
    NODE_NAMES,
    QUAD_RADIUS_M,
    View3D,
    rotor_color,
    step_decimals,
)
from app.viser_proxy import (
    RENDER_COOKIE,
    client_message_allowed,
    make_viser_router,
    same_origin,
)
from sim_core.params import SPEC

INDEX_HTML = Path(viser.__file__).parent / "client" / "build" / "index.html"


class Recorder:
    """Fake submit_params / submit_control: records calls from viser's threads."""

    def __init__(self) -> None:
        self.params: list[dict] = []
        self.controls: list[dict] = []
        self._cond = threading.Condition()

    def submit_params(self, changes: dict) -> None:
        with self._cond:
            self.params.append(dict(changes))
            self._cond.notify_all()

    def submit_control(self, command: dict) -> None:
        with self._cond:
            self.controls.append(dict(command))
            self._cond.notify_all()

    def wait(self, predicate: Callable[[Recorder], bool], timeout: float = 5.0) -> bool:
        with self._cond:
            return self._cond.wait_for(lambda: predicate(self), timeout=timeout)


@pytest.fixture(scope="module")
def frames() -> list[dict[str, float]]:
    config = dataclasses.replace(sim_core.scenarios.get("paper"), twin=True)
    sim = sim_core.Simulation(config, seed=0)
    return [sim.step() for _ in range(300)]


@pytest.fixture
def recorder() -> Recorder:
    return Recorder()


@contextlib.contextmanager
def running_view(recorder: Recorder, **kwargs) -> Iterator[View3D]:
    view = View3D(submit_params=recorder.submit_params, submit_control=recorder.submit_control,
                  **kwargs)
    view.start()
    try:
        yield view
    finally:
        view.stop()


@pytest.fixture
def view(recorder: Recorder) -> Iterator[View3D]:
    with running_view(recorder) as v:
        yield v


@contextlib.contextmanager
def serving(app: FastAPI) -> Iterator[int]:
    """A real uvicorn on a free loopback port, in a thread; yields the port."""
    sock = socket.socket(socket.AF_INET, socket.SOCK_STREAM)
    sock.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
    sock.bind(("127.0.0.1", 0))
    port = sock.getsockname()[1]
    server = uvicorn.Server(uvicorn.Config(app, log_level="warning", lifespan="off"))
    thread = threading.Thread(target=server.run, kwargs={"sockets": [sock]}, daemon=True)
    thread.start()
    deadline = time.monotonic() + 10.0
    while not server.started and time.monotonic() < deadline:
        time.sleep(0.02)
    assert server.started, "uvicorn did not start"
    try:
        yield port
    finally:
        server.should_exit = True
        thread.join(timeout=10.0)
        sock.close()


def proxy_app(view: View3D, **kwargs) -> FastAPI:
    app = FastAPI()
    app.include_router(make_viser_router(lambda: view.port, **kwargs))
    return app


@pytest.fixture
def public_port(view: View3D) -> Iterator[int]:
    with serving(proxy_app(view)) as port:
        yield port


@contextlib.contextmanager
def connected(port: int, path: str = "/viser/", **kwargs) -> Iterator[ViserTestClient]:
    client = ViserTestClient(f"ws://127.0.0.1:{port}{path}", **kwargs)
    try:
        client.send_camera()  # a browser's first message; viser registers the client on it
        yield client
    finally:
        client.close()




# -- HTTP ---------------------------------------------------------------------------------------
def test_index_html_through_proxy(public_port: int) -> None:
    base = f"http://127.0.0.1:{public_port}"
    r = httpx.get(f"{base}/viser/")
    assert r.status_code == 200
    assert r.headers["content-type"].startswith("text/html")
    assert r.content == INDEX_HTML.read_bytes()
    # Without gzip in Accept-Encoding, viser sends it plain; with it, the gzip passes through.
    plain = httpx.get(f"{base}/viser/", headers={"accept-encoding": "identity"})
    assert plain.content == INDEX_HTML.read_bytes()
    assert plain.headers.get("content-encoding", "identity") == "identity"
    redirect = httpx.get(f"{base}/viser", follow_redirects=False)
    assert redirect.status_code == 307 and redirect.headers["location"] == "/viser/"
    assert httpx.get(f"{base}/viser/no-such-file.js").status_code == 404
    assert httpx.get(f"{base}/viser/%2e%2e/%2e%2e/etc/passwd").status_code == 404


# -- scene --------------------------------------------------------------------------------------
def test_scene_nodes_and_motion(view: View3D, public_port: int,
                                frames: list[dict[str, float]]) -> None:
    with connected(public_port) as client:
        assert client.subprotocol == SUBPROTOCOL == f"viser-v{viser.__version__}"
        for f in frames[:50]:
            view.update(f)
        assert client.wait_for(lambda c: set(NODE_NAMES) <= set(c.nodes)), (
            sorted(set(NODE_NAMES) - set(client.nodes)))
        for i in range(1, 5):
            assert f"/quad/rotor_{i}" in client.nodes
        assert client.nodes["/quad/axes"].type == "FrameMessage"
        assert client.nodes["/tether"].type == "LineSegmentsMessage"
        assert client.nodes["/wind"].type == "ArrowMessage"
        assert client.nodes["/trail"].type == "LineSegmentsMessage"
        assert client.nodes["/ground"].type == "GridMessage"
        assert client.nodes["/ghost/body"].props["opacity"] < 1.0
        assert client.nodes["/twin/body"].props["opacity"] < 1.0

        def at(frame: dict[str, float]) -> Callable[[ViserTestClient], bool]:
            target = (frame["x_m"], frame["y_m"], frame["z_m"])
            return lambda c: c.nodes["/quad"].position is not None and np.allclose(
                c.nodes["/quad"].position, target, atol=1e-6)

        assert client.wait_for(at(frames[49]))
        first = client.nodes["/quad"].position
        for f in frames[50:250]:
            view.update(f)
        assert client.wait_for(at(frames[249]))
        last = client.nodes["/quad"].position
        assert np.linalg.norm(np.subtract(last, first)) > 0.5
        assert len(client.nodes["/quad"].positions) >= 2

        with client._cond:
            quad = client.nodes["/quad"]
            assert quad.visible is True
            expected_q = sim_core.rotations.quat_wxyz_zup(
                frames[249]["roll"], frames[249]["pitch"], frames[249]["yaw"])
            assert np.allclose(quad.wxyz, expected_q, atol=1e-6)
            tether = np.asarray(client.nodes["/tether"].props["points"]).reshape(-1, 2, 3)
            assert np.allclose(tether[0, 1], last, atol=1e-4)
            assert np.allclose(tether[0, 0], (0.0, 0.0, 0.0))
            trail = np.asarray(client.nodes["/trail"].props["points"]).reshape(-1, 2, 3)
            assert trail.shape == (499, 2, 3)
            # One trail point per 0.1 s (5 frames): the newest is one of the last five positions.
            recent = [(f["x_m"], f["y_m"], f["z_m"]) for f in frames[245:250]]
            assert any(np.allclose(trail[-1, 1], p, atol=1e-3) for p in recent)
            assert np.allclose(trail[-1, 0], trail[-2, 1])
            ghost = client.nodes["/ghost"]
            assert np.allclose(ghost.position, (frames[249]["x_m"], frames[249]["y_m"],
                                                frames[249]["alt_ref"]), atol=1e-6)
            twin = client.nodes["/twin"]
            assert twin.visible is True
            assert np.allclose(twin.position, (frames[249]["twin_x_m"], frames[249]["twin_y_m"],
                                               frames[249]["twin_z_m"]), atol=1e-6)
            rotor = client.nodes["/quad/rotor_1"].props["color"]
            assert tuple(rotor) == rotor_color(frames[249]["omega_1_radps"], 1300.0)
            assert client.nodes["/wind"].visible is False  # the paper scenario is calm


def test_wind_arrow_and_nan_frames(view: View3D, public_port: int,
                                   frames: list[dict[str, float]]) -> None:
    with connected(public_port) as client:
        windy = dict(frames[10], wind_x_mps=4.0, wind_y_mps=-2.0, wind_z_mps=0.5)
        view.update(windy)
        assert client.wait_for(lambda c: "/wind" in c.nodes and c.nodes["/wind"].visible)
        pts = np.asarray(client.nodes["/wind"].props["points"]).reshape(-1, 2, 3)
        assert np.allclose(pts[0, 1] - pts[0, 0], np.array([4.0, -2.0, 0.5]) * 0.25, atol=1e-5)
        view.update({name: math.nan for name in frames[0]})  # a NaN state must not break anything
        assert client.wait_for(lambda c: c.nodes["/quad"].visible is False
                               and c.nodes["/twin"].visible is False)
        view.update(frames[11])
        assert client.wait_for(lambda c: c.nodes["/quad"].visible is True)


class FakeClock:
    """Wall-clock seconds that move only when told (one 50 Hz tick per frame here)."""

    def __init__(self) -> None:
        self.now_s = 1000.0

    def __call__(self) -> float:
        return self.now_s


def fly(view: View3D, clock: FakeClock, frames: list[dict[str, float]],
        epoch: int | None = None) -> None:
    for f in frames:
        clock.now_s += 0.02
        view.update(f, epoch)


def spy_camera_messages(view: View3D) -> list[str]:
    """The types of the camera messages the server queues for its (one) client from now on."""
    conn = next(iter(view.server.get_clients().values()))._websock_connection
    queue, sent = conn.queue_message, []

    def spy(message: Any) -> None:
        if type(message).__name__.startswith("SetCamera"):
            sent.append(type(message).__name__)
        queue(message)

    conn.queue_message = spy
    return sent


def camera_moves(client: ViserTestClient) -> int:
    with client._cond:
        return sum(kind == "SetCameraPositionMessage" for _, kind in client.camera_moves)


@pytest.fixture
def clocked(recorder: Recorder) -> Iterator[tuple[View3D, FakeClock, int]]:
    clock = FakeClock()
    with running_view(recorder, clock=clock) as v, serving(proxy_app(v)) as port:
        yield v, clock, port


def climb(frames: list[dict[str, float]]) -> list[dict[str, float]]:
    """The quad climbs from 4 m at 0.5 m/s, 2 m north and 3 m west of the anchor, then hovers."""
    return [dict(f, x_m=2.0, y_m=3.0, z_m=4.0 + 0.01 * min(i, 200)) for i, f in enumerate(frames)]


@contextlib.contextmanager
def following(clocked: tuple[View3D, FakeClock, int]) -> Iterator[tuple[ViserTestClient, Gui]]:
    """A connected client and its follow box."""
    with connected(clocked[2]) as client:
        follow = wait_gui(client, FOLLOW_LABEL)
        # The panel can exist before viser has applied the client's first camera message; until
        # then the server cannot aim that camera. Wait for it, as a browser's later frames would.
        deadline = time.monotonic() + 10.0
        while not server_knows_camera(clocked[0]) and time.monotonic() < deadline:
            time.sleep(0.02)
        assert server_knows_camera(clocked[0]), "the server never took the client's camera"
        yield client, follow


def server_knows_camera(view: View3D) -> bool:
    """Whether viser has a camera pose from every connected client."""
    clients = list(view.server.get_clients().values())
    try:
        return bool(clients) and all(c.camera.position is not None for c in clients)
    except AssertionError:  # viser's "no camera message yet"
        return False


def test_camera_follows_the_quad_by_default(clocked: tuple[View3D, FakeClock, int],
                                            frames: list[dict[str, float]]) -> None:
    view, clock, _ = clocked
    path = climb(frames)
    with following(clocked) as (client, follow):
        assert follow.value is True and FOLLOW_DEFAULT is True
        # A browser's start-up poses (before it applied any camera move of ours): not a drag.
        client.send_camera((3.0, 3.0, 3.0), (0.0, 0.0, 0.0))
        sent = spy_camera_messages(view)
        fly(view, clock, path[:100])  # 2 s
        n = sent.count("SetCameraPositionMessage")
        # At most 12 camera updates a second; 50 Hz frames make it one every fifth frame.
        assert 10 * 2 - 1 <= n <= 12 * 2 + 1, sent
        assert client.wait_for(lambda c: camera_moves(c) >= 1)
        fly(view, clock, path[100:])  # the climb ends at 6 m; 2 s of hover
        quad = np.array((2.0, 3.0, 6.0))
        assert client.wait_for(lambda c: np.linalg.norm(c.camera["look_at"] - quad) < 0.05), (
            client.camera)
        server_cam = next(iter(view.server.get_clients().values())).camera
        assert np.allclose(server_cam.look_at, client.camera["look_at"], atol=1e-9)
        assert np.allclose(server_cam.position, client.camera["position"], atol=1e-9)
        # The quad in the middle; the anchor (so the whole tether) inside 85 % of the frustum.
        assert client.sees(quad, margin=0.05)
        assert client.sees((0.0, 0.0, 0.0), margin=0.85)
        assert not client.sees((0.0, 0.0, 0.0), margin=0.6)  # and not from far away
        offset = client.camera["position"] - quad
        elevation = math.degrees(math.atan2(offset[2], math.hypot(offset[0], offset[1])))
        assert 25.0 - 1e-6 <= elevation <= 75.0, elevation  # looks down on the tether
        # The browser reports the pose it was given: that is not the user moving the camera.
        client.echo_camera()
        time.sleep(0.3)
        assert client.gui[follow.uuid].value is True


def test_moving_the_camera_frees_it(clocked: tuple[View3D, FakeClock, int],
                                    frames: list[dict[str, float]]) -> None:
    view, clock, _ = clocked
    path = climb(frames)
    with following(clocked) as (client, follow):
        # viser drops a queued camera move that a newer one supersedes before it is sent, so
        # frames flown all at once may reach the client as one move: fly at a pace it can see.
        for k in range(0, 200, 5):
            fly(view, clock, path[k:k + 5])
            if client.wait_for(lambda c: camera_moves(c) >= 3, timeout=0.1):
                break
        assert client.wait_for(lambda c: camera_moves(c) >= 3)
        client.echo_camera()
        user_pose = (np.array((-20.0, 5.0, 3.0)), np.array((0.0, 0.0, 2.0)))
        client.send_camera(*user_pose)  # a drag: a pose the server never sent
        assert client.wait_for(lambda c: c.gui[follow.uuid].value is False), "follow not freed"
        time.sleep(0.2)
        before = camera_moves(client)
        fly(view, clock, path[200:250])
        time.sleep(0.3)
        assert camera_moves(client) == before  # the camera stays where the user put it
        server_cam = next(iter(view.server.get_clients().values())).camera
        assert np.allclose(server_cam.position, user_pose[0])
        assert np.allclose(server_cam.look_at, user_pose[1])
        # Ticked again: following resumes, from the user's side of the quad.
        client.set_gui_value(follow.uuid, True)
        time.sleep(0.3)
        fly(view, clock, path[250:])
        assert client.wait_for(lambda c: camera_moves(c) > before)
        assert client.wait_for(lambda c: np.linalg.norm(c.camera["look_at"] - (2.0, 3.0, 6.0))
                               < 0.5), client.camera
        # From the user's side (south: x is north) and above, not from where it started.
        assert (client.camera["position"] - client.camera["look_at"])[0] < 0


def test_unticked_box_keeps_the_camera(clocked: tuple[View3D, FakeClock, int],
                                       frames: list[dict[str, float]]) -> None:
    view, clock, _ = clocked
    with following(clocked) as (client, follow):
        client.set_gui_value(follow.uuid, False)
        # The box's change reaches the server asynchronously: wait until it has taken effect.
        deadline = time.monotonic() + 10.0
        while any(p.follow for p in view._panels.values()) and time.monotonic() < deadline:
            time.sleep(0.02)
        assert not any(p.follow for p in view._panels.values())
        time.sleep(0.3)
        before = camera_moves(client)  # a pose sent when the client connected may arrive late
        fly(view, clock, climb(frames))
        time.sleep(0.3)
        assert camera_moves(client) == before
        server_cam = next(iter(view.server.get_clients().values())).camera
        assert np.allclose(server_cam.position, (10.0, -10.0, 8.0))


def test_new_epoch_restarts_the_trail_even_at_the_same_time(
        view: View3D, public_port: int, frames: list[dict[str, float]]) -> None:
    def trail(c: ViserTestClient) -> np.ndarray:
        return np.asarray(c.nodes["/trail"].props["points"]).reshape(-1, 2, 3)

    with connected(public_port) as client:
        for f in frames[:100]:
            view.update(f, epoch=3)
        assert client.wait_for(lambda c: "/trail" in c.nodes
                               and np.ptp(trail(c).reshape(-1, 3), axis=0).max() > 0.05)
        # Paused, then reset: the new flight's state (epoch 4) shows before any frame.
        view.apply_state({"running": False, "epoch": 4})
        assert client.wait_for(lambda c: c.nodes["/trail"].visible is False)
        # Its first frame has the same time as the last one shown: the epoch says it is new.
        restart = dict(frames[99], x_m=5.0, y_m=-1.0, z_m=2.0)
        view.update(restart, epoch=4)
        assert client.wait_for(lambda c: c.nodes["/trail"].visible is True
                               and np.allclose(trail(c), (5.0, -1.0, 2.0), atol=1e-5)), trail(client)
        # A second reset to the very same time and place still starts over.
        for f in frames[100:150]:
            view.update(f, epoch=4)
        assert client.wait_for(lambda c: not np.allclose(trail(c), (5.0, -1.0, 2.0), atol=1e-3))
        view.update(restart, epoch=5)
        assert client.wait_for(lambda c: np.allclose(trail(c), (5.0, -1.0, 2.0), atol=1e-5))
        # The same epoch again, time going backwards: not a new flight (the trail goes on).
        view.update(dict(frames[10], x_m=7.0), epoch=5)
        view.update(dict(frames[5], x_m=7.0), epoch=5)
        time.sleep(0.3)
        assert np.allclose(trail(client)[:-1], (5.0, -1.0, 2.0), atol=1e-5)


def test_software_rendering_clients_get_no_shadows(view: View3D, public_port: int) -> None:
    def lights(c: ViserTestClient) -> list[bool]:
        with c._cond:
            return [m["cast_shadow"] for m in c.raw if m.get("type") == "EnableLightsMessage"]

    with connected(public_port, record=True) as gpu, connected(
            public_port, record=True,
            additional_headers={"Cookie": f"{RENDER_COOKIE}=software"}) as cpu:
        wait_gui(gpu, FOLLOW_LABEL)
        wait_gui(cpu, FOLLOW_LABEL)
        assert cpu.wait_for(lambda c: lights(c) == [False]), lights(cpu)
        assert lights(gpu) == []  # viser's default lights, shadows included
    # Any other value is not forwarded.
    with connected(public_port, record=True,
                   additional_headers={"Cookie": f"{RENDER_COOKIE}=fast"}) as other:
        wait_gui(other, FOLLOW_LABEL)
        time.sleep(0.3)
        assert lights(other) == []


def test_share_button_hidden(view: View3D, public_port: int) -> None:
    with connected(public_port) as client:
        theme = client.wait_for(lambda c: c.theme)
        assert theme["show_share_button"] is False
    assert view.server is not None and view.server.request_share_url() is None


# -- GUI ----------------------------------------------------------------------------------------
def wait_input(client: ViserTestClient, name: str):
    """The input of parameter ``name`` (not a folder of the same title, e.g. "Plant")."""
    label = CONTROL_LABELS[name]
    gui = client.wait_for(lambda c: next((g for g in c.gui.values() if g.label == label
                                          and g.type != "GuiFolderMessage"), None))
    assert gui is not None, f"no input labelled {label!r}"
    return gui


def test_controls_are_derived_from_the_spec() -> None:
    ui = [s for s in SPEC.values() if s.ui]
    assert [c.name for c in CONTROLS] == [s.name for s in ui]
    for s in ui:
        c = CONTROL_BY_NAME[s.name]
        assert s.label in c.label and c.group == s.group and c.hint == (s.help or s.label)
        if s.kind == "choice":
            assert c.kind == "dropdown" and c.options == tuple(s.choices)
        elif s.kind == "boolean":
            assert c.kind == "checkbox"
        else:
            assert c.kind in ("slider", "number")
            # the range in display units, rounded outward to the step: it holds the declared one
            lo, hi = s.lo * s.display_scale, s.hi * s.display_scale
            assert lo - s.step < c.lo <= lo + 1e-9 and hi - 1e-9 <= c.hi < hi + s.step
            for end in (c.lo, c.hi):
                assert math.isclose(end / s.step, round(end / s.step), abs_tol=1e-9)
            assert c.step == s.step
            # a value shows to its step, and an input at either end stays in the declared range
            shown = c.to_display(s.default)
            assert abs(shown - s.default * s.display_scale) <= s.step / 2 + 1e-12
            assert shown == round(shown, step_decimals(s.step))
            assert c.from_display(c.lo) >= s.lo and c.from_display(c.hi) <= s.hi
    # 1 rad shown in degrees to the declared 0.1: 57.3, not 57.2957795
    assert CONTROL_BY_NAME["roll_amp_rad"].to_display(1.0) == 57.3
    assert CONTROL_BY_NAME["roll_amp_rad"].from_display(57.3) == pytest.approx(1.00007, abs=1e-5)
    assert "wind_dir_deg" not in CONTROL_BY_NAME
    assert CONTROL_BY_NAME["wind_dir_rad"].unit == "deg"


def test_panel_shows_lesson_notices_and_health(view: View3D, public_port: int,
                                               frames: list[dict[str, float]]) -> None:
    def markdown(c: ViserTestClient, needle: str):
        return next((g for g in c.gui.values() if needle in str(g.props.get("_markdown", ""))),
                    None)

    with connected(public_port) as client:
        view.apply_state({"running": True, "preset": "heavy-tether",
                          "notices": ["cannot climb above h = 6.3 m at omega_max = 1300 rad/s"]})
        first_line = sim_core.scenarios.WATCH["heavy-tether"].split("\n")[0]
        assert client.wait_for(lambda c: markdown(c, "What to watch")), "no lesson text"
        lesson = client.wait_for(lambda c: markdown(c, "cannot climb above"))
        text = str(lesson.props["_markdown"])
        assert "heavy-tether" in text.replace("\\", "") and first_line.split(":")[0][:20] in (
            text.replace("\\", ""))
        calm = dict.fromkeys(HEALTH_FIELDS, 0.0)
        view.update({**frames[20], **calm, "band_hit_roll": 1.0, "twin_frozen_alt": 1.0})
        health = client.wait_for(lambda c: markdown(c, "safety band"))
        text = str(health.props["_markdown"])
        assert "roll: M held by the safety band" in text and "twin alt: identification" in text
        view.update({**frames[21], **calm})
        assert client.wait_for(lambda c: markdown(c, "safety band") is None)


def test_gui_changes_call_submit(view: View3D, public_port: int, recorder: Recorder) -> None:
    with connected(public_port) as client:
        slider = wait_gui(client, CONTROL_LABELS["tether_density_kg_per_m"])
        assert slider.type == "GuiSliderMessage"
        spec = SPEC["tether_density_kg_per_m"]
        assert (slider.props["min"], slider.props["max"]) == (spec.lo, spec.hi)
        assert slider.props["step"] == spec.step
        assert slider.props["disabled"] is False
        client.set_gui_value(slider.uuid, 0.7)
        assert recorder.wait(lambda r: {"tether_density_kg_per_m": 0.7} in r.params), recorder.params

        # (shown value, submitted SI value): angles are shown in degrees, sent in radians.
        cases = {"turbulence": ("moderate", "moderate"), "adaptive": (False, False),
                 "wind_dir_rad": (45.0, math.radians(45.0)), "plant": ("nonlinear", "nonlinear"),
                 "alt_climb_time_s": (30.0, 30.0), "estimator": ("kalman", "kalman"),
                 "dither_amp_rad": (2.0, math.radians(2.0))}

        def sent(r: Recorder, n: str, v) -> bool:
            return any(n in p and (p[n] == v or (isinstance(v, float) and not isinstance(v, bool)
                                                 and math.isclose(p[n], v, rel_tol=1e-12)))
                       for p in r.params)

        for name, (shown, value) in cases.items():
            gui = wait_input(client, name)
            client.set_gui_value(gui.uuid, shown)
            assert recorder.wait(lambda r, n=name, v=value: sent(r, n, v)), (name,
                                                                              recorder.params)
        assert not any("wind_dir_deg" in p for p in recorder.params)
        pause = wait_gui(client, BUTTON_LABELS["pause"])
        client.set_gui_value(pause.uuid, True)
        assert recorder.wait(lambda r: {"action": "pause"} in r.controls), recorder.controls
        assert all(len(p) == 1 for p in recorder.params)


def test_apply_params_moves_controls_without_submitting(view: View3D, public_port: int,
                                                        recorder: Recorder) -> None:
    view.apply_params({"alt_target_m": 12.5})  # before the client connects: its panel starts so
    with connected(public_port) as client:
        alt = wait_gui(client, CONTROL_LABELS["alt_target_m"])
        assert alt.value == 12.5
        slider = wait_gui(client, CONTROL_LABELS["tether_density_kg_per_m"])
        turbulence = wait_gui(client, CONTROL_LABELS["turbulence"])
        wind_dir = wait_gui(client, CONTROL_LABELS["wind_dir_rad"])
        view.apply_params({"tether_density_kg_per_m": 1.3, "turbulence": "severe",
                           "wind_dir_rad": math.pi / 2, "wind_speed_mps": 25.0,
                           "Kp": 80.0})
        assert client.wait_for(lambda c: c.gui[slider.uuid].value == 1.3
                               and c.gui[turbulence.uuid].value == "severe"
                               and abs(c.gui[wind_dir.uuid].value - 90.0) < 1e-9)
        assert (slider.uuid, {"value": 1.3}) in client.gui_updates
        speed = wait_gui(client, CONTROL_LABELS["wind_speed_mps"])
        assert client.wait_for(lambda c: c.gui[speed.uuid].value == 25.0
                               and c.gui[speed.uuid].props["max"] >= 25.0)
        time.sleep(0.5)
        assert recorder.params == []
        assert recorder.controls == []


def test_viewer_without_token_is_read_only(recorder: Recorder) -> None:
    def has_token(ws) -> bool:
        return ws.cookies.get("tetherlab_token") == "s3cret"

    with running_view(recorder) as view, serving(proxy_app(
            view, can_control=has_token, authorize=same_origin)) as port:
        with connected(port, "/viser") as viewer:
            slider = wait_gui(viewer, CONTROL_LABELS["tether_density_kg_per_m"])
            assert slider.props["disabled"] is True
            assert wait_gui(viewer, BUTTON_LABELS["start"]).props["disabled"] is True
            viewer.set_gui_value(slider.uuid, 0.9)
            viewer.set_gui_value(wait_gui(viewer, BUTTON_LABELS["start"]).uuid, True)
            time.sleep(0.5)
            assert recorder.params == [] and recorder.controls == []
        with connected(port, "/viser",
                       additional_headers={"Cookie": "tetherlab_token=s3cret"}) as controller:
            slider = wait_gui(controller, CONTROL_LABELS["tether_density_kg_per_m"])
            assert slider.props["disabled"] is False
            controller.set_gui_value(slider.uuid, 0.9)
            assert recorder.wait(lambda r: r.params == [{"tether_density_kg_per_m": 0.9}])
        # A browser page from another origin is refused at the handshake.
        with pytest.raises(Exception, match="403"):
            ViserTestClient(f"ws://127.0.0.1:{port}/viser",
                            additional_headers={"Origin": "http://evil.example"})


def test_read_only_lab_refuses_and_reverts(recorder: Recorder) -> None:
    lab = {"open": True}
    with running_view(recorder, can_control=lambda: lab["open"]) as view, \
            serving(proxy_app(view)) as port, connected(port) as client:
        slider = wait_gui(client, CONTROL_LABELS["roll_amp_rad"])
        assert slider.props["disabled"] is False
        lab["open"] = False
        view.apply_state({"running": True})
        assert client.wait_for(lambda c: c.gui[slider.uuid].props["disabled"] is True)
        original = client.gui[slider.uuid].value
        client.set_gui_value(slider.uuid, 17.0)  # a client that ignores "disabled"
        assert client.wait_for(lambda c: (slider.uuid, {"value": original}) in c.gui_updates)
        time.sleep(0.3)
        assert recorder.params == []
        status = client.wait_for(lambda c: next(
            (g for g in c.gui.values() if "running" in str(g.props.get("_markdown", ""))), None))
        assert status is not None
        lab["open"] = True
        view.refresh_access()
        assert client.wait_for(lambda c: c.gui[slider.uuid].props["disabled"] is False)
        client.set_gui_value(slider.uuid, 17.0)  # degrees on the panel, radians submitted
        assert recorder.wait(lambda r: len(r.params) == 1 and math.isclose(
            r.params[0]["roll_amp_rad"], math.radians(17.0), rel_tol=1e-12)), recorder.params


# -- protocol and ports -------------------------------------------------------------------------
def test_version_mismatch_close_is_relayed(public_port: int) -> None:
    client = ViserTestClient(f"ws://127.0.0.1:{public_port}/viser",
                             subprotocols=["viser-v0.0.0"])
    try:
        assert client.subprotocol == "viser-v0.0.0"
        assert client.wait_for(lambda c: c.closed is not None)
        assert client.closed.rcvd is not None and client.closed.rcvd.code == 1002
    finally:
        client.close()


def test_client_message_filter() -> None:
    import msgspec

    def enc(m: dict) -> bytes:
        return msgspec.msgpack.encode(m)

    update = enc({"type": "GuiUpdateMessage", "uuid": "u", "updates": {"value": 1.0}})
    pose = {"wxyz": [1.0, 0.0, 0.0, 0.0], "position": [3.0, 3.0, 3.0], "fov": 1.3, "near": 0.01,
            "far": 1000.0, "image_height": 600, "image_width": 800, "look_at": [0.0, 0.0, 0.0],
            "up_direction": [0.0, 0.0, 1.0]}
    camera = enc({"type": "ViewerCameraMessage", **pose})
    assert client_message_allowed(update, can_control=True)
    assert not client_message_allowed(update, can_control=False)
    assert client_message_allowed(camera, can_control=False)
    assert not client_message_allowed(enc({"type": "ShareUrlRequest"}), can_control=True)
    assert not client_message_allowed(enc({"type": "GuiUpdateMessage", "uuid": "u",
                                           "updates": {"update_cb": []}}), can_control=True)
    assert not client_message_allowed(b"\xc1 not msgpack", can_control=True)
    # A message of the right type with a field of the wrong type or a field missing is dropped.
    assert not client_message_allowed(enc({"type": "ViewerCameraMessage", **pose, "wxyz": "x"}),
                                      can_control=False)
    assert not client_message_allowed(enc({"type": "ViewerCameraMessage"}), can_control=False)


def test_busy_port_moves_to_next(recorder: Recorder) -> None:
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as busy:
        busy.bind(("127.0.0.1", 0))
        busy.listen()
        taken = busy.getsockname()[1]
        with running_view(recorder, port=taken) as view:
            assert view.port != taken and view.port > 0
            r = httpx.get(f"http://127.0.0.1:{view.port}/")
            assert r.status_code == 200 and r.content == INDEX_HTML.read_bytes()


def _markdown(c: ViserTestClient, needle: str) -> Gui | None:
    return next((g for g in c.gui.values() if needle in str(g.props.get("_markdown", ""))), None)


def test_the_panel_is_never_empty_and_starts_minimised(view: View3D, public_port: int) -> None:
    # Before the client is registered (no camera message yet: no controls of its own), the
    # panel already holds the lab's texts, so viser's own default panel never shows.
    client = ViserTestClient(f"ws://127.0.0.1:{public_port}/viser/", record=True)
    try:
        assert client.wait_for(lambda c: _markdown(c, "**Run:**") and _markdown(c, "**Frame:**"))
        assert client.gui_by_label(FOLLOW_LABEL) is None
        collapsed = [m for m in client.raw if m.get("type") == "GuiSetPanelCollapsedMessage"]
        assert collapsed and collapsed[-1]["collapsed"] is True, collapsed
        # its own controls come once it is registered
        client.send_camera()
        assert client.wait_for(lambda c: c.gui_by_label(FOLLOW_LABEL) is not None)
    finally:
        client.close()


def test_numbers_show_to_their_declared_step(view: View3D, public_port: int) -> None:
    view.apply_params({"roll_amp_rad": 1.0, "yaw_setpoint_rad": math.pi / 6})
    with connected(public_port) as client:
        roll = wait_input(client, "roll_amp_rad")
        assert roll.value == 57.3  # 1 rad to the declared 0.1 deg
        yaw = wait_input(client, "yaw_setpoint_rad")
        assert yaw.value == 30.0
        view.apply_params({"roll_amp_rad": 0.5})
        assert client.wait_for(lambda c: c.gui[roll.uuid].value == 28.6)


def test_the_view_shows_and_exposes_the_time_of_the_frame_it_drew(
        view: View3D, public_port: int, frames: list[dict[str, float]]) -> None:
    with connected(public_port) as client:
        wait_gui(client, FOLLOW_LABEL)
        view.apply_state({"running": False, "paused": True})
        # a recorded frame (the timeline's, while paused): drawn at once, with its time
        view.update({**frames[30], "t_s": 12.34})
        assert view.drawn_t_s == 12.34
        assert client.wait_for(lambda c: _markdown(c, "t = 12.34 s"))
        view.update({**frames[10], "t_s": 3.5})
        assert client.wait_for(lambda c: _markdown(c, "t = 3.50 s"))


def test_a_far_quad_is_drawn_larger_for_the_following_camera(
        clocked: tuple[View3D, FakeClock, int], frames: list[dict[str, float]]) -> None:
    view, clock, _ = clocked
    # 300 m from the anchor on the camera's side: the camera backs off beyond the anchor
    far = [dict(f, x_m=-300.0, y_m=300.0, z_m=10.0) for f in frames[:60]]
    with following(clocked) as (client, _follow):
        fly(view, clock, far)
        assert client.wait_for(lambda c: float(c.nodes["/quad/body"].props.get("scale", 1.0))
                               > 4.0), client.nodes["/quad/body"].props
        scale = view.drawn_scale
        # every part grows about the airframe's centre: the rotors move out with it
        assert client.wait_for(lambda c: np.allclose(c.nodes["/quad/rotor_1"].position,
                                                     (scale * 0.75, 0.0, scale * 0.06)))
        assert client.wait_for(lambda c: np.linalg.norm(
            c.camera["position"] - np.array((-300.0, 300.0, 10.0))) > 100.0)
        distance = np.linalg.norm(client.camera["position"] - np.array((-300.0, 300.0, 10.0)))
        share = math.tan(math.asin(scale * QUAD_RADIUS_M / distance)) / math.tan(
            client.camera["fov"] / 2)
        assert share >= 0.05, (share, scale, distance)
