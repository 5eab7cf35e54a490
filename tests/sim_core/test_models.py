"""Plants, mixer and discretisation against closed form and the analytical linearisation."""

from __future__ import annotations

import math

import numpy as np
import pytest
import scipy.signal
from compiled import mix_with_priority, plant_constants, quad_dynamics
from reference_models import carried_mass_kg, integrate

from sim_core import (
    MIX,
    QuadParams,
    double_integrator_zoh,
    hover_speed_radps,
    linear_gains,
)
from sim_core.quadrotor import body_wrench
from sim_core.rotations import (
    R_from_quat_wxyz,
    R_world_body,
    euler_rate_matrix,
    quat_wxyz_from_euler,
)

# The rigid body alone: no rotor drag or blade flapping (tests/sim_core/test_rigid_body.py holds
# those to their closed forms).
Q = QuadParams(rotor_drag_kg_per_rad=0.0, rotor_drag_z_kg_per_rad=0.0,
               flap_coeff_kg_m_per_rad=0.0)


def test_hover_speed_matches_paper_notes():
    assert hover_speed_radps(2.0, Q) == pytest.approx(714.8, abs=0.05)
    assert hover_speed_radps(4.0, Q) == pytest.approx(1010.9, abs=0.05)
    # Eq. 24 at 10 m doubles the mass.
    assert carried_mass_kg(2.0, 0.2, 10.0) == pytest.approx(4.0)


def test_zoh_of_double_integrator_is_eq_22():
    a1, a2, b1, b2 = double_integrator_zoh(1.0, 0.02)
    assert (a1, a2) == pytest.approx((-2.0, 1.0), abs=1e-15)
    assert b1 == pytest.approx(0.0002, rel=1e-12)
    assert b2 == pytest.approx(0.0002, rel=1e-12)
    # Independent route: scipy's ZOH of 1/s^2.
    num, den, _ = scipy.signal.cont2discrete(([1.0], [1.0, 0.0, 0.0]), 0.02, method="zoh")
    num = np.trim_zeros(np.ravel(num), "f")
    assert np.allclose(den, [1.0, -2.0, 1.0])
    assert np.allclose(num, [0.0002, 0.0002], rtol=1e-9)


def test_linear_gains_are_eqs_3_to_6_with_this_mixer():
    m = 2.0
    w = hover_speed_radps(m, Q)
    b, d, L = Q.thrust_coeff_N_s2, Q.torque_coeff_N_m_s2, Q.arm_length_m
    expected = [2 * b * L * w / Q.Ixx_kg_m2, 2 * b * L * w / Q.Iyy_kg_m2,
                2 * d * w / Q.Izz_kg_m2, 2 * b * w / m]
    assert np.allclose(linear_gains(m, Q), expected, rtol=1e-12)
    # Attitude gains grow like sqrt(m), the altitude gain shrinks like 1/sqrt(m).
    ratio = linear_gains(4.0, Q) / linear_gains(2.0, Q)
    assert np.allclose(ratio, [math.sqrt(2)] * 3 + [1 / math.sqrt(2)])


def _hover_state(h: float) -> list[float]:
    return [0.0, 0.0, -h, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0]


@pytest.mark.parametrize("channel", [0, 1, 2, 3])
def test_nonlinear_plant_matches_linear_gains_near_hover(channel):
    """A small channel input on the nonlinear model accelerates as K u, within 2 %."""
    rho, h = 0.2, 5.0
    m = 2.0 + rho * h
    omega0 = hover_speed_radps(m, Q)
    u = np.zeros(4)
    u[channel] = 2.0  # rad/s of rotor-speed deviation: a small perturbation
    omega = omega0 + MIX @ u
    p = plant_constants(Q, rho, (0.0, 0.0), (0.0, 0.0, 0.0))
    T = 0.05
    x = integrate(quad_dynamics, 0.0, _hover_state(h), omega.tolist(), p, T / 50, 50)
    outputs = [x[6], x[7], x[8], -x[2] - h]
    measured = 2.0 * outputs[channel] / T**2
    K = linear_gains(m, Q)[channel] * u[channel]
    assert measured == pytest.approx(K, rel=0.02)
    others = [abs(outputs[c]) for c in range(4) if c != channel]
    assert max(others) < 0.02 * abs(outputs[channel])


def test_hover_is_an_equilibrium_with_the_tether():
    rho, h = 0.2, 10.0
    omega = [hover_speed_radps(2.0 + rho * h, Q)] * 4
    p = plant_constants(Q, rho, (0.0, 0.0), (0.0, 0.0, 0.0))
    xdot = quad_dynamics(0.0, _hover_state(h), omega, p)
    assert np.allclose(xdot, 0.0, atol=1e-12)


