"""The 3D view while nobody watches: ``View3D.update`` draws nothing (no viser message) but keeps
the trail, and the first client to connect is shown the newest frame with the trail flown
meanwhile; from then on every frame is drawn."""

from __future__ import annotations

import contextlib
import dataclasses
from collections.abc import Iterator
from typing import Any

import numpy as np
from viser_client import ViserTestClient

import sim_core
from app.view3d import TRAIL_DT_S, View3D


def _position(frame: dict[str, float]) -> tuple[float, float, float]:
    return frame["x_m"], frame["y_m"], frame["z_m"]


@contextlib.contextmanager
def counting_view() -> Iterator[tuple[View3D, list[int]]]:
    """A started view whose ``server.atomic()`` blocks (one per drawn frame) are counted."""
    view = View3D(submit_params=lambda changes: None, submit_control=lambda command: None)
    view.start()
    server = view.server
    assert server is not None
    atomic, drawn = server.atomic, [0]

    def counted() -> Any:
        drawn[0] += 1
        return atomic()

    server.atomic = counted  # type: ignore[method-assign]
    try:
        yield view, drawn
    finally:
        view.stop()


def test_nothing_is_drawn_unwatched_and_the_first_client_sees_the_newest_frame() -> None:
    config = dataclasses.replace(sim_core.scenarios.get("paper"), twin=True)
    sim = sim_core.Simulation(config, seed=0)
    frames = [sim.step() for _ in range(150)]
    with counting_view() as (view, drawn):
        for f in frames[:100]:
            view.update(f, epoch=0)
        assert drawn[0] == 0  # nobody watches: no viser message per frame

        client = ViserTestClient(f"ws://127.0.0.1:{view.port}")
        try:
            client.send_camera()  # viser registers the client on its first camera message

            def shows(frame: dict[str, float]) -> Any:
                return lambda c: "/quad" in c.nodes and c.nodes["/quad"].position is not None \
                    and np.allclose(c.nodes["/quad"].position, _position(frame), atol=1e-6)

            assert client.wait_for(shows(frames[99]))
            with client._cond:
                trail = np.asarray(client.nodes["/trail"].props["points"]).reshape(-1, 2, 3)
                assert client.nodes["/trail"].visible is not False
            # The trail was kept unwatched: filled from the first frame, then one point per
            # TRAIL_DT_S, the newest one of the last frames given.
            assert np.allclose(trail[0, 0], _position(frames[0]), atol=1e-4)
            newest = [_position(f) for f in frames[95:100]]
            assert any(np.allclose(trail[-1, 1], p, atol=1e-4) for p in newest)
            flown = (frames[99]["t_s"] - frames[0]["t_s"]) / TRAIL_DT_S
            moves = int(np.sum(np.any(np.abs(trail[:, 1] - trail[:, 0]) > 1e-6, axis=1)))
            assert flown - 2 <= moves <= flown + 1, (moves, flown)

            before = drawn[0]
            for f in frames[100:150]:
                view.update(f, epoch=0)
            assert drawn[0] - before == 50  # watched: every frame is drawn
            assert client.wait_for(shows(frames[149]))
        finally:
            client.close()
