"""The tether in the 3D view: a polyline through the cable's nodes, each segment coloured by its
tension, nodes on the ground drawn above the ground grid; the straight tether one segment; a
replayed or older frame drawn straight from its own position. And the bridge that hands the view
the live flight's nodes, and only those of the newest frame."""

from __future__ import annotations

import asyncio
import contextlib
import math
from collections.abc import Iterator, Mapping
from typing import Any

import numpy as np
import pytest
from viser_client import ViserTestClient

from app.control import Replay
from app.lab import Lab
from app.view3d import (
    GROUND_LIFT_M,
    NICE_STEPS,
    TENSION_STOPS,
    TENSION_TOP_MIN_N,
    TENSION_UNKNOWN_COLOR,
    TENSION_WINDOW_S,
    TETHER_SEGMENTS_MAX,
    TensionScale,
    View3D,
    attachment_world,
    linear_u8,
    tension_colors,
    tension_scale_N,
)
from app.view_bridge import attach_view
from sim_core.params import SPEC, SimConfig, flat_params

ATTACH_FRD_M = np.array([flat_params(SimConfig())[f"tether_attach_{a}_m"] for a in "xyz"])


# -- a view and a client ------------------------------------------------------------------------
class FakeClock:
    """Wall-clock seconds that move only when told."""

    def __init__(self) -> None:
        self.now_s = 1000.0

    def __call__(self) -> float:
        return self.now_s


@contextlib.contextmanager
def watched_view(clock: FakeClock | None = None) -> Iterator[tuple[View3D, ViserTestClient]]:
    """A started view and a client connected to its internal port (so every frame is drawn)."""
    view = View3D(submit_params=lambda changes: None, submit_control=lambda command: None,
                  clock=clock or FakeClock())
    view.start()
    client = ViserTestClient(f"ws://127.0.0.1:{view.port}")
    try:
        client.send_camera()  # viser registers the client on its first camera message
        assert client.wait_for(lambda c: "/tether" in c.nodes and view._panels)
        yield view, client
    finally:
        client.close()
        view.stop()


def frame_at(end_m: Any, *, t_s: float = 1.0, force_N: float = math.nan, prefix: str = "",
             **extra: float) -> dict[str, float]:
    """A level frame whose quad holds the tether's attachment at ``end_m`` (its centre of gravity
    sits ``ATTACH_FRD_M`` above it: down is -z in the world)."""
    cg = np.asarray(end_m, dtype=float) - ATTACH_FRD_M * (1.0, -1.0, -1.0)
    frame = {"t_s": t_s}
    for p in {"", prefix}:
        frame.update({f"{p}x_m": cg[0], f"{p}y_m": cg[1], f"{p}z_m": cg[2], f"{p}roll": 0.0,
                      f"{p}pitch": 0.0, f"{p}yaw": 0.0, f"{p}tether_force_N": force_N})
    frame.update(extra)
    return frame


def drawn(client: ViserTestClient, name: str = "/tether") -> tuple[np.ndarray, np.ndarray]:
    """The segments (n, 2, 3) and their end colours (n, 2, 3) the client holds for ``name``."""
    with client._cond:
        props = client.nodes[name].props
        return (np.asarray(props["points"], dtype=float).reshape(-1, 2, 3),
                np.asarray(props["colors"], dtype=int).reshape(-1, 2, 3))


def shows(end_m: Any, name: str = "/tether") -> Any:
    """Predicate: the client's ``name`` polyline ends at ``end_m``."""
    return lambda c: name in c.nodes and np.allclose(
        np.asarray(c.nodes[name].props["points"]).reshape(-1, 2, 3)[-1, 1], end_m, atol=1e-5)


def sagging_cable(nodes: int = 10, lying: int = 3) -> tuple[np.ndarray, np.ndarray]:
    """A cable of ``nodes`` segments from the anchor at the origin: ``lying`` segments on the
    ground (z = 0, slack), then a curve up to (12, -2, 8) m; tensions rise toward the quad."""
    s = np.linspace(0.0, 1.0, nodes + 1)
    points = np.column_stack([12.0 * s, -2.0 * s, np.zeros_like(s)])
    rising = s > s[lying]
    points[rising, 2] = 8.0 * ((s[rising] - s[lying]) / (1.0 - s[lying])) ** 2
    tensions = np.concatenate([np.zeros(lying), np.linspace(3.0, 27.0, nodes - lying)])
    return points, tensions


