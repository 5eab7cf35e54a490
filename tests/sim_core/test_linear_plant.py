"""The linear plant against closed forms: its step is the exact ZOH of a double integrator with
the acceleration held, so the sampled plant is exactly the ARX model of eq. 22; its horizontal
motion follows the small-tilt linearisation of the thrust direction."""

from __future__ import annotations

import math

import numpy as np
import pytest
from reference_models import horizontal_accel_ned, step_channels

from sim_core.layout import FLIGHT_STATE, SF
from sim_core.linear_plant import double_integrator_zoh, linear_step, pinned_stiffness
from sim_core.params import SimConfig
from sim_core.quadrotor import hover_speed_radps, linear_gains
from sim_core.rotations import R_world_body


@pytest.mark.parametrize("T", [0.02, 0.005, 0.3])
def test_step_channels_is_the_zoh_of_a_double_integrator(T: float) -> None:
    rng = np.random.default_rng(11)
    y, v, a = rng.normal(size=(3, 6)) * [[3.0], [2.0], [5.0]]
    y1, v1 = step_channels(y, v, a, T)
    np.testing.assert_allclose(y1, y + T * v + T * T / 2 * a, rtol=1e-13, atol=1e-13)
    np.testing.assert_allclose(v1, v + T * a, rtol=1e-13, atol=1e-13)
    # Scalars work the same way (the linear plant steps its horizontal position with floats).
    ys, vs = step_channels(float(y[0]), float(v[0]), float(a[0]), T)
    assert ys == pytest.approx(y1[0], rel=1e-14) and vs == pytest.approx(v1[0], rel=1e-14)


def test_constant_acceleration_lands_on_the_parabola_after_many_steps() -> None:
    T, n = 0.02, 500
    y, v, a = np.array([1.0, -2.0]), np.array([0.5, 3.0]), np.array([-0.7, 0.25])
    yk, vk = y.copy(), v.copy()
    for _ in range(n):
        yk, vk = step_channels(yk, vk, a, T)
    t = n * T
    np.testing.assert_allclose(yk, y + v * t + a * t * t / 2, rtol=1e-11)
    np.testing.assert_allclose(vk, v + a * t, rtol=1e-11)


def test_stepped_plant_obeys_the_arx_model_of_eq_22() -> None:
    """y(k) = 2 y(k-1) - y(k-2) + b1 u(k-1) + b2 u(k-2) with (a1, a2, b1, b2) of the ZOH helper."""
    T, K = 0.02, 0.37
    a1, a2, b1, b2 = double_integrator_zoh(K, T)
    assert (a1, a2) == pytest.approx((-2.0, 1.0), abs=1e-12)
    assert b1 == pytest.approx(K * T * T / 2, rel=1e-12) and b2 == pytest.approx(b1, rel=1e-12)
    rng = np.random.default_rng(5)
    u = rng.normal(size=200) * 40.0
    y, v = np.zeros(1), np.zeros(1)
    ys = [0.0]
    for uk in u:
        y, v = step_channels(y, v, np.array([K * uk]), T)
        ys.append(float(y[0]))
    ys_arr = np.array(ys)
    pred = -a1 * ys_arr[1:-1] - a2 * ys_arr[:-2] + b1 * u[1:] + b2 * u[:-1]
    np.testing.assert_allclose(ys_arr[2:], pred, rtol=1e-9, atol=1e-12)


@pytest.mark.parametrize("psi", [0.0, 0.7, -2.2, math.pi])
def test_small_tilt_acceleration_is_the_linearised_thrust_direction(psi: float) -> None:
    g = 9.81
    for phi, theta in ((1e-5, 0.0), (0.0, 1e-5), (-7e-6, 4e-6)):
        exact = R_world_body(phi, theta, psi) @ np.array([0.0, 0.0, -g])
        got = horizontal_accel_ned(phi, theta, psi, g)
        np.testing.assert_allclose(got, exact[:2], rtol=1e-4, atol=1e-12)



