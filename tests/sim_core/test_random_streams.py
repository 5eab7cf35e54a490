"""The flight's random sources and its seed: one :class:`numpy.random.SeedSequence` per seed,
spawned into three streams. The sensor noise is the first, uniform within the configured amplitude
(radians for the angles, metres for altitude); the dither is a held +-amplitude PRBS added to every
reference, its signs the third stream's draws, one draw per period, drawn whatever its amplitude so
no other stream moves. A reset goes back to t = 0 and flies exactly what a fresh simulation of the
same config and seed flies: the old seed, or the one given (zero included).
"""

from __future__ import annotations

import math

import numpy as np
import pytest
from reference_models import reference_values

from sim_core import SimConfig, Simulation, scenarios
from sim_core.params import CHANNELS, apply_changes
from sim_core.simulation import DRAW_BLOCK as NOISE_BLOCK


def _cfg(**changes: object) -> SimConfig:
    return apply_changes(SimConfig(), changes)


def _col(sim: Simulation, frames: np.ndarray, name: str) -> np.ndarray:
    return frames[:, sim.field_names.index(name)]


def _stream(seed: int, which: int) -> np.random.Generator:
    """Stream ``which`` (0 noise, 1 wind, 2 dither) of ``seed``."""
    return np.random.default_rng(np.random.SeedSequence(seed).spawn(3)[which])


def test_sensor_noise_is_the_first_stream_scaled_per_channel() -> None:
    sim = Simulation(_cfg(noise_deg=2.0, noise_alt_m=0.05), seed=3)
    n = NOISE_BLOCK + 40  # across a block boundary
    frames = sim.run(n)
    rng = np.random.default_rng(np.random.SeedSequence(3).spawn(3)[0])
    draws = np.vstack([rng.uniform(-1.0, 1.0, size=(NOISE_BLOCK, 4)) for _ in range(2)])[:n]
    scale = [math.radians(2.0)] * 3 + [0.05]
    for j, ch in enumerate(CHANNELS):
        noise = _col(sim, frames, f"{ch}_meas") - _col(sim, frames, ch)
        np.testing.assert_allclose(noise, draws[:, j] * scale[j], rtol=0, atol=1e-12)


def test_no_noise_means_exact_measurements() -> None:
    sim = Simulation(_cfg(noise_deg=0.0, noise_alt_m=0.0), seed=1)
    frames = sim.run(20)
    for ch in CHANNELS:
        assert np.array_equal(_col(sim, frames, f"{ch}_meas"), _col(sim, frames, ch))


@pytest.mark.parametrize("period_s", [0.1, 0.05])
def test_dither_is_a_held_plus_minus_amplitude_on_every_reference(period_s: float) -> None:
    amp_rad, alt_m = 0.05, 0.2
    sim = Simulation(_cfg(dither_amp_rad=amp_rad, dither_alt_m=alt_m, dither_period_s=period_s),
                     seed=4)
    frames = sim.run(60)
    hold = round(period_s / sim.config.sample_time_s)
    t_s = _col(sim, frames, "t_s")
    nominal = np.array([reference_values(t, sim.config.refs) for t in t_s])
    for j, (ch, amp) in enumerate(zip(CHANNELS, (amp_rad,) * 3 + (alt_m,), strict=True)):
        dither = _col(sim, frames, f"{ch}_ref") - nominal[:, j]
        np.testing.assert_allclose(np.abs(dither), amp, rtol=1e-9)
        signs = np.sign(dither).reshape(-1, hold)
        assert (signs == signs[:, :1]).all(), ch  # held for one clock period
        assert set(signs[:, 0]) == {-1.0, 1.0}, ch  # both signs occur


def test_switching_the_dither_on_moves_no_other_stream() -> None:
    quiet = Simulation(_cfg(), seed=5)
    dithered = Simulation(_cfg(dither_amp_rad=0.05), seed=5)
    a, b = quiet.run(50), dithered.run(50)
    for name in ("wind_x_mps", "wind_y_mps", "wind_z_mps"):
        assert np.array_equal(_col(quiet, a, name), _col(dithered, b, name))
    noise_a = _col(quiet, a, "yaw_meas") - _col(quiet, a, "yaw")
    noise_b = _col(dithered, b, "yaw_meas") - _col(dithered, b, "yaw")
    np.testing.assert_allclose(noise_a, noise_b, rtol=0, atol=1e-12)
    t_s = _col(quiet, a, "t_s")
    nominal = np.array([reference_values(t, quiet.config.refs) for t in t_s])
    np.testing.assert_array_equal(_col(quiet, a, "roll_ref"), nominal[:, 0])


@pytest.mark.parametrize("seed", [0, 6])
def test_the_dither_signs_are_the_third_stream_drawn_once_per_period(seed: int) -> None:
    """Each period draws four uniforms u from the third stream: the sign is -1 where u < 1/2."""
    amp_rad, alt_m, hold = 0.05, 0.2, 5
    sim = Simulation(_cfg(dither_amp_rad=amp_rad, dither_alt_m=alt_m,
                          dither_period_s=hold * SimConfig().sample_time_s), seed=seed)
    n = 60
    frames = sim.run(n)
    nominal = np.array([reference_values(t, sim.config.refs) for t in _col(sim, frames, "t_s")])
    dither = np.column_stack([_col(sim, frames, f"{ch}_ref") for ch in CHANNELS]) - nominal
    u = _stream(seed, 2).random((n // hold, 4))
    signs = np.repeat(np.where(u < 0.5, -1.0, 1.0), hold, axis=0)
    want = signs * np.array([amp_rad, amp_rad, amp_rad, alt_m])
    np.testing.assert_allclose(dither, want, rtol=1e-9, atol=1e-12)


# -- the seed and the reset -----------------------------------------------------------------------
def _random_config() -> SimConfig:
    """Every random source on: noise, dither, turbulence and a gust, with the twin."""
    return apply_changes(scenarios.get("nonlinear-climb"), {
        "noise_deg": 1.0, "noise_alt_m": 0.05, "dither_amp_rad": 0.02, "dither_alt_m": 0.05,
        "turbulence": "moderate", "wind_speed_mps": 3.0, "gust_amplitude_mps": 1.0,
        "gust_start_s": 0.5, "twin": True})


@pytest.mark.parametrize("seed", [0, 1, 11])
def test_a_reset_to_a_seed_flies_a_fresh_simulation_of_that_seed(seed: int) -> None:
    sim = Simulation(_random_config(), seed=5)
    sim.run(80)
    sim.set_params(tether_density_kg_per_m=0.3)  # the changed config stays; the state does not
    sim.run(20)
    sim.reset(seed)
    assert (sim.seed, sim.k, sim.t_s) == (seed, 0, 0.0)
    fresh = Simulation(sim.config, seed=seed)
    np.testing.assert_array_equal(sim.run(120), fresh.run(120))
    # No seed: the present one again, from the start.
    sim.reset()
    assert sim.seed == seed
    np.testing.assert_array_equal(sim.run(120), Simulation(sim.config, seed=seed).run(120))


def test_the_seed_decides_every_random_stream() -> None:
    """Two seeds differ in the sensor noise, the dither and the turbulence alike."""
    a, b = Simulation(_random_config(), seed=0), Simulation(_random_config(), seed=1)
    fa, fb = a.run(60), b.run(60)
    for name in ("roll_meas", "roll_ref", "wind_x_mps"):
        assert not np.array_equal(_col(a, fa, name), _col(b, fb, name)), name
