"""The closed loop of :mod:`sim_core.loop_analysis` held to the maths and to the engine:

- the plant is the exact ZOH of 1/s^2 (python-control's own sampling agrees);
- the poles equal np.roots of the characteristic polynomial D_p D_c + g N_p N_c built here by hand
  from eq. 22 and the kernel's controller recurrence, at every g;
- in the continuous limit (small T, fast derivative filter) the slow poles are the design's,
  the roots of controller.closed_loop_polynomial scaled by g;
- the engine itself (the compiled kernel through the live simulation), flown at g = 1 without
  noise, follows the analysed loop's response to the same reference;
- a stable loop's step settles at 1 (integral action); stability flips at the gain margins, which
  python-control's stability_margins confirms; g enters as a pure scaling of the loop.
"""

from __future__ import annotations

import math
from dataclasses import replace

import control as ct
import numpy as np
import pytest

from sim_core import Simulation, scenarios
from sim_core import loop_analysis as la
from sim_core.controller import closed_loop_polynomial, pid_coefficients
from sim_core.params import CHANNELS, PIDAGains, apply_changes

T = 0.02
GAINS = PIDAGains()


def _hand_polynomial(gains: PIDAGains, T_s: float, g: float) -> np.ndarray:
    """D_p D_c + g N_p N_c, from eq. 22 and the kernel's controller lines, with numpy only.

    Filter: s(k) = F s(k-1) + G (e(k-1) + e(k)), so S = adj(zI - F) G (z + 1) / det(zI - F) E;
    ef'' = w^2 (e - ef) - 2 zeta w ef'; I = T z/(z - 1) E; Gc = Kp e + Ki I + Kd ef' + Ka ef''.
    """
    f00, f01, f10, f11, g0, g1, w2, zw2 = pid_coefficients(gains, T_s)
    P = np.polynomial.polynomial  # coefficients lowest power first, reversed at the end
    det = np.array([f00 * f11 - f01 * f10, -(f00 + f11), 1.0])
    zp1, zm1, z = np.array([1.0, 1.0]), np.array([-1.0, 1.0]), np.array([0.0, 1.0])
    n_ef = P.polymul(np.array([f01 * g1 - f11 * g0, g0]), zp1)  # ((z - f11) g0 + f01 g1)(z + 1)
    n_ed = P.polymul(np.array([f10 * g0 - f00 * g1, g1]), zp1)  # (f10 g0 + (z - f00) g1)(z + 1)
    n_c = P.polyadd(P.polyadd(
        (gains.Kp + gains.Ka * w2) * P.polymul(det, zm1),
        gains.Ki * T_s * P.polymul(z, det)),
        P.polymul(P.polysub((gains.Kd - gains.Ka * zw2) * n_ed, gains.Ka * w2 * n_ef), zm1))
    d_c = P.polymul(det, zm1)
    n_p = 0.5 * T_s * T_s * zp1  # eq. 22: T^2/2 (z + 1) / (z - 1)^2
    d_p = P.polymul(zm1, zm1)
    return P.polyadd(P.polymul(d_p, d_c), g * P.polymul(n_p, n_c))[::-1]


