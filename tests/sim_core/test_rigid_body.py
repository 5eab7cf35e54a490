"""The nonlinear plant against closed forms derived by hand, not against the code's own formulas.

The dynamics are Newton-Euler written out in vectors: translational forces rotated by
R_world_body, Euler rates by eq. 2, and the body-rate derivative I w' = M - w x (I w + h_r) with the
rotors' angular momentum h_r = Ir Omega_r e_z, where each rotor's spin direction is the opposite
of the yaw reaction torque it puts on the body (eq. 8). The linearised gains at hover (eqs. 3-6)
follow from three different inertias.
"""

from __future__ import annotations

import math
from dataclasses import replace

import numpy as np
import pytest
from compiled import plant_constants, quad_dynamics

from sim_core.params import QuadParams
from sim_core.quadrotor import (
    body_wrench,
    hover_speed_radps,
    linear_gains,
)

# A vehicle with three different inertias and a large rotor inertia, so that no term of the
# body-rate equation can stand in for another one.
# The rigid body alone: no rotor drag or blade flapping (tested on their own below).
QUAD = replace(QuadParams(), Ixx_kg_m2=7.1e-3, Iyy_kg_m2=11.3e-3, Izz_kg_m2=19.7e-3,
               Ir_kg_m2=3.3e-4, arm_length_m=0.23, mass0_kg=2.3, rotor_drag_kg_per_rad=0.0,
               rotor_drag_z_kg_per_rad=0.0, flap_coeff_kg_m_per_rad=0.0)
AERO = replace(QUAD, rotor_drag_kg_per_rad=1.3e-4, rotor_drag_z_kg_per_rad=2.1e-4,
               flap_coeff_kg_m_per_rad=3.0e-6)


# -- nonlinear dynamics: a reference written out in vectors ----------------------------------------
def _R(phi: float, theta: float, psi: float) -> np.ndarray:
    """Z-Y-X body-to-world rotation, as the product of its three elementary rotations."""
    return _Rz(psi) @ _Ry(theta) @ _Rx(phi)


def _euler_rates(phi: float, theta: float, rates: np.ndarray) -> np.ndarray:
    """Eq. 2: the body rates (p, q, r) are the sum of the three Euler-angle rates, each about its
    own intermediate axis; solve that linear relation instead of writing the inverse down."""
    e1 = np.array([1.0, 0.0, 0.0])  # phi_dot about body x
    e2 = _Rx(phi).T @ np.array([0.0, 1.0, 0.0])  # theta_dot about the intermediate y
    e3 = _Rx(phi).T @ _Ry(theta).T @ np.array([0.0, 0.0, 1.0])  # psi_dot about world z
    return np.linalg.solve(np.column_stack([e1, e2, e3]), rates)


def _Rx(a: float) -> np.ndarray:
    return np.array([[1, 0, 0], [0, math.cos(a), -math.sin(a)], [0, math.sin(a), math.cos(a)]])


def _Ry(a: float) -> np.ndarray:
    return np.array([[math.cos(a), 0, math.sin(a)], [0, 1, 0], [-math.sin(a), 0, math.cos(a)]])


def _Rz(a: float) -> np.ndarray:
    return np.array([[math.cos(a), -math.sin(a), 0], [math.sin(a), math.cos(a), 0], [0, 0, 1]])


def _yaw_reaction_signs(quad: QuadParams) -> np.ndarray:
    """Sign of the yaw moment (about body +z) each rotor puts on the body, read off the model."""
    p = plant_constants(quad, 0.0, (0.0, 0.0), (0.0, 0.0, 0.0))
    hover = hover_speed_radps(quad.mass0_kg, quad)
    x = [0.0] * 12
    base = quad_dynamics(0.0, x, [hover] * 4, p)[11]
    signs = []
    for i in range(4):
        w = [hover] * 4
        w[i] += 10.0
        signs.append(np.sign(quad_dynamics(0.0, x, w, p)[11] - base))
    return np.array(signs)


