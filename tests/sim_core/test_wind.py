"""Wind model: MIL-F-8785C scales, exactness of the Dryden discretisation, gust, frames, streams."""

from __future__ import annotations

import math
from dataclasses import replace

import numpy as np
import pytest
from reference_models import Wind, gust_1cos
from scipy.linalg import solve_discrete_lyapunov
from scipy.signal import lfilter, ss2tf

from sim_core.params import WindParams
from sim_core.wind import (
    dryden_discrete,
    dryden_scales,
)

FT = 0.3048
KT = 0.514444  # m/s per knot, written out independently of the module's 1852/3600


# --------------------------------------------------------------------------------------------------
# MIL-F-8785C scales
# --------------------------------------------------------------------------------------------------


def test_dryden_scales_moderate_50ft_hand_computed() -> None:
    s_u, s_v, s_w, L_u, L_v, L_w = dryden_scales(50 * FT, "moderate")
    # h = 50 ft: 0.177 + 0.000823 * 50 = 0.21815; W20 = 30 kt = 15.433 m/s.
    assert s_w == pytest.approx(0.1 * 15.433, rel=1e-4)
    assert s_u == pytest.approx(1.5433 / 0.21815**0.4, rel=1e-4)
    assert s_u == pytest.approx(2.8377, rel=1e-4)
    assert s_v == s_u
    assert L_w == pytest.approx(15.24, rel=1e-12)
    assert L_u == pytest.approx(50 / 0.21815**1.2 * 0.3048, rel=1e-12)
    assert L_u == pytest.approx(94.728, rel=1e-4)
    assert L_v == L_u


def test_dryden_scales_levels_and_clamp() -> None:
    mod = dryden_scales(30.0, "moderate")
    light = dryden_scales(30.0, "light")
    severe = dryden_scales(30.0, "severe")
    none = dryden_scales(30.0, "none")
    np.testing.assert_allclose(light[:3], np.array(mod[:3]) * 0.5, rtol=1e-12)
    np.testing.assert_allclose(severe[:3], np.array(mod[:3]) * 1.5, rtol=1e-12)
    assert none[:3] == (0.0, 0.0, 0.0)
    assert none[3:] == mod[3:]  # scale lengths depend on altitude only
    # Light at the 10 ft floor: sigma_w = 1.5 kt, sigma_u = sigma_w / (0.177 + 0.00823)^0.4.
    lo = dryden_scales(0.0, "light")
    assert lo == dryden_scales(10 * FT, "light")
    assert lo[2] == pytest.approx(1.5 * KT, rel=1e-5)
    assert lo[0] == pytest.approx(1.5 * KT / 0.18523**0.4, rel=1e-5)
    assert lo[5] == pytest.approx(3.048, rel=1e-12)
    # 1000 ft ceiling: 0.177 + 0.823 = 1, so L_u = L_w = h and sigma_u = sigma_w.
    hi = dryden_scales(2000.0, "severe")
    assert hi == dryden_scales(1000 * FT, "severe")
    assert hi[0] == pytest.approx(hi[2], rel=1e-12)
    assert hi[3] == pytest.approx(304.8, rel=1e-12)
    assert hi[5] == pytest.approx(304.8, rel=1e-12)
    with pytest.raises(ValueError, match="turbulence"):
        dryden_scales(10.0, "gale")


# --------------------------------------------------------------------------------------------------
# Exactness of the discretisation
# --------------------------------------------------------------------------------------------------

CASES = [(1.7, 23.06, 10.0), (0.4, 3.048, 30.0), (3.0, 304.8, 1.0)]  # (sigma, L, V)