# -- the colour scale ---------------------------------------------------------------------------
def test_colour_rises_with_tension_from_slack_grey_blue_to_red_at_the_top() -> None:
    top = 30.0
    tensions = np.linspace(0.0, 1.2 * top, 97)
    colors = tension_colors(tensions, top).astype(int)
    r, g, b = colors.T
    assert np.all(np.diff(b) <= 0) and b[0] - b[-1] > 100  # blue goes
    assert np.all(np.diff(r) >= 0) and r[-1] - r[0] > 100  # red comes
    taut = tensions >= 0.1 * top
    assert np.all(np.diff(g[taut]) <= 0) and g[taut][0] - g[taut][-1] > 100  # yellow to red
    assert len({tuple(c) for c in colors[tensions <= top]}) >= 30  # a scale, not two colours
    slack, full = colors[0], colors[-1]
    assert slack[2] > slack[0] and abs(int(slack[0]) - int(slack[1])) < 40  # grey-blue
    assert full[0] > 200 and full[1] < 80 and full[2] < 80  # red, and it stays red beyond
    assert tuple(tension_colors([top], top)[0]) == TENSION_STOPS[-1][1]
    assert tuple(tension_colors([math.nan], top)[0]) == TENSION_UNKNOWN_COLOR


@pytest.mark.parametrize("peak_N", [0.0, 1.0, 4.99, 5.0, 5.01, 13.2, 20.0, 24.8, 99.0, 100.0,
                                    101.0, 1234.5])
def test_the_scale_top_is_a_round_number_that_holds_the_peak(peak_N: float) -> None:
    top = tension_scale_N(peak_N)
    held = max(peak_N, TENSION_TOP_MIN_N)
    assert held <= top <= held / 0.6 + 1e-9
    mantissa = top / 10.0 ** math.floor(math.log10(top) + 1e-12)
    assert any(math.isclose(mantissa, k) for k in NICE_STEPS)


def test_vertex_colours_go_to_viser_as_linear_rgb() -> None:
    """Viser reads a line's per-vertex colours as linear: sRGB 188 is half the light of 255."""
    srgb = np.array([[0, 188, 255], [120, 140, 170]], dtype=np.uint8)
    lin = linear_u8(srgb).astype(int)
    assert lin[0].tolist() == [0, 128, 255]
    assert np.all(lin[1] < srgb[1]) and np.all(np.diff(lin[1]) > 0)  # darker, same order


def test_attachment_point_turns_with_the_body() -> None:
    down = (0.0, 0.0, 0.02)  # 2 cm below the centre of gravity, body FRD
    assert np.allclose(attachment_world(1.0, 2.0, 3.0, 0.0, 0.0, 0.0, down), (1.0, 2.0, 2.98))
    # Rolled 90 deg right wing down: body down points to the left, west (+y in the world).
    assert np.allclose(attachment_world(0.0, 0.0, 5.0, math.pi / 2, 0.0, 0.0, down),
                       (0.0, 0.02, 5.0), atol=1e-12)
    # Yawed 90 deg the nose points east (-y): an attachment 0.1 m forward goes there.
    assert np.allclose(attachment_world(0.0, 0.0, 5.0, 0.0, 0.0, math.pi / 2, (0.1, 0.0, 0.0)),
                       (0.0, -0.1, 5.0), atol=1e-12)


