"""Survivors of the mutation run in the models, killed by closed forms and invariants:

* the priority mixer: speeds always within the limits, and the speeds it returns realise exactly
  the roll, pitch and yaw inputs it says it applied, up to one collective speed common to all
  rotors (omega = collective + MIX u_applied); each input is scaled by a factor in [0, 1]; inside
  the limits the speeds are trim + MIX u and ``u`` itself comes back;
* linear gains with three different inertias; the small-tilt acceleration against the rotation;
* references (eqs. 25-28) with phases, offsets and a yaw sinusoid; the tether length; the
  1-cosine gust with a late start and a short length; the turbulence airspeed; a fresh wind;
* the Dryden filter's argument checks and its stationary covariance; a fresh PID-A.
"""

from __future__ import annotations

import math
from dataclasses import replace

import numpy as np
import pytest
from compiled import mix_with_priority
from reference_models import (
    PIDA,
    Wind,
    gust_1cos,
    horizontal_accel_ned,
    reference_values,
    tether_length_m,
)
from scipy.linalg import solve_discrete_lyapunov

from sim_core.params import PIDAGains, QuadParams, References, WindParams
from sim_core.quadrotor import MIX, hover_speed_radps, linear_gains
from sim_core.rotations import R_world_body
from sim_core.wind import airspeed_for_turbulence, dryden_discrete

LO, HI = 0.0, 1300.0


# -- the mixer ----------------------------------------------------------------------------------
def _check_mix(trim: float, u: np.ndarray, lo: float = LO, hi: float = HI) -> np.ndarray:
    omega, applied = mix_with_priority(trim, u, lo, hi)
    assert omega.shape == (4,) and applied.shape == (4,)
    assert np.all(omega >= lo - 1e-9) and np.all(omega <= hi + 1e-9), omega
    # Roll, pitch and yaw as reported; whatever is left is one collective speed on every rotor.
    att = MIX[:, :3] @ applied[:3]
    collective = omega - att
    assert np.ptp(collective) < 1e-9 * max(1.0, hi), (omega, applied)
    # The reported altitude input is the collective the rotors deliver, relative to the trim
    # (a collective moved to make room for roll and pitch is altitude input given up).
    assert applied[3] == pytest.approx(4.0 * (collective[0] - trim), abs=1e-6 * max(1.0, hi))
    with np.errstate(divide="ignore", invalid="ignore"):
        factor = np.where(u != 0, applied / u, 1.0)
    assert np.all(factor[:3] >= -1e-12) and np.all(factor[:3] <= 1 + 1e-12), factor
    free = trim + MIX @ u
    if lo <= free.min() and free.max() <= hi:
        assert applied is u
        np.testing.assert_allclose(omega, free, rtol=1e-12, atol=1e-9)
    return factor


def test_mixer_respects_limits_and_realises_what_it_reports() -> None:
    rng = np.random.default_rng(21)
    for _ in range(400):
        trim = float(rng.choice([715.0, 1010.0, HI - 0.2, LO + 0.3, 1250.0, 60.0]))
        u = rng.normal(size=4) * rng.choice([1.0, 50.0, 400.0, 3000.0])
        _check_mix(trim, u)


@pytest.mark.parametrize("rotor", range(4))
@pytest.mark.parametrize("side", ["low", "high"])
def test_one_rotor_alone_past_a_limit_is_desaturated(rotor: int, side: str) -> None:
    # A command that pushes exactly one rotor past one limit (every other one well inside).
    direction = MIX[rotor] / np.dot(MIX[rotor], MIX[rotor])
    trim = 650.0
    target = (LO - 30.0) if side == "low" else (HI + 30.0)
    u = direction * (target - trim)
    omega_free = trim + MIX @ u
    others = [i for i in range(4) if i != rotor]
    assert np.all((omega_free[others] > LO) & (omega_free[others] < HI))
    omega, _ = mix_with_priority(trim, u, LO, HI)
    assert np.all(omega >= LO - 1e-9) and np.all(omega <= HI + 1e-9)
    _check_mix(trim, u)