@pytest.mark.parametrize("dt", [0.001, 0.005, 0.02, 0.1])
@pytest.mark.parametrize("order", [1, 2])
@pytest.mark.parametrize(("sigma", "L", "V"), CASES)
def test_discrete_stationary_variance_is_sigma_squared(
    sigma: float, L: float, V: float, dt: float, order: int
) -> None:
    f = dryden_discrete(sigma, L, V, dt, order)
    np.testing.assert_allclose(f.chol @ f.chol.T, f.qd, rtol=1e-12, atol=1e-300)
    assert np.all(np.linalg.eigvalsh(f.qd) > 0)
    cov = solve_discrete_lyapunov(f.phi, f.qd)
    assert (f.c @ cov @ f.c.T)[0, 0] == pytest.approx(sigma**2, rel=1e-9)
    # The raw MIL gains assume the one-sided spectrum convention: with unit-intensity white noise
    # they give sigma^2 / pi, so the renormalisation must be sqrt(pi) and nothing else.
    assert f.gain_correction == pytest.approx(math.sqrt(math.pi), rel=1e-9)
    # The dimensionless states have a stationary covariance independent of sigma, L, V and dt,
    # which is what lets Wind keep them across coefficient changes.
    expected = np.array([[0.5]]) if order == 1 else np.eye(2) / 4
    np.testing.assert_allclose(cov, expected, atol=1e-9)


@pytest.mark.parametrize("dt", [0.005, 0.02, 0.25])
@pytest.mark.parametrize("order", [1, 2])
def test_discrete_autocovariance_matches_continuous_dryden(dt: float, order: int) -> None:
    """The sampled output has the continuous Dryden autocovariance at every lag (exactness)."""
    sigma, L, V = 1.3, 23.06, 10.0
    f = dryden_discrete(sigma, L, V, dt, order)
    cov = solve_discrete_lyapunov(f.phi, f.qd)
    x = np.arange(0, 400) * dt * V / L
    # Continuous Dryden autocorrelations: u: exp(-x); v, w: exp(-x) (1 - x/2), x = V lag / L.
    expected = sigma**2 * (np.exp(-x) if order == 1 else np.exp(-x) * (1 - x / 2))
    got = []
    m = cov @ f.c.T
    for _ in x:
        got.append((f.c @ m)[0, 0])
        m = f.phi @ m
    np.testing.assert_allclose(got, expected, rtol=1e-8, atol=1e-10 * sigma**2)


def test_dryden_discrete_rejects_bad_arguments() -> None:
    with pytest.raises(ValueError, match="order"):
        dryden_discrete(1.0, 10.0, 5.0, 0.01, 3)
    with pytest.raises(ValueError, match="dt"):
        dryden_discrete(1.0, 10.0, 5.0, 0.0, 1)
    with pytest.raises(ValueError, match="V"):
        dryden_discrete(1.0, 10.0, 0.0, 0.01, 2)
    f = dryden_discrete(0.0, 10.0, 5.0, 0.01, 2)  # "none" is valid and outputs zero
    assert np.all(f.c == 0.0)


def _filters(altitude_m: float, level: str, V: float, dt: float):
    s_u, s_v, s_w, L_u, L_v, L_w = dryden_scales(altitude_m, level)
    return (
        dryden_discrete(s_u, L_u, V, dt, 1),
        dryden_discrete(s_v, L_v, V, dt, 2),
        dryden_discrete(s_w, L_w, V, dt, 2),
    )


def _lfilter_run(f, noise: np.ndarray) -> np.ndarray:
    """y[k] = C x[k], x[k+1] = Phi x[k] + chol n[k], x[0] = 0, via one IIR filter per input."""
    n_inputs = noise.shape[1]
    y = np.zeros(noise.shape[0])
    for j in range(n_inputs):
        num, den = ss2tf(f.phi, f.chol, f.c, np.zeros((1, n_inputs)), input=j)
        y += lfilter(num[0], den, noise[:, j])
    return y


@pytest.mark.parametrize("dt", [0.02, 0.005])
def test_sample_std_equals_sigma_at_any_dt(dt: float) -> None:
    altitude, V, T = 3.0, 10.0, 10_000.0  # tau_u = 2.3 s, tau_w = 0.3 s
    n = int(T / dt)
    noise = np.random.default_rng(12345).standard_normal((n, 5))  # the layout Wind.step draws
    fu, fv, fw = _filters(altitude, "moderate", V, dt)
    burn = int(50.0 / dt)
    sigmas = dryden_scales(altitude, "moderate")[:3]
    for f, cols, sigma in ((fu, [0], sigmas[0]), (fv, [1, 2], sigmas[1]), (fw, [3, 4], sigmas[2])):
        y = _lfilter_run(f, noise[:, cols])[burn:]
        assert abs(np.std(y) / sigma - 1.0) < 0.05