def _reference_derivative(x: np.ndarray, w: np.ndarray, quad: QuadParams, rho: float,
                          anchor: tuple[float, float], wind: np.ndarray) -> np.ndarray:
    pos, vel, ang, rates = x[0:3], x[3:6], x[6:9], x[9:12]
    b, d, L = quad.thrust_coeff_N_s2, quad.torque_coeff_N_m_s2, quad.arm_length_m
    s = w * w
    thrust = b * s.sum()
    moments = np.array([L * b * (s[3] - s[1]), L * b * (s[0] - s[2]),
                        d * (s[0] + s[2] - s[1] - s[3])])  # eq. 8
    # Tether: straight from the anchor, its whole weight rho g l pulling toward the anchor.
    rel = pos - np.array([anchor[0], anchor[1], 0.0])
    length = float(np.linalg.norm(rel))
    mass = quad.mass0_kg + rho * length
    f_tether = -rho * quad.g_mps2 * rel
    v_air = wind - vel
    f_drag = 0.5 * quad.air_density_kg_per_m3 * quad.drag_area_m2 * np.linalg.norm(v_air) * v_air
    f_thrust = _R(*ang) @ np.array([0.0, 0.0, -thrust])
    f_gravity = np.array([0.0, 0.0, quad.mass0_kg * quad.g_mps2])
    acc = (f_thrust + f_tether + f_drag + f_gravity) / mass
    # Newton-Euler with spinning rotors: each spins opposite to the yaw torque it exerts.
    inertia = np.diag([quad.Ixx_kg_m2, quad.Iyy_kg_m2, quad.Izz_kg_m2])
    spin = -_yaw_reaction_signs(quad)
    h_rotors = np.array([0.0, 0.0, quad.Ir_kg_m2 * float(spin @ w)])
    rate_dot = np.linalg.solve(inertia, moments - np.cross(rates, inertia @ rates + h_rotors))
    return np.concatenate([vel, acc, _euler_rates(ang[0], ang[1], rates), rate_dot])


def _random_state(rng: np.random.Generator) -> np.ndarray:
    pos = rng.uniform([-3, -3, -12], [3, 3, -1])
    vel = rng.normal(size=3) * 2.0
    ang = rng.uniform(-0.6, 0.6, size=3) * [1, 1, 3]
    rates = rng.normal(size=3) * 3.0
    return np.concatenate([pos, vel, ang, rates])


def test_rotor_spin_directions_follow_eq_8() -> None:
    # Rotors 1 and 3 turn one way, 2 and 4 the other (eq. 8's d (O1^2 + O3^2 - O2^2 - O4^2)).
    signs = _yaw_reaction_signs(QUAD)
    assert signs.tolist() == [1.0, -1.0, 1.0, -1.0]


@pytest.mark.parametrize("seed", range(6))
def test_quad_dynamics_is_newton_euler(seed: int) -> None:
    rng = np.random.default_rng(seed)
    x = _random_state(rng)
    w = hover_speed_radps(QUAD.mass0_kg, QUAD) + rng.uniform(-250, 250, size=4)
    rho = 0.35 if seed % 2 else 0.0
    anchor = (float(rng.normal()), float(rng.normal()))
    wind = rng.normal(size=3) * 4.0
    p = plant_constants(QUAD, rho, anchor, wind)
    got = np.array(quad_dynamics(0.0, x.tolist(), w.tolist(), p))
    want = _reference_derivative(x, w, QUAD, rho, anchor, wind)
    np.testing.assert_allclose(got, want, rtol=1e-10, atol=1e-10)