def test_small_commands_next_to_a_limit_are_realised_not_clipped() -> None:
    for trim, u in ((HI - 0.2, np.array([1.0, 0.0, 0.0, 0.0])),
                    (HI - 0.2, np.array([0.0, -0.8, 0.0, 0.0])),
                    (LO + 0.1, np.array([0.0, 0.0, 0.0, -0.9])),
                    (HI - 0.05, np.array([0.0, 0.0, 0.3, 0.0]))):
        _check_mix(trim, u)


def test_nothing_to_give_returns_u_itself() -> None:
    u = np.array([10.0, -20.0, 5.0, 30.0])
    omega, applied = mix_with_priority(715.0, u, LO, HI)
    assert applied is u
    # A trim beyond the limit with no command: every rotor at the limit, and the altitude input
    # the rotors cannot deliver is reported (4 x the shortfall on each rotor).
    zero = np.zeros(4)
    omega, applied = mix_with_priority(HI + 10.0, zero, LO, HI)
    assert omega.tolist() == [HI] * 4 and applied.tolist() == [0.0, 0.0, 0.0, -40.0]
    omega, applied = mix_with_priority(LO - 5.0, zero, LO, HI)
    assert omega.tolist() == [LO] * 4 and applied.tolist() == [0.0, 0.0, 0.0, 20.0]


def test_roll_and_pitch_are_served_before_altitude_and_yaw() -> None:
    u = np.array([200.0, 0.0, 3000.0, 3000.0])  # yaw and altitude far beyond what is left
    _omega, applied = mix_with_priority(1000.0, u, LO, HI)
    assert applied[0] == pytest.approx(200.0)
    assert abs(applied[2]) < 3000.0 and abs(applied[3]) < 3000.0
    _check_mix(1000.0, u)


# -- linear gains and small-tilt acceleration -------------------------------------------------
def test_linear_gains_with_three_inertias() -> None:
    quad = replace(QuadParams(), Ixx_kg_m2=7e-3, Iyy_kg_m2=1.1e-2, Izz_kg_m2=2e-2)
    m = 3.1
    w = hover_speed_radps(m, quad)
    b, d, L = quad.thrust_coeff_N_s2, quad.torque_coeff_N_m_s2, quad.arm_length_m
    want = [2 * b * L * w / quad.Ixx_kg_m2, 2 * b * L * w / quad.Iyy_kg_m2,
            2 * d * w / quad.Izz_kg_m2, 2 * b * w / m]
    np.testing.assert_allclose(linear_gains(m, quad), want, rtol=1e-12)


@pytest.mark.parametrize("psi", [0.0, 0.7, -2.2, math.pi])
def test_small_tilt_acceleration_is_the_linearised_thrust_direction(psi: float) -> None:
    g = 9.81
    for phi, theta in ((1e-5, 0.0), (0.0, 1e-5), (-7e-6, 4e-6)):
        exact = R_world_body(phi, theta, psi) @ np.array([0.0, 0.0, -g])
        got = horizontal_accel_ned(phi, theta, psi, g)
        np.testing.assert_allclose(got, exact[:2], rtol=1e-4, atol=1e-12)


# -- references, tether, gust, wind -------------------------------------------------------------
def test_references_with_phases_offsets_and_a_yaw_sinusoid() -> None:
    r = References(roll_amp_rad=0.4, roll_freq_radps=1.3, roll_phase_rad=0.5, roll_offset_rad=0.1,
                   pitch_amp_rad=0.2, pitch_freq_radps=0.7, pitch_phase_rad=-1.1,
                   pitch_offset_rad=-0.05, yaw_amp_rad=0.3, yaw_freq_radps=0.9,
                   yaw_phase_rad=0.25, yaw_setpoint_rad=0.6, alt_target_m=8.0,
                   alt_climb_time_s=20.0)
    for t in (0.0, 3.3, 19.9, 25.0):
        got = reference_values(t, r)
        want = [0.4 * math.sin(1.3 * t + 0.5) + 0.1, 0.2 * math.sin(0.7 * t - 1.1) - 0.05,
                0.6 + 0.3 * math.sin(0.9 * t + 0.25), 8.0 * min(t / 20.0, 1.0)]
        np.testing.assert_allclose(got, want, rtol=1e-14, atol=1e-15)