def _recursion(f, noise: np.ndarray) -> list[float]:
    """The state recursion written out element by element in plain floats."""
    p, ch, c = f.phi.tolist(), f.chol.tolist(), f.c.tolist()[0]
    out = []
    if len(c) == 1:
        x = 0.0
        for (n0,) in noise.tolist():
            out.append(c[0] * x)
            x = p[0][0] * x + ch[0][0] * n0
        return out
    x0 = x1 = 0.0
    for n0, n1 in noise.tolist():
        out.append(c[0] * x0 + c[1] * x1)
        x0, x1 = (p[0][0] * x0 + p[0][1] * x1 + ch[0][0] * n0,
                  p[1][0] * x0 + p[1][1] * x1 + (ch[1][0] * n0 + ch[1][1] * n1))
    return out


def test_step_reproduces_pure_recursion_bit_for_bit() -> None:
    dt, V, altitude, n = 0.02, 10.0, 20.0, 3000
    wind = Wind(WindParams(speed_mps=V, turbulence="moderate"), dt, np.random.default_rng(7))
    turb = np.array([wind.step(k * dt, altitude) - (V, 0.0, 0.0) for k in range(n)])
    noise = np.random.default_rng(7).standard_normal((n, 5))
    fu, fv, fw = _filters(altitude, "moderate", V, dt)
    ref_u = _recursion(fu, noise[:, [0]])
    ref_v = _recursion(fv, noise[:, 1:3])
    ref_w = _recursion(fw, noise[:, 3:5])
    # Heading 0 makes the frame rotation exact (cos = 1, sin = 0).
    wind2 = Wind(WindParams(speed_mps=V, turbulence="moderate"), dt, np.random.default_rng(7))
    parts = []
    for k in range(n):
        wind2.step(k * dt, altitude)
        parts.append(wind2.last_turbulence_mps.copy())
    parts = np.array(parts)
    # The step uses the closed-form coefficients, which equal dryden_discrete's to rounding
    # (test_closed_form_coefficients_equal_the_expm_construction).
    np.testing.assert_allclose(parts[:, 0], ref_u, rtol=1e-9, atol=1e-15)
    np.testing.assert_allclose(parts[:, 1], ref_v, rtol=1e-9, atol=1e-15)
    np.testing.assert_allclose(parts[:, 2], ref_w, rtol=1e-9, atol=1e-15)
    np.testing.assert_allclose(turb, parts, atol=1e-12)
    # And the vectorised filter used for the statistics is the same process.
    np.testing.assert_allclose(_lfilter_run(fv, noise[:, 1:3]), ref_v, rtol=0, atol=1e-9)
    np.testing.assert_allclose(_lfilter_run(fu, noise[:, [0]]), ref_u, rtol=0, atol=1e-9)


# --------------------------------------------------------------------------------------------------
# Gust, mean wind, frames
# --------------------------------------------------------------------------------------------------


def test_gust_1cos_closed_form() -> None:
    A, t0, length = 4.0, 10.0, 2.0
    assert gust_1cos(9.999, A, t0, length) == 0.0
    assert gust_1cos(10.0, A, t0, length) == 0.0
    assert gust_1cos(10.5, A, t0, length) == pytest.approx(2.0, rel=1e-12)  # A/2 (1 - cos(pi/2))
    assert gust_1cos(11.0, A, t0, length) == pytest.approx(4.0, rel=1e-15)
    assert gust_1cos(11.5, A, t0, length) == pytest.approx(2.0, rel=1e-12)
    assert gust_1cos(12.0, A, t0, length) == pytest.approx(0.0, abs=1e-14)
    assert gust_1cos(12.001, A, t0, length) == 0.0
    assert gust_1cos(10.25, A, t0, length) == pytest.approx(2.0 * (1 - math.sqrt(0.5)), rel=1e-12)
    assert gust_1cos(11.0, A, t0, 0.0) == 0.0


