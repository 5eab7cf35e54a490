"""The wind model at its edges: the 1-cosine gust with a late start and a short length, the
airspeed the turbulence scales are computed at, a fresh or reset wind, and the Dryden filter's
argument checks and stationary covariance (the discrete Lyapunov equation, with the output
variance sigma^2)."""

from __future__ import annotations

import math

import numpy as np
import pytest
from reference_models import Wind, gust_1cos
from scipy.linalg import solve_discrete_lyapunov

from sim_core.params import WindParams
from sim_core.wind import airspeed_for_turbulence, dryden_discrete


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