def _matched(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """|a_i - b_j| for the nearest b_j of every a_i (each b used once)."""
    b = list(b)
    out = []
    for x in a:
        j = int(np.argmin([abs(x - y) for y in b]))
        out.append(abs(x - b.pop(j)))
    return np.array(out)


def test_the_plant_is_the_exact_zoh_of_the_double_integrator() -> None:
    ours = la.plant(T)
    sampled = ct.sample_system(ct.tf([1.0], [1.0, 0.0, 0.0]), T, method="zoh")
    np.testing.assert_allclose(ours.num[0][0], sampled.num[0][0] / sampled.den[0][0][0],
                               rtol=1e-12)
    np.testing.assert_allclose(ours.den[0][0], sampled.den[0][0] / sampled.den[0][0][0],
                               rtol=1e-12)
    np.testing.assert_allclose(ours.num[0][0], [T * T / 2, T * T / 2], rtol=1e-15)


@pytest.mark.parametrize("g", [0.05, 0.3, 1.0, 2.5, 3.0, 4.0])
def test_poles_are_the_roots_of_the_hand_built_characteristic_polynomial(g: float) -> None:
    poles = la.analyse(GAINS, T, g).poles_z
    roots = np.roots(_hand_polynomial(GAINS, T, g))
    assert len(poles) == len(roots) == 5
    # Eigenvalues and polynomial roots of a well-separated set agree to ~1e-12; 1e-9 leaves room
    # for the double pole pair's conditioning.
    assert _matched(poles, roots).max() < 1e-9


def test_g_enters_as_a_pure_scaling_of_the_loop() -> None:
    w = np.array([0.1, 3.0, 30.0, 120.0])
    base = ct.frequency_response(la.open_loop(GAINS, T, 1.0), w).complex.ravel()
    for g in (0.2, 1.7, 5.0):
        scaled = ct.frequency_response(la.open_loop(GAINS, T, g), w).complex.ravel()
        np.testing.assert_allclose(scaled, g * base, rtol=1e-12)
    # The characteristic polynomial is D + g N: its coefficients are affine in g.
    p0, p1, p2 = (_hand_polynomial(GAINS, T, g) for g in (0.0, 1.0, 2.0))
    np.testing.assert_allclose(p2 - p1, p1 - p0, atol=1e-15)
    for g in (0.5, 2.0):
        monic = np.poly(la.analyse(GAINS, T, g).poles_z).real
        np.testing.assert_allclose(monic, _hand_polynomial(GAINS, T, g), atol=1e-11)


@pytest.mark.parametrize("g", [1.0, 2.0])
def test_continuous_limit_gives_the_designs_poles(g: float) -> None:
    # T = 1e-5 s and a 16000 rad/s derivative filter (w T = 0.16; the design's poles have
    # |s| T ~ 1e-4): the three slow s-plane poles are the roots of (1 + g Ka) s^3 + g Kd s^2 +
    # g Kp s + g Ki within 1 % of their magnitude. The filter's lag moves them by O(|s|/w): 0.1 %
    # at g = 1, 0.4 % at g = 2, where the pair is near a double root (5 times more at 4000 rad/s;
    # much smaller T loses digits in ln z for z within 1e-6 of 1).
    gains = replace(GAINS, deriv_filter_radps=16000.0)
    T_fast = 1e-5
    poles_s = la.analyse(gains, T_fast, g, duration_s=T_fast).poles_s
    design = closed_loop_polynomial(gains)
    scaled = np.array([1.0 + g * gains.Ka, g * gains.Kd, g * gains.Kp, g * gains.Ki])
    if g == 1.0:
        np.testing.assert_allclose(scaled, design)
    expected = np.roots(scaled)
    slow = poles_s[np.argsort(np.abs(poles_s))][:3]
    assert (_matched(expected, slow) < 0.01 * np.abs(expected)).all()
    # The two others are the filter's, far faster than the design.
    assert (np.abs(poles_s[np.argsort(np.abs(poles_s))][3:]) > 10 * np.abs(expected).max()).all()


def test_the_engine_flies_the_analysed_loop() -> None:
    # No noise, no tether, no adaptation: M = 1/K at m0 = the true mass, so g = 1 on every channel.
    # Roll's reference sin(2 t) starts at 0, so the kernel's bumpless start (the filter set on the
    # first error) is the zero state the analysis starts from. Pitch and yaw references that
    # start away from 0 would saturate the motors at once (the mixer clips every channel), so
    # they are held at 0.
    config = apply_changes(scenarios.get("paper"), {
        "noise_deg": 0.0, "noise_alt_m": 0.0, "tether_density_kg_per_m": 0.0, "adaptive": False,
        "pitch_amp_rad": 0.0, "yaw_setpoint_rad": 0.0})
    sim = Simulation(config, seed=0)
    n = 400
    f = dict(zip(sim.field_names, sim.run(n).T, strict=True))
    assert f["roll_ref"][0] == 0.0 and not f["fault"].any()
    response = ct.forced_response(la.closed_loop(config.gains, T, 1.0), np.arange(n) * T,
                                  f["roll_ref"])
    y = np.asarray(response.outputs).ravel()
    # Both run the same recurrences in a different order of operations: 1e-9 rad on a 1 rad swing.
    np.testing.assert_allclose(f["roll"], y, rtol=0, atol=1e-9)
    # And the response is not trivial: it tracks the 1 rad sinusoid with a visible error.
    assert np.abs(f["roll_ref"] - y).max() > 1e-2


@pytest.mark.parametrize("g", [0.5, 1.0, 2.0])
def test_a_stable_loops_step_settles_at_one(g: float) -> None:
    loop = la.closed_loop(GAINS, T, g)
    assert float(np.real(loop.dcgain())) == pytest.approx(1.0, abs=1e-9)
    result = la.analyse(GAINS, T, g, duration_s=60.0)
    assert result.stable
    assert result.step_y[-1] == pytest.approx(1.0, abs=1e-4)
    assert result.step_t_s[0] == 0.0 and result.step_t_s[-1] == pytest.approx(60.0)
    # y(0) = 0: the plant has no direct feedthrough.
    assert result.step_y[0] == 0.0


def test_stability_flips_at_the_gain_margins() -> None:
    g_low, g_high = la.gain_margins(GAINS, T)
    assert 0.0 < g_low < 1.0 < g_high < math.inf
    for g in (g_low, g_high):
        assert la.analyse(GAINS, T, g * (1 + 1e-6) if g == g_low else g * (1 - 1e-6)).stable
        assert not la.analyse(GAINS, T, g * (1 - 1e-6) if g == g_low else g * (1 + 1e-6)).stable
    # python-control's classical gain margin (the loop's gain at its phase crossover) is g_high.
    gm = ct.stability_margins(la.open_loop(GAINS, T))[0]
    assert gm == pytest.approx(g_high, rel=1e-6)
    # The low margin is the continuous loop's g (Kd Kp - Ka Ki) = Ki, moved a little by sampling.
    assert g_low == pytest.approx(GAINS.Ki / (GAINS.Kd * GAINS.Kp - GAINS.Ka * GAINS.Ki), rel=0.1)
    # Beyond the margin the step response grows until it is cut.
    assert np.abs(la.analyse(GAINS, T, 2 * g_high, duration_s=20.0).step_y).max() == la.STEP_CLIP


def test_the_fixed_gain_loses_roll_where_its_ratio_reaches_the_margin() -> None:
    config = scenarios.get("heavy-tether")
    m0 = config.quad.mass0_kg
    g_high = la.gain_margins(config.gains, config.sample_time_s)[1]
    for m in (m0, 7.0, 15.0, 22.0):
        ratio = la.fixed_gain_ratio(config, m)
        # K follows the hover speed ~ sqrt(m) on the angles, K ~ sqrt(m)/m on altitude.
        np.testing.assert_allclose(ratio[:3], math.sqrt(m / m0), rtol=1e-12)
        assert ratio[3] == pytest.approx(math.sqrt(m0 / m), rel=1e-12)
    limit = la.fixed_gain_limit_kg(config, "roll", g_high)
    assert limit == pytest.approx(m0 * g_high**2, rel=1e-8)
    assert la.fixed_gain_limit_kg(config, "alt", g_high) == math.inf


def test_control_view_of_a_live_frame() -> None:
    config = replace(scenarios.get("heavy-tether"), twin=True)  # as the lab flies a preset
    sim = Simulation(config, seed=0)
    sim.run(400)
    frame = sim.step()
    view = la.control_view(frame, config, duration_s=1.0)
    assert view["t_s"] == frame["t_s"] and view["mass_kg"] == frame["mass_kg"]
    assert view["sample_time_s"] == T
    assert set(view["channels"]) == set(CHANNELS)
    designed = la.analyse(config.gains, T, 1.0, duration_s=1.0).as_dict()
    for ch in CHANNELS:
        loops = view["channels"][ch]["loops"]
        assert list(loops) == list(la.LOOPS)
        assert loops["designed"] == designed
        assert loops["adaptive"]["gain_ratio"] == frame[f"M_{ch}"] / frame[f"M_ideal_{ch}"]
        assert loops["fixed"]["gain_ratio"] == pytest.approx(
            frame[f"twin_M_{ch}"] / frame[f"M_ideal_{ch}"], rel=1e-12)
        fixed = la.analyse(config.gains, T, loops["fixed"]["gain_ratio"], 1.0)
        assert loops["fixed"]["stable"] == fixed.stable
        assert loops["fixed"]["poles_z"] == [[p.real, p.imag] for p in fixed.poles_z]
        np.testing.assert_allclose(
            np.array(loops["fixed"]["poles_s"]) @ [1, 1j],
            np.log(np.array(loops["fixed"]["poles_z"]) @ [1, 1j]) / T, rtol=1e-12)
        assert len(loops["adaptive"]["step"]["y"]) == len(loops["adaptive"]["step"]["t_s"]) == 51
    # The mass has grown, so the fixed gain is above the design on roll, below it on altitude.
    assert frame["mass_kg"] > config.quad.mass0_kg
    assert view["channels"]["roll"]["loops"]["fixed"]["gain_ratio"] > 1.0
    assert view["channels"]["alt"]["loops"]["fixed"]["gain_ratio"] < 1.0


def test_a_diverged_frame_has_no_loop_and_bad_input_is_refused() -> None:
    config = scenarios.get("paper")
    frame = {"t_s": 1.0, "mass_kg": math.nan}
    for ch in CHANNELS:
        frame[f"M_{ch}"], frame[f"M_ideal_{ch}"] = 1.0, math.nan
    view = la.control_view(frame, config, duration_s=0.1)
    loop = view["channels"]["roll"]["loops"]["adaptive"]
    assert loop["gain_ratio"] is None and loop["poles_z"] == [] and not loop["stable"]
    assert view["channels"]["roll"]["loops"]["designed"]["stable"]
    with pytest.raises(ValueError, match=r"^gain_ratio: "):
        la.analyse(GAINS, T, -1.0)
    with pytest.raises(ValueError, match=r"^duration_s: "):
        la.analyse(GAINS, T, 1.0, duration_s=0.0)