def test_gust_blows_along_heading_even_in_calm_air() -> None:
    heading = math.pi / 3
    p = WindParams(speed_mps=0.0, dir_rad=heading, gust_amplitude_mps=4.0, gust_start_s=1.0,
                   gust_length_s=2.0)
    wind = Wind(p, 0.01, np.random.default_rng(0))
    w = wind.step(2.0, 5.0)
    expected = 4.0 * np.array([math.cos(heading), math.sin(heading), 0.0])
    np.testing.assert_allclose(w, expected, atol=1e-12)
    np.testing.assert_allclose(wind.last_gust_mps, expected, atol=1e-12)
    assert np.all(wind.last_turbulence_mps == 0.0)
    assert np.all(wind.step(3.5, 5.0) == 0.0)


def test_mean_wind_direction() -> None:
    wind = Wind(WindParams(speed_mps=5.0, dir_rad=math.pi / 2), 0.02, np.random.default_rng(0))
    np.testing.assert_allclose(wind.step(0.0, 10.0), [0.0, 5.0, 0.0], atol=1e-12)
    wind.set_params(WindParams(speed_mps=3.0, dir_rad=math.pi))
    np.testing.assert_allclose(wind.step(0.02, 10.0), [-3.0, 0.0, 0.0], atol=1e-12)
    wind.params = WindParams(speed_mps=2.0, dir_rad=0.0)
    np.testing.assert_allclose(wind.step(0.04, 10.0), [2.0, 0.0, 0.0], atol=1e-12)


def test_turbulence_axes_follow_mean_wind() -> None:
    """u along the heading, v 90 degrees to its left, w up."""
    base = WindParams(speed_mps=8.0, dir_rad=0.0, turbulence="severe")
    a = Wind(base, 0.02, np.random.default_rng(3))
    b = Wind(replace(base, dir_rad=math.pi / 2), 0.02, np.random.default_rng(3))
    for k in range(500):
        a.step(k * 0.02, 15.0)
        b.step(k * 0.02, 15.0)
        u, v, w = a.last_turbulence_mps
        np.testing.assert_allclose(b.last_turbulence_mps, [-v, u, w], atol=1e-12)
    assert np.std([a.step(0.0, 15.0)[1] for _ in range(200)]) > 0.1  # v is really non-zero


# --------------------------------------------------------------------------------------------------
# Streams, determinism, parameter changes
# --------------------------------------------------------------------------------------------------


def _run(wind: Wind, n: int, altitude: float = 12.0) -> np.ndarray:
    return np.array([wind.step(k * wind.dt_s, altitude) for k in range(n)])


def test_same_seed_same_sequence_and_reset() -> None:
    p = WindParams(speed_mps=4.0, dir_rad=0.7, turbulence="moderate", gust_amplitude_mps=2.0,
                   gust_start_s=1.0)
    a = _run(Wind(p, 0.02, np.random.default_rng(42)), 400)
    wind = Wind(p, 0.02, np.random.default_rng(42))
    b = _run(wind, 400)
    assert np.array_equal(a, b)
    wind.reset(np.random.default_rng(42))
    assert np.array_equal(_run(wind, 400), a)
    c = _run(Wind(p, 0.02, np.random.default_rng(43)), 400)
    assert not np.array_equal(a, c)


def test_none_level_consumes_the_same_draws() -> None:
    n = 300
    calm = WindParams(speed_mps=4.0, turbulence="none")
    moderate = replace(calm, turbulence="moderate")
    rng_none, rng_mod = np.random.default_rng(5), np.random.default_rng(5)
    w_none, w_mod = Wind(calm, 0.02, rng_none), Wind(moderate, 0.02, rng_mod)
    for k in range(n):
        w_none.step(k * 0.02, 12.0)
        assert np.all(w_none.last_turbulence_mps == 0.0)
        w_mod.step(k * 0.02, 12.0)
    assert rng_none.bit_generator.state == rng_mod.bit_generator.state
    fresh = np.random.default_rng(5)
    fresh.standard_normal(5 * n)
    assert rng_none.bit_generator.state == fresh.bit_generator.state
    # The states evolved all along, so switching on turbulence joins the always-moderate run.
    w_none.set_params(moderate)
    assert np.array_equal(_run(w_none, 200), _run(w_mod, 200))