def test_gyroscopic_term_alone() -> None:
    """Equal inertias (no w x I w), balanced pairs (no roll or pitch moment): only the rotors'
    gyroscopic torque -w x h_r is left in roll and pitch. With more speed on rotors 2 and 4, a roll
    rate gives a pitch acceleration of +p Ir Omega_r / Iyy and a pitch rate a roll acceleration of
    -q Ir Omega_r / Ixx."""
    quad = replace(QUAD, Ixx_kg_m2=0.01, Iyy_kg_m2=0.01, Izz_kg_m2=0.01)
    p = plant_constants(quad, 0.0, (0.0, 0.0), (0.0, 0.0, 0.0))
    w13, w24 = 800.0, 900.0
    omega_r = 2 * w24 - 2 * w13  # rotors 2 and 4 spin along +z body (down), 1 and 3 up
    rates = (0.7, -1.3, 0.4)
    x = [0.0] * 9 + list(rates)
    xdot = quad_dynamics(0.0, x, [w13, w24, w13, w24], p)
    ir = quad.Ir_kg_m2
    assert xdot[9] == pytest.approx(-rates[1] * ir * omega_r / 0.01, rel=1e-12)
    assert xdot[10] == pytest.approx(rates[0] * ir * omega_r / 0.01, rel=1e-12)
    # Yaw: only the rotor drag torque (the gyroscopic torque has no z component).
    yaw = quad.torque_coeff_N_m_s2 * 2 * (w13**2 - w24**2) / 0.01
    assert xdot[11] == pytest.approx(yaw, rel=1e-12)


def test_body_wrench_is_eq_8() -> None:
    w = [900.0, 950.0, 1010.0, 870.0]
    s = [v * v for v in w]
    b, d, L = QUAD.thrust_coeff_N_s2, QUAD.torque_coeff_N_m_s2, QUAD.arm_length_m
    got = body_wrench(w, QUAD)
    assert got == pytest.approx((b * sum(s), L * b * (s[3] - s[1]), L * b * (s[0] - s[2]),
                                 d * (s[0] + s[2] - s[1] - s[3])), rel=1e-14)


def test_hover_is_an_equilibrium_and_the_tether_pulls_toward_the_anchor() -> None:
    hover = hover_speed_radps(QUAD.mass0_kg, QUAD)
    assert 4 * QUAD.thrust_coeff_N_s2 * hover**2 == pytest.approx(QUAD.mass0_kg * QUAD.g_mps2)
    p = plant_constants(QUAD, 0.0, (0.0, 0.0), (0.0, 0.0, 0.0))
    x = [0.0, 0.0, -5.0] + [0.0] * 9
    np.testing.assert_allclose(quad_dynamics(0.0, x, [hover] * 4, p), np.zeros(12), atol=1e-12)
    # With a tether straight above the anchor the quad sinks at rho g l / m.
    rho = 0.2
    p = plant_constants(QUAD, rho, (0.0, 0.0), (0.0, 0.0, 0.0))
    xdot = quad_dynamics(0.0, x, [hover] * 4, p)
    assert xdot[5] == pytest.approx(rho * QUAD.g_mps2 * 5.0 / (QUAD.mass0_kg + rho * 5.0))
    # A short tether pulls the same way (no threshold other than being on the anchor).
    for h in (0.5, 1e-3):
        xdot = quad_dynamics(0.0, [0.0, 0.0, -h] + [0.0] * 9, [hover] * 4, p)
        assert xdot[5] == pytest.approx(rho * QUAD.g_mps2 * h / (QUAD.mass0_kg + rho * h))
    # On the anchor (length 0) there is no tether force at all.
    x0 = [0.0] * 12
    np.testing.assert_allclose(quad_dynamics(0.0, x0, [hover] * 4, p), np.zeros(12), atol=1e-12)


def test_linear_gains_are_eqs_3_to_6_with_three_inertias() -> None:
    quad = replace(QuadParams(), Ixx_kg_m2=7e-3, Iyy_kg_m2=1.1e-2, Izz_kg_m2=2e-2)
    m = 3.1
    w = hover_speed_radps(m, quad)
    b, d, L = quad.thrust_coeff_N_s2, quad.torque_coeff_N_m_s2, quad.arm_length_m
    want = [2 * b * L * w / quad.Ixx_kg_m2, 2 * b * L * w / quad.Iyy_kg_m2,
            2 * d * w / quad.Izz_kg_m2, 2 * b * w / m]
    np.testing.assert_allclose(linear_gains(m, quad), want, rtol=1e-12)