# -- the scene ----------------------------------------------------------------------------------
@pytest.mark.parametrize("nodes", [10, int(SPEC["tether_nodes"].hi)])
def test_a_cable_of_n_nodes_draws_n_segments_through_its_nodes_coloured_by_tension(
        nodes: int) -> None:
    points, tensions = sagging_cable(nodes=nodes, lying=3)
    with watched_view() as (view, client):
        view.update(frame_at(points[-1], force_N=27.0), 0, tether=((points, tensions), None))
        assert client.wait_for(shows(points[-1]))
        segments, colors = drawn(client)
        assert len(segments) == TETHER_SEGMENTS_MAX >= nodes
        expected = points.copy()
        expected[1:, 2] = np.maximum(expected[1:, 2], GROUND_LIFT_M)
        assert np.allclose(segments[:nodes, 0], expected[:-1], atol=1e-5)  # the polyline itself
        assert np.allclose(segments[:nodes, 1], expected[1:], atol=1e-5)
        assert np.allclose(segments[nodes:], points[-1], atol=1e-5)  # the rest: on the quad
        # Slack nodes on the ground: drawn above the grid, by no more than 2 cm.
        lying = segments[1:4, 0, 2]
        assert np.all(lying > 0.0) and np.all(lying <= 0.02)
        assert np.allclose(segments[0, 0], (0.0, 0.0, 0.0))  # the anchor stays where it is
        assert np.array_equal(colors[:, 0], colors[:, 1])  # one colour per segment
        slack, taut = colors[:3, 0].astype(int), colors[3:nodes, 0].astype(int)
        assert np.all(slack == slack[0]) and slack[0, 2] > slack[0, 0]  # grey-blue, all alike
        assert np.all(taut[:, 2] < slack[0, 2]) and np.all(taut[:, 0] > slack[0, 0])  # warm
        green = taut[:, 1]  # yellow to red as the tension rises toward the quad
        assert np.all(np.diff(green) <= 0) and green[0] > green[-1] + 50
        assert np.array_equal(colors[:3, 0], linear_u8(tension_colors([0.0] * 3, 30.0)))
        assert view.tension_top_N == 30.0  # the peak 27 N on a round scale


def test_nodes_a_step_ahead_are_pinned_to_the_quad_as_drawn() -> None:
    points, tensions = sagging_cable()
    end = points[-1] + (0.14, -0.05, 0.02)  # the frame's quad, a step behind the simulation
    with watched_view() as (view, client):
        view.update(frame_at(end), 0, tether=((points, tensions), None))
        assert client.wait_for(shows(end))
        segments, _ = drawn(client)
        assert np.allclose(segments[0, 0], points[0])
        assert np.allclose(segments[9, 1], end, atol=1e-5)
        moved = np.linalg.norm(segments[:10, 1] - points[1:], axis=1)
        assert np.all(np.diff(moved) > 0) and moved[-1] == pytest.approx(np.linalg.norm(
            end - points[-1]), abs=1e-5)  # each node by its share of the length


def test_the_straight_tether_is_one_segment_from_anchor_to_quad() -> None:
    end = np.array([3.0, -1.0, 6.0])
    straight = (np.array([(0.0, 0.0, 0.0), end]), np.array([11.8]))
    with watched_view() as (view, client):
        view.update(frame_at(end), 0, tether=(straight, None))
        assert client.wait_for(shows(end))
        segments, colors = drawn(client)
        assert np.allclose(segments[0], [(0.0, 0.0, 0.0), end], atol=1e-5)
        assert np.allclose(segments[1:], end, atol=1e-5)  # collapsed onto the quad
        assert np.array_equal(colors[0, 0], linear_u8(tension_colors([11.8], 15.0))[0])
        assert view.tension_top_N == 15.0


def test_a_frame_without_nodes_is_drawn_straight_from_its_own_position() -> None:
    """A replayed frame, or an older one the timeline shows: anchor to the frame's x, y, z,
    coloured by the frame's tension at the quad."""
    points, tensions = sagging_cable()
    with watched_view() as (view, client):
        view.update(frame_at(points[-1]), 0, tether=((points, tensions), None))
        assert client.wait_for(shows(points[-1]))
        old = {"t_s": 0.5, "x_m": 2.0, "y_m": 1.0, "z_m": 4.0, "roll": 0.1, "pitch": 0.0,
               "yaw": 0.0, "tether_force_N": 8.0}
        view.update(old, 0)
        assert client.wait_for(shows((2.0, 1.0, 4.0)))
        segments, colors = drawn(client)
        assert np.allclose(segments[0], [(0.0, 0.0, 0.0), (2.0, 1.0, 4.0)], atol=1e-5)
        assert np.allclose(segments[1:], (2.0, 1.0, 4.0), atol=1e-5)
        assert np.array_equal(colors[0, 0], linear_u8(tension_colors([8.0], 30.0))[0])


