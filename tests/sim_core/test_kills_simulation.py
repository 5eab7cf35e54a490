"""The simulation's own disturbances and bookkeeping: the sensor noise is the seed's first
stream, uniform within the configured amplitude (radians for the angles, metres for altitude);
the dither is a held +-amplitude PRBS added to every reference, drawn whatever its amplitude so
no other stream moves; the twin's label follows what it flies; notices report the motors'
ceiling; parameter changes reach the wind and the twin."""

from __future__ import annotations

import dataclasses
import math

import numpy as np
import pytest
from reference_models import reference_values

from sim_core import SimConfig, Simulation, scenarios
from sim_core.params import CHANNELS, apply_changes, climb_limit_m
from sim_core.simulation import DRAW_BLOCK as NOISE_BLOCK


def _cfg(**changes: object) -> SimConfig:
    return apply_changes(SimConfig(), changes)


def _col(sim: Simulation, frames: np.ndarray, name: str) -> np.ndarray:
    return frames[:, sim.field_names.index(name)]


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


def test_the_twin_label_says_what_the_twin_flies() -> None:
    assert Simulation(_cfg(twin=True)).twin_label() == "fixed gain"
    sim = Simulation(_cfg(twin=True, twin_control="adaptive", twin_estimator="kalman",
                          twin_model_structure="known-a"))
    assert sim.twin_label() == "adaptive, kalman, known-a"
    meanings = [f["meaning"] for f in sim.schema() if f["name"].startswith("twin_")]
    assert meanings and all(m.startswith("twin (adaptive, kalman, known-a): ") for m in meanings)
    alone = Simulation(_cfg(twin=False))
    assert not any(f["name"].startswith("twin_") for f in alone.schema())
    assert len(alone.step()) == len(alone.field_names) < len(sim.field_names)


def test_a_ceiling_below_the_target_is_a_notice_with_its_figures() -> None:
    assert Simulation(_cfg()).notices() == []
    cfg = _cfg(tether_density_kg_per_m=2.0)
    h_max = climb_limit_m(cfg)
    assert h_max < cfg.refs.alt_target_m
    (notice,) = Simulation(cfg).notices()
    assert notice == (f"cannot climb above h = {h_max:.1f} m at omega_max = 1300 rad/s "
                      f"(tether 2 kg/m, target {cfg.refs.alt_target_m:g} m)")


def test_changes_reach_the_wind_and_the_twin() -> None:
    sim = Simulation(_cfg(twin=True, turbulence="none", gust_amplitude_mps=0.0), seed=2)
    sim.run(5)
    sim.set_params(wind_speed_mps=6.0)
    frame = sim.step()
    speed = math.hypot(frame["wind_x_mps"], frame["wind_y_mps"])
    assert speed == pytest.approx(6.0, rel=1e-9)
    sim.set_params(twin=False)
    assert sim.twin is None and "twin_roll" not in sim.step()
    sim.set_params(twin=True)
    assert sim.twin is not None and "twin_roll" in sim.step()


@pytest.mark.parametrize("first", ["linear", "nonlinear"])
def test_a_plant_switch_after_flying_on_the_other_plant_is_continuous(first: str) -> None:
    """Each switch carries the state of the plant that flew last, in both directions."""
    other = "nonlinear" if first == "linear" else "linear"
    sim = Simulation(dataclasses.replace(scenarios.get("nonlinear-climb"), plant=first), seed=0)
    sim.run(150)
    for plant in (other, first, other):
        sim.run(100)  # on the plant in use: the state moves on
        before = sim.flight.outputs().copy()
        sim.set_params(plant=plant)
        np.testing.assert_allclose(sim.flight.outputs(), before, rtol=1e-9, atol=1e-12)
    assert np.all(np.isfinite(sim.run(50)))