def test_free_fall():
    """Rotors off, no tether, no air: the closed-form parabola (RK4 is exact on it)."""
    p = plant_constants(QuadParams(drag_area_m2=0.0), 0.0, (0.0, 0.0), (0.0, 0.0, 0.0))
    x0 = _hover_state(100.0)
    t = 2.0
    x = integrate(quad_dynamics, 0.0, x0, [0.0] * 4, p, 0.01, 200)
    g = Q.g_mps2
    assert x[2] == pytest.approx(-100.0 + 0.5 * g * t * t, rel=1e-12)
    assert x[5] == pytest.approx(g * t, rel=1e-12)
    assert np.allclose(x[6:], 0.0)


def test_falling_with_drag_approaches_terminal_velocity():
    """m g = 1/2 rho_air CdA v^2 at terminal velocity."""
    p = plant_constants(Q, 0.0, (0.0, 0.0), (0.0, 0.0, 0.0))
    x = integrate(quad_dynamics, 0.0, _hover_state(5000.0), [0.0] * 4, p, 0.01, 6000)
    v_term = math.sqrt(Q.mass0_kg * Q.g_mps2 / (0.5 * Q.air_density_kg_per_m3 * Q.drag_area_m2))
    assert x[5] == pytest.approx(v_term, rel=1e-3)


def test_eq8_wrench_and_mixer_signs():
    w = 700.0
    U1, U2, U3, U4 = body_wrench([w, w, w, w], Q)
    assert pytest.approx(4 * Q.thrust_coeff_N_s2 * w * w) == U1
    assert (U2, U3, U4) == (0.0, 0.0, 0.0)
    # Positive roll input raises rotor 4 (left) and lowers rotor 2: positive rolling moment.
    omega = w + MIX @ np.array([10.0, 0.0, 0.0, 0.0])
    assert body_wrench(omega, Q)[1] > 0


def test_priority_mixer_keeps_roll_when_yaw_saturates():
    u = np.array([20.0, 0.0, 5000.0, 0.0])
    omega, applied = mix_with_priority(715.0, u, 0.0, 1300.0)
    assert np.all(omega <= 1300.0) and np.all(omega >= 0.0)
    assert applied[0] == pytest.approx(20.0)
    assert 0.0 < applied[2] < 5000.0
    # What the rotors do is exactly the reported channel inputs.
    assert np.allclose(omega, 715.0 + MIX @ applied)
    # Inside the limits nothing changes.
    u = np.array([1.0, 2.0, 3.0, 4.0])
    omega, applied = mix_with_priority(715.0, u, 0.0, 1300.0)
    assert np.array_equal(applied, u)
    assert np.allclose(omega, 715.0 + MIX @ u, rtol=0, atol=1e-12)


def test_rotation_matrix_and_quaternion_agree_and_stay_orthonormal():
    rng = np.random.default_rng(1)
    for phi, theta, psi in rng.uniform(-1.4, 1.4, size=(50, 3)):
        R = R_world_body(phi, theta, psi)
        assert np.allclose(R @ R.T, np.eye(3), atol=1e-13)
        assert np.linalg.det(R) == pytest.approx(1.0)
        assert np.allclose(R_from_quat_wxyz(quat_wxyz_from_euler(phi, theta, psi)), R)


def test_euler_kinematics_eq2_track_the_rotation_matrix():
    """Integrating eq. 2 and integrating R' = R [w]x give the same attitude."""
    omega = np.array([0.3, -0.2, 0.5])

    def f(_t, x, _u, _p):
        return (euler_rate_matrix(x[0], x[1]) @ omega).tolist()

    def g(_t, r, _u, _p):
        R = np.asarray(r).reshape(3, 3)
        wx = np.array([[0, -omega[2], omega[1]], [omega[2], 0, -omega[0]],
                       [-omega[1], omega[0], 0]])
        return (R @ wx).ravel().tolist()

    e = integrate(f, 0.0, [0.1, 0.2, 0.3], [], None, 0.001, 2000)
    R = integrate(g, 0.0, R_world_body(0.1, 0.2, 0.3).ravel().tolist(), [], None, 0.001, 2000)
    R = np.asarray(R).reshape(3, 3)
    assert np.allclose(R @ R.T, np.eye(3), atol=1e-9)
    assert np.allclose(R_world_body(*e), R, atol=1e-9)


def test_a_moved_collective_is_reported_as_altitude_input_given_up() -> None:
    """Near the motor limit roll is served by lowering the collective: the mixer must say so."""
    from compiled import mix_with_priority

    trim = 1299.8
    u = np.array([1.0, 0.0, 0.0, 0.0])
    omega, applied = mix_with_priority(trim, u, 0.0, 1300.0)
    assert applied is not u  # saturation is reported
    assert omega.max() <= 1300.0
    # What the rotors deliver, relative to the trim, is what the mixer reports as applied.
    w1, w2, w3, w4 = omega
    delivered = [w4 - w2, w1 - w3, (w1 + w3) - (w2 + w4), (w1 + w2 + w3 + w4) - 4 * trim]
    np.testing.assert_allclose(applied, delivered, atol=1e-9)
    assert applied[0] == pytest.approx(1.0) and applied[3] < 0.0