def test_the_twin_tether_has_its_own_nodes_and_hides_without_a_twin() -> None:
    points, tensions = sagging_cable(nodes=6, lying=2)
    twin_end = points[-1] + (0.0, 3.0, 0.0)
    twin_points = points + np.linspace(0.0, 1.0, 7)[:, None] * (0.0, 3.0, 0.0)
    with watched_view() as (view, client):
        frame = {**frame_at(twin_end, prefix="twin_"), **frame_at(points[-1])}
        view.update(frame, 0, tether=((points, tensions), (twin_points, tensions)))
        assert client.wait_for(shows(twin_end, "/twin_tether"))
        segments, _ = drawn(client, "/twin_tether")
        assert np.allclose(segments[:6, 1, :2], twin_points[1:, :2], atol=1e-5)
        assert client.nodes["/twin_tether"].visible is not False
        view.update(frame_at(points[-1], t_s=2.0), 0, tether=((points, tensions), None))
        assert client.wait_for(lambda c: c.nodes["/twin_tether"].visible is False)


def test_a_snap_load_along_the_cable_shows_red_and_leaves_the_scale_at_the_quads() -> None:
    points, tensions = sagging_cable()
    snapped = tensions.copy()
    snapped[0] = 1500.0  # a transient at the anchor, far above what the quad feels
    with watched_view() as (view, client):
        view.update(frame_at(points[-1], force_N=18.0), 0, tether=((points, snapped), None))
        assert client.wait_for(shows(points[-1]))
        _, colors = drawn(client)
        assert view.tension_top_N == 20.0  # the quad's 18 N, rounded up
        assert np.array_equal(colors[0, 0], linear_u8(np.array(TENSION_STOPS[-1][1])))


def test_the_scale_widens_at_once_and_narrows_a_window_after_the_transient() -> None:
    clock = FakeClock()
    scale = TensionScale(clock)
    assert scale.note(math.nan) == TENSION_TOP_MIN_N  # nothing known yet
    assert scale.note(62.0) == 75.0  # the cable's first pull at take-off
    for _ in range(int(TENSION_WINDOW_S)):  # a steady 18 N: the transient still in the window
        clock.now_s += 1.0
        assert scale.note(18.0) == 75.0
    clock.now_s += 1.5
    assert scale.note(18.0) == 20.0  # the transient is out of the window
    for _ in range(3 * int(TENSION_WINDOW_S)):  # hovering just under the top: no flicker
        clock.now_s += 0.5
        assert scale.note(19.5 + 0.5 * math.sin(clock.now_s)) == 20.0
    assert scale.note(25.0) == 30.0
    clock.now_s += TENSION_WINDOW_S + 2.0
    assert scale.note(19.0) == 30.0  # 19 N is within 10 % of a 20 N top: the scale holds
    scale.reset()
    assert scale.top_N == TENSION_TOP_MIN_N


def test_the_legend_names_the_scale_and_a_new_flight_starts_a_new_one() -> None:
    points, tensions = sagging_cable()
    clock = FakeClock()
    with watched_view(clock) as (view, client):
        def legend() -> str:
            with client._cond:
                return next((g.props.get("content", "") for g in client.gui.values()
                             if "Tether tension" in str(g.props.get("content", ""))), "")

        assert client.wait_for(lambda c: "0–5 N" in legend())  # nothing drawn yet
        view.update(frame_at(points[-1]), 0, tether=((points, tensions), None))
        assert client.wait_for(lambda c: "0–30 N" in legend()), legend()
        clock.now_s += 0.5 * TENSION_WINDOW_S
        view.update(frame_at(points[-1], t_s=1.02), 0, tether=((points, tensions / 3), None))
        assert "0–30 N" in legend() and view.tension_top_N == 30.0  # the peak holds a while
        view.update(frame_at(points[-1], t_s=0.0), 1, tether=((points, tensions / 3), None))
        assert client.wait_for(lambda c: "0–10 N" in legend()), legend()  # a new flight


# -- the bridge ---------------------------------------------------------------------------------
class TetherView:
    """Records what :func:`attach_view` hands a view that takes the tether's shape."""

    def __init__(self) -> None:
        self.shown: list[tuple[dict[str, float], Any]] = []

    def update(self, frame: Mapping[str, float], epoch: int | None = None, *,
               tether: Any = None) -> None:
        self.shown.append((dict(frame), tether))

    def apply_params(self, params: Mapping[str, Any]) -> None:
        pass

    def apply_state(self, state: Mapping[str, Any]) -> None:
        pass


class PlainView(TetherView):
    """A view that knows only ``update(frame, epoch)``."""

    def update(self, frame: Mapping[str, float], epoch: int | None = None) -> None:  # type: ignore[override]
        self.shown.append((dict(frame), epoch))