def test_tether_length() -> None:
    assert tether_length_m(3.0, 4.0, 12.0) == pytest.approx(13.0)
    assert tether_length_m(0.0, 0.0, 0.5) == pytest.approx(0.5)
    assert tether_length_m(3.0, 4.0, -2.0) == pytest.approx(5.0)  # below ground: on the ground
    assert tether_length_m(0.0, 0.0, 3.0) == pytest.approx(3.0)


def test_gust_with_a_late_start_and_a_short_length() -> None:
    A, start, length = 3.0, 7.0, 0.5
    assert gust_1cos(start + length / 2, A, start, length) == pytest.approx(A)
    assert gust_1cos(start + length / 4, A, start, length) == pytest.approx(A / 2)
    assert gust_1cos(start - 1e-9, A, start, length) == 0.0
    assert gust_1cos(start + length + 1e-9, A, start, length) == 0.0
    assert gust_1cos(start, A, start, 0.0) == 0.0  # no length, no gust
    assert gust_1cos(start, A, start, -1.0) == 0.0


def test_turbulence_airspeed_is_the_largest_of_speed_minimum_and_floor() -> None:
    assert airspeed_for_turbulence(WindParams(speed_mps=0.0, min_airspeed_mps=2.5)) == 2.5
    assert airspeed_for_turbulence(WindParams(speed_mps=4.0, min_airspeed_mps=2.5)) == 4.0
    assert airspeed_for_turbulence(WindParams(speed_mps=0.0, min_airspeed_mps=0.0)) == 0.1


def test_a_fresh_or_reset_wind_reports_no_turbulence_and_no_gust() -> None:
    wind = Wind(WindParams(turbulence="severe", gust_amplitude_mps=5.0, gust_start_s=0.0), 0.02,
                np.random.default_rng(0))
    assert wind.last_turbulence_mps.tolist() == [0.0, 0.0, 0.0]
    assert wind.last_gust_mps.tolist() == [0.0, 0.0, 0.0]
    for k in range(30):
        wind.step(k * 0.02, 20.0)
    assert np.any(wind.last_turbulence_mps != 0.0)
    wind.reset(np.random.default_rng(1))
    assert wind.last_turbulence_mps.tolist() == [0.0, 0.0, 0.0]
    assert wind.last_gust_mps.tolist() == [0.0, 0.0, 0.0]


@pytest.mark.parametrize(("args", "name"), [
    ((-1.0, 10.0, 5.0, 0.01, 1), "sigma"), ((math.inf, 10.0, 5.0, 0.01, 1), "sigma"),
    ((math.nan, 10.0, 5.0, 0.01, 2), "sigma"), ((1.0, 0.0, 5.0, 0.01, 1), "L"),
    ((1.0, math.inf, 5.0, 0.01, 1), "L"), ((1.0, 10.0, -1.0, 0.01, 2), "V"),
    ((1.0, 10.0, 5.0, math.nan, 2), "dt"),
])
def test_dryden_discrete_refuses_each_bad_argument_by_name(args: tuple, name: str) -> None:
    with pytest.raises(ValueError) as info:
        dryden_discrete(*args)
    assert str(info.value).startswith(f"{name}:"), str(info.value)


@pytest.mark.parametrize("order", [1, 2])
def test_dryden_stationary_covariance_solves_the_lyapunov_equation(order: int) -> None:
    f = dryden_discrete(1.7, 40.0, 6.0, 0.02, order)
    cov = np.asarray(f.stationary_cov)
    np.testing.assert_allclose(cov, solve_discrete_lyapunov(f.phi, f.qd), rtol=1e-9, atol=1e-12)
    np.testing.assert_allclose(f.phi @ cov @ f.phi.T + f.qd, cov, rtol=1e-9, atol=1e-12)
    assert float((f.c @ cov @ f.c.T)[0, 0]) == pytest.approx(1.7**2, rel=1e-9)


def test_a_fresh_pida_has_zero_derivatives_and_integral() -> None:
    ctrl = PIDA(PIDAGains(), 0.02)
    for arr in (ctrl.edot, ctrl.eddot, ctrl.integral):
        assert arr.tolist() == [0.0] * 4
    ctrl.update(np.ones(4), np.zeros(4, dtype=bool))
    ctrl.reset()
    for arr in (ctrl.edot, ctrl.eddot, ctrl.integral):
        assert arr.tolist() == [0.0] * 4
