"""The flight's identification: every estimator of the family, in both model structures, is fed
the regression of eq. 15 (known-a: y(k) - 2 y(k-1) + y(k-2) = b1 u(k-1) + b2 u(k-2)) and keeps its
state from step to step; identification starts at the third sample; the Kalman member's R follows
the sensor noise; an estimator rebuilt mid-run keeps every finite channel; and M starts from the
nominal gain.

The noise-free linear plant is exactly the ARX model (a double integrator sampled with a ZOH:
a1 = -2, a2 = 1, b1 = b2 = K T^2 / 2), so every member must hold the model's b1 to rounding on
the attitude channels; and after a step in the carried mass the members with finite memory must
follow the new b1."""

from __future__ import annotations

import math

import numpy as np
import pytest

from sim_core import SimConfig, Simulation
from sim_core.layout import FLIGHT_STATE
from sim_core.params import CHANNELS, ESTIMATORS, MODEL_STRUCTURES, apply_changes
from sim_core.rows import THETA0_ARX4, estimator_state, normalisation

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


def _cfg(**changes: object) -> SimConfig:
    return apply_changes(SimConfig(), changes)


def _col(sim: Simulation, frames: np.ndarray, name: str) -> np.ndarray:
    return frames[:, sim.field_names.index(name)]


def test_kalman_r_is_kalman_r_times_the_uniform_noise_variance() -> None:
    sim = Simulation(_cfg(estimator="kalman", kalman_r=3.0, noise_deg=2.0, noise_alt_m=0.05))
    a = np.array([math.radians(2.0)] * 3 + [0.05])
    np.testing.assert_allclose(sim.flight.kalman_R, 3.0 * a**2 / 3.0, rtol=1e-12)


def test_rebuilt_estimator_keeps_finite_channels_and_restarts_only_the_rest() -> None:
    cfg = _cfg(model_structure="arx4")
    b0 = normalisation(cfg)
    theta = np.stack([np.array([1.5, -0.6, 2.0 * b, 0.5 * b]) for b in b0])
    theta[2, 1] = math.nan
    sf, theta_n, P = np.zeros(FLIGHT_STATE.size), np.zeros((4, 4)), np.zeros((4, 4, 4))
    estimator_state(cfg, theta.copy(), sf, theta_n, P)
    scale = np.stack([np.ones(4), np.ones(4), b0, b0], axis=1)
    for c in (0, 1, 3):
        np.testing.assert_allclose(theta_n[c] * scale[c], theta[c], rtol=1e-12)
    np.testing.assert_array_equal(theta_n[2], THETA0_ARX4)
    np.testing.assert_array_equal(P, np.stack([cfg.estimator.p0 * np.eye(4)] * 4))


@pytest.mark.parametrize(("cutoff_radps", "hold"), [(0.0, 2), (10.0, 22), (7.0, 31), (40.0, 7)])
def test_a_saturated_sample_holds_identification_two_steps_and_four_filter_time_constants(
        cutoff_radps: float, hold: int) -> None:
    """hold = 2 + ceil(4 / (w_c T)) steps (T = 0.02 s); without a prefilter (0 rad/s) just 2."""
    sim = Simulation(_cfg(prefilter_radps=cutoff_radps))
    assert sim.flight.hold_steps == hold
    assert np.isfinite(sim.run(5)).all()


def test_identification_starts_at_the_third_sample() -> None:
    # Level references: nothing saturates. (Altitude starts on the ground, which holds it.)
    sim = Simulation(_cfg(noise_deg=1.0, roll_amp_rad=0.0, pitch_amp_rad=0.0,
                          yaw_setpoint_rad=0.0), seed=4)
    frames = sim.run(6)
    for ch in CHANNELS[:3]:
        np.testing.assert_array_equal(_col(sim, frames, f"frozen_{ch}"), [1, 1, 0, 0, 0, 0])


def test_adapting_from_the_start_slews_from_the_nominal_gain() -> None:
    sim = Simulation(_cfg(adapt_after_s=0.0, noise_deg=1.0), seed=2)
    frames = sim.run(4)
    M_nom = sim.flight.M_nominal
    for j, ch in enumerate(CHANNELS):
        M = _col(sim, frames, f"M_{ch}")
        assert np.isfinite(M).all()
        assert abs(M[0] / M_nom[j] - 1.0) < 0.5