def test_the_newest_live_frame_comes_with_the_cables_nodes_an_older_one_without() -> None:
    async def scenario() -> None:
        lab = Lab(running=False)
        await lab.start()
        view, plain = TetherView(), PlainView()
        subscribers = [attach_view(lab, view), attach_view(lab, plain)]
        try:
            lab.update_params({"plant": "nonlinear", "tether_model": "cable", "tether_nodes": 8,
                               "wind_speed_mps": 8.0})
            for _ in range(5):
                lab.run_control("step")
            frame, (flight, twin) = view.shown[-1]
            assert frame["t_s"] == lab.shown_frame()["t_s"]
            for number, shape in ((0, flight), (1, twin)):
                points, tensions = lab.control.sim.tether_nodes(number)
                assert shape is not None and len(points) == 9 and len(tensions) == 8
                assert np.array_equal(shape[0], points) and np.array_equal(shape[1], tensions)
            assert plain.shown[-1] == (frame, lab.control.epoch)  # the old signature still works
            lab.show_time(view.shown[-3][0]["t_s"])  # the timeline shows an older frame
            assert view.shown[-1][0]["t_s"] < frame["t_s"] and view.shown[-1][1] == (None, None)
            assert lab.tether_geometry(0, frame["t_s"]) is None  # while the timeline is moved
            lab.run_control("step")  # back to the newest
            assert view.shown[-1][1][0] is not None
            assert lab.tether_geometry(0, view.shown[-2][0]["t_s"]) is None  # not the newest
        finally:
            for subscriber in subscribers:
                lab.hub.unsubscribe(subscriber)
            await lab.stop()

    asyncio.run(scenario())


def test_a_replay_is_drawn_straight() -> None:
    names = ("t_s", "x_m", "y_m", "z_m", "tether_force_N")
    rows = np.column_stack([np.arange(4) * 0.02, np.ones(4), np.zeros(4), np.full(4, 3.0),
                            np.full(4, 5.0)])

    async def scenario() -> None:
        lab = Lab(running=False)
        await lab.start()
        view = TetherView()
        subscriber = attach_view(lab, view)
        try:
            lab.start_replay(Replay(names, rows, [], name="r.parquet"))
            lab.run_control("step")
            frame, tether = view.shown[-1]
            assert frame["x_m"] == 1.0 and tether == (None, None)
            assert lab.tether_geometry(0) is None
        finally:
            lab.hub.unsubscribe(subscriber)
            await lab.stop()

    asyncio.run(scenario())


def test_the_live_lab_draws_the_cable_in_the_scene() -> None:
    """End to end: the lab's nonlinear flight with the cable, through the bridge, in viser."""
    async def scenario() -> None:
        lab = Lab(running=False)
        await lab.start()
        with watched_view() as (view, client):
            subscriber = attach_view(lab, view)
            try:
                nodes = 12
                lab.update_params({"plant": "nonlinear", "tether_model": "cable",
                                   "tether_nodes": nodes})
                for _ in range(250):
                    lab.run_control("step")
                points, _ = lab.control.sim.tether_nodes(0)
                frame = lab.shown_frame()
                g = [frame[n] for n in ("x_m", "y_m", "z_m", "roll", "pitch", "yaw")]
                end = attachment_world(*g, ATTACH_FRD_M)
                end[2] = max(end[2], GROUND_LIFT_M)  # a quad still on the ground is lifted too
                assert await asyncio.to_thread(client.wait_for, shows(end))
                segments, _ = drawn(client)
                assert np.allclose(segments[0, 0], points[0])
                assert np.allclose(segments[1:nodes, 0], segments[:nodes - 1, 1])  # a polyline
                # Its nodes are the simulation's, moved at most by the quad's last step.
                step = np.linalg.norm(end - points[-1])
                assert step < 0.5
                drawn_nodes = segments[:nodes, 1]
                lifted = np.maximum(points[1:, 2], GROUND_LIFT_M)
                assert np.all(np.linalg.norm(drawn_nodes[:, :2] - points[1:, :2], axis=1)
                              <= step + 1e-5)
                assert np.all(np.abs(drawn_nodes[:, 2] - lifted) <= step + 1e-5)
                assert np.allclose(segments[nodes:], segments[nodes - 1, 1])
            finally:
                lab.hub.unsubscribe(subscriber)
        await lab.stop()

    asyncio.run(scenario())
