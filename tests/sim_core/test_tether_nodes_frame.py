"""The straight tether as :meth:`Simulation.tether_nodes` gives it: from the anchor to the quad,
in the frames' own world frame (x north, y west, z up), so its far end is the position the next
frame reports; its one segment carries the tether's weight rho g l at that length."""

from __future__ import annotations

from dataclasses import replace

import numpy as np
import pytest

from sim_core import SimConfig, Simulation
from sim_core.params import apply_changes


def _cfg(**changes: object) -> SimConfig:
    return apply_changes(SimConfig(), changes)


@pytest.mark.parametrize("wind_dir_deg", [90.0, -90.0, 30.0])
def test_the_straight_tether_ends_at_the_quads_reported_position(wind_dir_deg: float) -> None:
    # The wind carries the quad off the anchor sideways, so both horizontal axes are tested.
    sim = Simulation(_cfg(plant="nonlinear", wind_speed_mps=6.0, wind_dir_deg=wind_dir_deg),
                     seed=2)
    sim.run(400)
    points, tensions = sim.tether_nodes(0)
    frame = sim.step()  # the frame of the state tether_nodes read
    quad = np.array([frame["x_m"], frame["y_m"], frame["z_m"]])
    assert np.hypot(quad[0], quad[1]) > 0.05  # off the anchor: a sign slip would show
    assert points.shape == (2, 3) and tensions.shape == (1,)
    np.testing.assert_allclose(points[0], [0.0, 0.0, 0.0], atol=1e-12)
    np.testing.assert_allclose(points[-1], quad, rtol=1e-12, atol=1e-12)
    rho, g = sim.config.tether.density_kg_per_m, sim.config.quad.g_mps2
    np.testing.assert_allclose(tensions[0], rho * g * np.linalg.norm(quad), rtol=1e-12)
    np.testing.assert_allclose(frame["tether_length_m"], np.linalg.norm(quad), rtol=1e-9)


def test_the_linear_plants_tether_is_vertical_over_the_anchor() -> None:
    sim = Simulation(_cfg(plant="linear"), seed=1)
    sim.run(600)
    points, tensions = sim.tether_nodes(0)
    frame = sim.step()
    assert frame["alt"] > 0.5
    np.testing.assert_allclose(points, [[0.0, 0.0, 0.0], [0.0, 0.0, frame["alt"]]], atol=1e-12)
    rho, g = sim.config.tether.density_kg_per_m, sim.config.quad.g_mps2
    np.testing.assert_allclose(tensions, [rho * g * frame["alt"]], rtol=1e-12)


@pytest.mark.parametrize("anchor", [(2.0, 3.0), (-1.5, -2.5)])
def test_the_cable_stays_fixed_at_its_anchor_in_the_world_frame(anchor: tuple[float, float]) -> None:
    cfg = _cfg(plant="nonlinear", tether_model="cable")
    cfg = replace(cfg, tether=replace(cfg.tether, anchor_x_m=anchor[0], anchor_y_m=anchor[1]))
    sim = Simulation(cfg, seed=0)
    sim.run(300)
    points, tensions = sim.tether_nodes(0)
    assert points.shape == (cfg.tether.nodes + 1, 3) and tensions.shape == (cfg.tether.nodes,)
    np.testing.assert_allclose(points[0], [anchor[0], anchor[1], 0.0], atol=1e-12)
    frame = sim.step()
    np.testing.assert_allclose(points[-1], [frame["x_m"], frame["y_m"], frame["z_m"]],
                               atol=0.05)  # the attachment, a few cm from the centre of mass