def _spring_flight(h0: float, v0: float, h_c: float, kappa: float, T: float, n: int,
                   stiffness: float) -> tuple[float, float]:
    """The compiled linear step's altitude after ``n`` steps under the spring
    h'' = -kappa (h - h_c), its acceleration evaluated at every step's start (as the engine
    does) and ``stiffness`` told to the step."""
    sf = np.zeros(FLIGHT_STATE.size)
    sf[SF.y + 3], sf[SF.ydot + 3] = h0, v0
    K = np.array([0.0, 0.0, 0.0, 1.0])
    for _ in range(n):
        a0 = kappa * (h_c - sf[SF.y + 3])
        linear_step(sf, K, np.array([0.0, 0.0, 0.0, a0]), T, 0.0, 0.0, stiffness)
    return float(sf[SF.y + 3]), float(sf[SF.ydot + 3])


def test_a_pinned_collective_bobs_about_its_ceiling_as_a_spring_without_gaining_energy() -> None:
    # With the rotors pinned the weight, growing with h, is a spring: h'' = -kappa (h - h_c).
    # The compiled step solves it exactly, so after an hour of steps the motion is the harmonic
    # solution and its energy stays put.
    T, kappa, h_c, h0, v0 = 0.02, 7.4, 0.92, 0.80, 0.15
    w = math.sqrt(kappa)
    energy0 = 0.5 * v0 * v0 + 0.5 * kappa * (h0 - h_c) ** 2
    for n in (1, round(3600.0 / T)):
        h, v = _spring_flight(h0, v0, h_c, kappa, T, n, kappa)
        t = n * T
        assert h == pytest.approx(h_c + (h0 - h_c) * math.cos(w * t) + v0 / w * math.sin(w * t),
                                  abs=1e-9)
        assert 0.5 * v * v + 0.5 * kappa * (h - h_c) ** 2 == pytest.approx(energy0, rel=1e-9)
    # Holding the acceleration over the step instead gains energy, a factor 1 + (wT)^2/2 a step:
    # more than doubled within a minute.
    h, v = _spring_flight(h0, v0, h_c, kappa, T, round(60.0 / T), 0.0)
    assert 0.5 * v * v + 0.5 * kappa * (h - h_c) ** 2 > 2.0 * energy0

def test_without_a_spring_the_compiled_step_is_the_zoh() -> None:
    rng = np.random.default_rng(3)
    y, v, u = rng.normal(size=(3, 4))
    K = rng.uniform(0.5, 2.0, size=4)
    sf = np.zeros(FLIGHT_STATE.size)
    sf[SF.y:SF.y + 4], sf[SF.ydot:SF.ydot + 4] = y + 5.0, v
    linear_step(sf, K, u, 0.02, 0.0, 0.0, 0.0)
    y1, v1 = step_channels(y + 5.0, v, K * u, 0.02)
    np.testing.assert_allclose(sf[SF.y:SF.y + 4], y1, rtol=1e-15)
    np.testing.assert_allclose(sf[SF.ydot:SF.ydot + 4], v1, rtol=1e-15)


def test_the_pinned_stiffness_is_the_weights_spring_near_the_hover() -> None:
    quad = SimConfig().quad
    rho, m = 5.0, 6.6
    K_alt = linear_gains(m, quad)[3]
    omega_h = hover_speed_radps(m, quad)
    # At the hover (u = 0) it is rho g / m.
    assert pinned_stiffness(rho, K_alt, 0.0, omega_h, m) == pytest.approx(rho * quad.g_mps2 / m,
                                                                           rel=1e-9)
    # Off the hover it is -d(K(m) u)/dh with the rotors held, by central differences.
    total = 4.0 * omega_h + 80.0

    def accel(h_rel: float) -> float:
        mh = m + rho * h_rel
        return float(linear_gains(mh, quad)[3]) * (total - 4.0 * hover_speed_radps(mh, quad))

    numeric = -(accel(1e-5) - accel(-1e-5)) / 2e-5
    assert pinned_stiffness(rho, K_alt, 80.0, omega_h, m) == pytest.approx(numeric, rel=1e-6)