# -- rotor aerodynamics (RotorPy's H-force, blade flapping) --------------------------------------
def _level_hover_with(wind_ned: tuple[float, float, float], rates: tuple[float, float, float] = (
        0.0, 0.0, 0.0), quad: QuadParams = AERO) -> tuple[list[float], list[float], float]:
    """The derivative at a level, still hover in ``wind_ned`` with the aero effects and without."""
    w = hover_speed_radps(quad.mass0_kg, quad)
    x = [0.0, 0.0, -5.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, *rates]
    with_aero = quad_dynamics(0.0, x, [w] * 4, plant_constants(quad, 0.0, (0.0, 0.0), wind_ned))
    without = quad_dynamics(0.0, x, [w] * 4, plant_constants(QUAD, 0.0, (0.0, 0.0), wind_ned))
    return with_aero, without, w


def test_the_h_force_drags_the_quad_along_with_the_wind_in_proportion_to_rotor_speed() -> None:
    """Air moving north at U past a level, still quad: every rotor's H-force is k_d Omega U along
    the wind (the quad's airspeed is -U), so the quad accelerates by 4 k_d Omega U / m north; a
    vertical wind works through k_z."""
    U = 6.0
    aero, rigid, w = _level_hover_with((U, 0.0, 0.0))
    assert aero[3] - rigid[3] == pytest.approx(4 * AERO.rotor_drag_kg_per_rad * w * U
                                               / AERO.mass0_kg, rel=1e-12)
    assert aero[4] == pytest.approx(rigid[4], abs=1e-15)
    up, rigid_up, _ = _level_hover_with((0.0, 0.0, -U))  # air moving up (NED -z)
    assert up[5] - rigid_up[5] == pytest.approx(
        -4 * AERO.rotor_drag_z_kg_per_rad * w * U / AERO.mass0_kg, rel=1e-12)


@pytest.mark.parametrize("wind, axis, sign", [((6.0, 0.0, 0.0), 10, -1.0),
                                              ((-6.0, 0.0, 0.0), 10, 1.0),
                                              ((0.0, 6.0, 0.0), 9, 1.0)])
def test_blade_flapping_tilts_the_quad_away_from_the_relative_wind(
        wind: tuple[float, float, float], axis: int, sign: float) -> None:
    """Air from behind (moving north past a north-facing quad) flaps the discs forward: nose down
    (q_dot < 0), k_flap Omega U / Iyy per rotor; air from the front, nose up; air from the left
    (moving east past it) rolls it right. The other rate stays as the rigid body has it."""
    aero, rigid, w = _level_hover_with(wind)
    U = 6.0
    inertia = AERO.Iyy_kg_m2 if axis == 10 else AERO.Ixx_kg_m2
    assert aero[axis] - rigid[axis] == pytest.approx(
        sign * 4 * AERO.flap_coeff_kg_m_per_rad * w * U / inertia, rel=1e-12)
    other = 9 if axis == 10 else 10
    assert aero[other] == pytest.approx(rigid[other], abs=1e-12)


def test_a_yaw_rate_sweeps_the_rotors_through_the_air_and_the_h_force_resists_it() -> None:
    """Spinning at r in still air, rotor i at r_i meets the air at omega x r_i: the H-forces'
    moment about z is -4 k_d Omega L^2 r, a damping of the yaw rate."""
    r = 0.8
    aero, rigid, w = _level_hover_with((0.0, 0.0, 0.0), rates=(0.0, 0.0, r))
    L = AERO.arm_length_m
    assert aero[11] - rigid[11] == pytest.approx(
        -4 * AERO.rotor_drag_kg_per_rad * w * L * L * r / AERO.Izz_kg_m2, rel=1e-12)


def test_without_rotor_aerodynamics_the_wind_does_not_reach_the_attitude() -> None:
    aero, rigid, _ = _level_hover_with((7.0, -3.0, 1.0), quad=QUAD)
    assert aero[9:] == rigid[9:]
    assert rigid[9:] == [0.0, 0.0, 0.0]
