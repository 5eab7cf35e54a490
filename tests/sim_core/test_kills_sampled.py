"""Flight bookkeeping and the estimators' input handling, held by behaviour:

- the batch estimators read every input (regressors, Q) as doubles, so regressors of another
  real dtype give the same bits as their float64 copy, and Q may be any real scalar numpy reads;
- the Kalman estimator's equation-error variance is kalman_r times the variance of the uniform
  sensor noise, a^2 / 3 for amplitude a;
- an estimator rebuilt from a present estimate keeps every finite channel and restarts only a
  non-finite one at the prior;
- a prefilter of 0 rad/s (off) holds a saturated sample for 2 steps and flies;
- identification starts at the third sample, the first with y(k-1) and y(k-2);
- an adaptive flight that adapts from t = 0 slews M from the nominal gain;
- a diverged linear plant is reported as a NaN fault;
- the nonlinear plant's world-frame geometry: z is the altitude, each velocity is the rate of
  its own position; ground contact stops the fall (height 0, no downward speed).
"""

from __future__ import annotations

import math

import numpy as np

from sim_core import SimConfig, Simulation
from sim_core.estimator import kalman_step, nlms_step, rls_step
from sim_core.layout import FLIGHT_STATE
from sim_core.params import CHANNELS, apply_changes
from sim_core.rows import THETA0_ARX4, estimator_state, normalisation
from sim_core.telemetry import FAULT_NAN


def _cfg(**changes: object) -> SimConfig:
    return apply_changes(SimConfig(), changes)


def _col(sim: Simulation, frames: np.ndarray, name: str) -> np.ndarray:
    return frames[:, sim.field_names.index(name)]


def _regression(c: int = 3, n: int = 4) -> tuple[np.ndarray, ...]:
    rng = np.random.default_rng(7)
    theta = rng.normal(size=(c, n))
    P = np.stack([np.eye(n) * 10.0] * c)
    X = rng.normal(size=(c, n)) * 1e3
    y = rng.normal(size=c)
    return theta, P, X, y, np.ones(c, dtype=bool)


def test_regressors_of_any_real_dtype_are_read_as_doubles() -> None:
    theta, P, X, y, act = _regression()
    X32 = X.astype(np.float32)
    for step in (lambda X_: rls_step(theta, P, X_, y, act, 0.99),
                 lambda X_: nlms_step(theta, P, X_, y, act, 0.5)):
        ref, got = step(X32.astype(float)), step(X32)
        np.testing.assert_array_equal(got.theta, ref.theta)
        np.testing.assert_array_equal(got.P, ref.P)
        np.testing.assert_array_equal(got.residual, ref.residual)


def test_kalman_q_of_any_real_type_is_read_as_a_double() -> None:
    theta, P, X, y, act = _regression()
    ref = kalman_step(theta, P, X, y, act, 0.25, 2.0)
    for Q in (np.longdouble(0.25), np.float32(0.25), np.full(4, 0.25, dtype=np.float32)):
        got = kalman_step(theta, P, X, y, act, Q, 2.0)
        np.testing.assert_array_equal(got.P, ref.P)
        np.testing.assert_array_equal(got.theta, ref.theta)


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


def test_prefilter_off_holds_two_steps_and_flies() -> None:
    sim = Simulation(_cfg(prefilter_radps=0.0))
    assert sim.flight.hold_steps == 2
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
