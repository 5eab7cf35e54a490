"""The flight's world-frame geometry as the frames report it: z is the altitude, each velocity is
the rate of its own position; ground contact stops the fall (height 0, no downward speed); a
diverged linear plant is reported as a NaN fault, not raised."""

from __future__ import annotations

import math

import numpy as np

from sim_core import SimConfig, Simulation
from sim_core.params import apply_changes
from sim_core.telemetry import FAULT_NAN


def _cfg(**changes: object) -> SimConfig:
    return apply_changes(SimConfig(), changes)


def _col(sim: Simulation, frames: np.ndarray, name: str) -> np.ndarray:
    return frames[:, sim.field_names.index(name)]


def test_a_diverged_linear_plant_is_a_nan_fault() -> None:
    sim = Simulation(_cfg(plant="linear"))
    sim.run(3)
    sim.flight.y = np.full(4, math.nan)
    fault = int(sim.step()["fault"])
    assert fault & FAULT_NAN


def test_nonlinear_geometry_is_height_up_and_velocities_are_their_positions_rates() -> None:
    sim = Simulation(_cfg(plant="nonlinear", wind_speed_mps=5.0), seed=1)
    frames = sim.run(400)[100:]
    T = sim.config.sample_time_s
    np.testing.assert_array_equal(_col(sim, frames, "z_m"), _col(sim, frames, "alt"))
    for p, v in (("x_m", "vx_mps"), ("y_m", "vy_mps"), ("z_m", "vz_mps")):
        pos, vel = _col(sim, frames, p), _col(sim, frames, v)
        rate = np.diff(pos) / T
        mean_v = 0.5 * (vel[1:] + vel[:-1])
        np.testing.assert_allclose(rate, mean_v, atol=0.02 * np.abs(vel).max() + 1e-4)


def test_ground_contact_stops_the_fall() -> None:
    sim = Simulation(_cfg(plant="nonlinear"))
    sim.run(2)
    fl = sim.flight
    fl.x[2], fl.x[5] = 0.0, 3.0  # at the ground, falling at 3 m/s
    sim.step()
    after = sim.step()  # the frame of the state the first step left
    assert after["z_m"] == 0.0
    assert after["vz_mps"] >= 0.0