def test_level_change_keeps_states_and_scales_output() -> None:
    moderate = WindParams(speed_mps=6.0, turbulence="moderate")
    a = Wind(moderate, 0.01, np.random.default_rng(9))
    b = Wind(moderate, 0.01, np.random.default_rng(9))
    _run(a, 500)
    _run(b, 500)
    b.set_params(replace(moderate, turbulence="light"))
    for k in range(300):
        a.step(k * 0.01, 12.0)
        b.step(k * 0.01, 12.0)
        np.testing.assert_allclose(b.last_turbulence_mps, 0.5 * a.last_turbulence_mps,
                                   rtol=1e-12, atol=1e-15)


def test_small_altitude_changes_reuse_coefficients() -> None:
    p = WindParams(speed_mps=5.0, turbulence="moderate")
    steady = Wind(p, 0.02, np.random.default_rng(1))
    wobbly = Wind(p, 0.02, np.random.default_rng(1))
    moved = Wind(p, 0.02, np.random.default_rng(1))
    a = _run(steady, 300, 10.0)
    b = np.array([wobbly.step(k * 0.02, 10.0 + 0.4 * (k % 2)) for k in range(300)])
    c = np.array([moved.step(k * 0.02, 10.0 + 2.0 * (k % 2)) for k in range(300)])
    assert np.array_equal(a, b)
    assert not np.array_equal(a, c)
    # Below the 10 ft floor every altitude is the same model.
    ground = _run(Wind(p, 0.02, np.random.default_rng(1)), 300, 0.0)
    low = _run(Wind(p, 0.02, np.random.default_rng(1)), 300, 3.0)
    assert np.array_equal(ground, low)


def test_rejects_bad_inputs() -> None:
    with pytest.raises(ValueError, match="dt_s"):
        Wind(WindParams(), 0.0, np.random.default_rng(0))
    wind = Wind(WindParams(), 0.02, np.random.default_rng(0))
    with pytest.raises(ValueError, match="turbulence"):
        wind.set_params(WindParams(turbulence="hurricane"))


@pytest.mark.parametrize("level", ["light", "moderate", "severe"])
@pytest.mark.parametrize(("altitude_m", "V", "dt"), [(0.5, 1.0, 0.02), (10.0, 5.0, 0.02),
                                                     (120.0, 20.0, 0.005), (400.0, 0.1, 0.1)])
def test_closed_form_coefficients_equal_the_expm_construction(level: str, altitude_m: float,
                                                              V: float, dt: float) -> None:
    from sim_core.wind import _coefficients, dryden_discrete, dryden_scales

    s_u, s_v, s_w, L_u, L_v, L_w = dryden_scales(altitude_m, level)
    fu = dryden_discrete(s_u, L_u, V, dt, 1)
    expected = [fu.phi[0, 0], fu.chol[0, 0], fu.c[0, 0]]
    for sigma, L in ((s_v, L_v), (s_w, L_w)):
        f = dryden_discrete(sigma, L, V, dt, 2)
        expected += [f.phi[0, 0], f.phi[0, 1], f.phi[1, 0], f.phi[1, 1], f.chol[0, 0],
                     f.chol[1, 0], f.chol[1, 1], f.c[0, 0], f.c[0, 1]]
    np.testing.assert_allclose(_coefficients(level, altitude_m, V, dt), expected, rtol=1e-9,
                               atol=1e-12)


@pytest.mark.parametrize("k", [0, 1, 2])
@pytest.mark.parametrize("x", [1e-9, 1e-3, 0.3, 0.999, 1.001, 2.5, 12.0, 40.0])
def test_the_tail_is_the_regularised_incomplete_gamma(x: float, k: int) -> None:
    # 1 - e^-x (1 + x + ... + x^k / k!) = P(k + 1, x), on both sides of the branch at x = 1.
    from scipy.special import gammainc

    from sim_core.wind import _tail

    assert _tail(x, k) == pytest.approx(float(gammainc(k + 1, x)), rel=1e-12, abs=1e-300)
