"""The simulation feeds every estimator of the family, in both model structures, the regression of
eq. 15 (known-a: y(k) - 2 y(k-1) + y(k-2) = b1 u(k-1) + b2 u(k-2)) and keeps each estimator's
state from step to step.

The noise-free linear plant is exactly the ARX model (a double integrator sampled with a ZOH:
a1 = -2, a2 = 1, b1 = b2 = K T^2 / 2), so every member must hold the model's b1 to rounding on
the attitude channels; and after a step in the carried mass the members with finite memory must
follow the new b1."""

from __future__ import annotations

import numpy as np
import pytest

from sim_core import SimConfig, Simulation
from sim_core.params import CHANNELS, ESTIMATORS, MODEL_STRUCTURES, apply_changes

ANGLES = CHANNELS[:3]  # the altitude channel carries gravity and drag offsets: not pure ARX


def _config(kind: str, structure: str) -> SimConfig:
    return apply_changes(SimConfig(), {
        "estimator": kind, "model_structure": structure, "noise_deg": 0.0, "noise_alt_m": 0.0,
        "tether_density_kg_per_m": 0.0, "dither_amp_rad": 0.02, "dither_alt_m": 0.1,
        "alt_climb_time_s": 2.0, "forgetting": 0.98})


def _b1_error(sim: Simulation, frames: np.ndarray) -> np.ndarray:
    """max over the attitude channels of |b1_hat / b1 - 1|, per frame."""
    names = sim.field_names
    est = frames[:, [names.index(f"b1_{ch}") for ch in ANGLES]]
    true = frames[:, [names.index(f"b1_model_{ch}") for ch in ANGLES]]
    return np.max(np.abs(est / true - 1.0), axis=1)


@pytest.mark.parametrize("structure", MODEL_STRUCTURES)
@pytest.mark.parametrize("kind", ESTIMATORS)
def test_the_noise_free_linear_plant_is_identified_exactly(kind: str, structure: str) -> None:
    sim = Simulation(_config(kind, structure), seed=1)
    frames = sim.run(500)
    assert _b1_error(sim, frames).max() < 1e-7  # rounding (Kalman, window: ~2e-9)
    names = sim.field_names
    for ch in ANGLES:  # and the autoregressive part is the double integrator's
        np.testing.assert_allclose(frames[-1, names.index(f"a1_{ch}")], -2.0, atol=1e-7)
        np.testing.assert_allclose(frames[-1, names.index(f"a2_{ch}")], 1.0, atol=1e-7)


@pytest.mark.parametrize("structure", MODEL_STRUCTURES)
@pytest.mark.parametrize("kind", ["forgetting", "efra", "kalman", "window"])
def test_finite_memory_members_follow_a_step_in_the_carried_mass(kind: str,
                                                                structure: str) -> None:
    """A tether of 0.05 kg/m paid out at 10 m adds 0.5 kg: b1 drops by a sixth. Ten seconds later
    (500 samples, twice the window) the estimate has followed most of the way."""
    sim = Simulation(_config(kind, structure), seed=1)
    sim.run(500)
    sim.set_params(tether_density_kg_per_m=0.05)
    err = _b1_error(sim, sim.run(500))
    assert err[5] > 0.05  # the step, seen by the model before the estimator
    assert err[-1] < 0.2 * err[5], (err[5], err[-1])
