"""The adaptive gain M and the wind in the engine itself (the compiled kernel, through the live
simulation), held to their definitions rather than to the reference:

- M = (T^2/2) / b_hat, b_hat the mean of the identified b1 and b2 (``gain_source = b_mean``);
- M moves by at most ``M_slew_per_s`` T |M| per step and stays inside [M*/band, M* band] around
  the nominal M*, and the band flag is set exactly when M sits on the band;
- a non-positive or non-finite b_hat keeps the previous M, bit for bit;
- before ``adapt_after_s``, and without adaptation, M is the nominal value;
- and the engine's wind has the Dryden intensities.
"""

from __future__ import annotations

import math

import numpy as np
import pytest

from sim_core import Simulation, scenarios
from sim_core.params import CHANNELS, apply_changes
from sim_core.wind import dryden_scales


def _frames(sim: Simulation, n: int) -> dict[str, np.ndarray]:
    return dict(zip(sim.field_names, sim.run(n).T, strict=True))


def test_M_is_half_T_squared_over_the_mean_b_when_nothing_limits_it() -> None:
    sim = Simulation(apply_changes(scenarios.get("paper"), {
        "M_slew_per_s": 100.0, "M_band": 100.0, "adapt_after_s": 0.0}), seed=2)
    f = _frames(sim, 3000)
    T = sim.config.sample_time_s
    for ch in CHANNELS:
        b_hat = 0.5 * (f[f"b1_{ch}"] + f[f"b2_{ch}"])
        M_nom = sim.flight.M_nominal[CHANNELS.index(ch)]
        free = (b_hat > 0) & np.isfinite(b_hat)
        expected = np.clip(0.5 * T * T / b_hat[free], M_nom / 100.0, M_nom * 100.0)
        # The slew limit (100/s, so 2 T per step) binds only on the first steps.
        np.testing.assert_allclose(f[f"M_{ch}"][free][50:], expected[50:], rtol=1e-12)


# The band spans the M* of the masses from m0 to m0 + rho l_max (widened by M_band): a 5 m
# tether limit puts the top of that range (12 kg) below the 22 kg the climb reaches, so the band
# must bind; 100 m leaves it far out of reach.
@pytest.mark.parametrize("slew, band, l_max, binds", [(0.5, 1.0, 5.0, "both"),
                                                      (5.0, 1.0, 5.0, "band"),
                                                      (0.05, 10.0, 100.0, "slew")])
def test_M_slews_at_most_its_rate_and_stays_in_its_band(slew: float, band: float, l_max: float,
                                                        binds: str) -> None:
    config = apply_changes(scenarios.get("heavy-tether"), {
        "M_slew_per_s": slew, "M_band": band, "tether_length_max_m": l_max})
    sim = Simulation(config, seed=1)
    f = _frames(sim, 4000)
    T = config.sample_time_s
    slewed = banded = 0
    for c, ch in enumerate(CHANNELS):
        M = f[f"M_{ch}"]
        lo, hi = sim.flight.M_limits[0][c], sim.flight.M_limits[1][c]
        step = np.abs(np.diff(M))
        limit = slew * T * np.abs(M[:-1])
        assert (step <= limit * (1 + 1e-12) + 1e-300).all(), ch
        slewed += int((step >= limit * (1 - 1e-9)).sum())
        assert (lo * (1 - 1e-12) <= M).all() and (hi * (1 + 1e-12) >= M).all()
        # Before adaptation starts M is the model value, which a band of 1 leaves on its edge.
        adapting = np.arange(len(M)) * T >= config.estimator.adapt_after_s
        on_band = ((lo * (1 + 1e-12) >= M) | (hi * (1 - 1e-12) <= M)) & adapting
        np.testing.assert_array_equal(f[f"band_hit_{ch}"] == 1.0, on_band, err_msg=ch)
        banded += int(on_band.sum())
    # The limits bind where expected, so each is tested where it acts.
    assert (slewed > 0) == (binds in ("both", "slew"))
    assert (banded > 0) == (binds in ("both", "band"))


@pytest.mark.parametrize("bad_b", [-1.0, 0.0, math.nan, math.inf])
def test_a_bad_b_estimate_keeps_the_previous_M(bad_b: float) -> None:
    config = apply_changes(scenarios.get("paper"), {"adapt_after_s": 0.0})
    sim = Simulation(config, seed=3)
    sim.run(300)
    fl = sim.flight
    # b1 and b2 of roll set to bad_b, P to zero: the update leaves them as they are (gain 0).
    fl.theta_n[0, 2:] = bad_b
    fl.P[0] = 0.0
    M_before = fl.M.copy()
    frame = sim.step()
    assert frame["M_roll"] == M_before[0]  # bit for bit
    assert np.isfinite(frame["M_roll"])
    assert frame["M_pitch"] != M_before[1]  # the other channels adapt on


def test_M_is_nominal_before_adapt_after_and_without_adaptation() -> None:
    sim = Simulation(apply_changes(scenarios.get("paper"), {"adapt_after_s": 4.0}), seed=5)
    f = _frames(sim, 400)
    t = f["t_s"]
    for c, ch in enumerate(CHANNELS):
        M_nom = sim.flight.M_nominal[c]
        assert (f[f"M_{ch}"][t < 4.0] == M_nom).all()
        assert (f[f"M_{ch}"][t > 4.5] != M_nom).any()
    fixed = Simulation(apply_changes(scenarios.get("paper"), {"adaptive": False}), seed=5)
    g = _frames(fixed, 400)
    for c, ch in enumerate(CHANNELS):
        assert (g[f"M_{ch}"] == fixed.flight.M_nominal[c]).all()


def test_the_engines_turbulence_has_the_dryden_intensities_at_its_altitude() -> None:
    # Moderate turbulence over the 10 m hold, three seeds of 20 min: the wind in the frames
    # (the engine's own filter) has the MIL-F-8785C sigmas at 10 m. The u and v scale length
    # (67 m at 5 m/s: a 13 s time constant) leaves about 270 independent samples in all, so
    # their sigmas are known to about 5 % (1 sigma); w's 2 s time constant, to about 2 %.
    config = apply_changes(scenarios.get("paper"), {
        "turbulence": "moderate", "wind_speed_mps": 5.0, "gust_amplitude_mps": 0.0})
    hold: dict[str, list[np.ndarray]] = {"wind_x_mps": [], "wind_y_mps": [], "wind_z_mps": []}
    for seed in range(3):
        f = _frames(Simulation(config, seed=seed), round((70.0 + 1200.0) / 0.02))
        for name, parts in hold.items():
            parts.append(f[name][f["t_s"] > 70.0])
    s_u, s_v, s_w = dryden_scales(10.0, "moderate")[:3]
    std = {name: float(np.std(np.concatenate(p) - np.concatenate(p).mean()))
           for name, p in hold.items()}
    assert std["wind_x_mps"] == pytest.approx(s_u, rel=0.15)
    assert std["wind_y_mps"] == pytest.approx(s_v, rel=0.15)
    assert std["wind_z_mps"] == pytest.approx(s_w, rel=0.08)
    assert float(np.mean(np.concatenate(hold["wind_x_mps"]))) == pytest.approx(5.0, abs=0.75)
