"""The straight tether from its anchor on the ground to the quad: its length, the mass it adds
(eq. 24), its pull toward the anchor wherever the anchor is, and the climb ceiling of the motors
under its weight (at its edges, and the notice a student gets when the target is above it).

The anchor is given in the world frame (x north, y west, z up), as the recorded positions are.
"""

from __future__ import annotations

import dataclasses
import math

import numpy as np
import pytest
from reference_models import tether_length_m

from sim_core import SimConfig, Simulation, scenarios
from sim_core.params import apply_changes, climb_limit_m

ANCHOR_M = (3.0, -4.0)  # x north, y west: neither coordinate can stand in for the other


def _cfg(**changes: object) -> SimConfig:
    return apply_changes(SimConfig(), changes)


def _col(sim: Simulation, frames: np.ndarray, name: str) -> np.ndarray:
    return frames[:, sim.field_names.index(name)]


def _anchored(config: SimConfig, anchor_m: tuple[float, float] = ANCHOR_M) -> SimConfig:
    return dataclasses.replace(config, tether=dataclasses.replace(
        config.tether, anchor_x_m=anchor_m[0], anchor_y_m=anchor_m[1]))


def test_the_tether_length_is_the_straight_line_clipped_at_the_ground() -> None:
    assert tether_length_m(3.0, 4.0, 12.0) == pytest.approx(13.0)
    assert tether_length_m(0.0, 0.0, 0.5) == pytest.approx(0.5)
    assert tether_length_m(3.0, 4.0, -2.0) == pytest.approx(5.0)  # below ground: on the ground
    assert tether_length_m(0.0, 0.0, 3.0) == pytest.approx(3.0)


@pytest.mark.parametrize("plant", ["linear", "nonlinear"])
def test_the_tether_runs_straight_from_its_anchor_to_the_quad(plant: str) -> None:
    """l = |p - anchor| (z clipped at the ground), its weight rho g l, and eq. 24's mass
    m0 + rho l: length, pull and mass always agree. The nonlinear plant flies about in the wind;
    the linear one (the paper's SISO plants have no horizontal motion) holds its position over the
    anchor, so its l is h, in any wind."""
    config = _anchored(apply_changes(scenarios.get("nonlinear-climb"), {
        "plant": plant, "wind_speed_mps": 8.0, "roll_amp_rad": 0.1, "pitch_amp_rad": 0.08}))
    sim = Simulation(config, seed=1)
    frames = sim.run(400)
    x, y, z = (_col(sim, frames, n) for n in ("x_m", "y_m", "z_m"))
    assert np.ptp(z) > 1.0
    if plant == "nonlinear":
        assert np.ptp(x) > 0.5 and np.ptp(y) > 0.5  # it flies about
    else:
        assert (x == ANCHOR_M[0]).all() and (y == ANCHOR_M[1]).all()
    length = np.sqrt((x - ANCHOR_M[0]) ** 2 + (y - ANCHOR_M[1]) ** 2 + np.maximum(z, 0.0) ** 2)
    np.testing.assert_allclose(_col(sim, frames, "tether_length_m"), length, rtol=1e-12)
    rho, m0, g = config.tether.density_kg_per_m, config.quad.mass0_kg, config.quad.g_mps2
    np.testing.assert_allclose(_col(sim, frames, "tether_force_N"), rho * g * length, rtol=1e-12)
    np.testing.assert_allclose(_col(sim, frames, "mass_kg"), m0 + rho * length, rtol=1e-12)


@pytest.mark.parametrize("anchor_m", [ANCHOR_M, (-2.0, 1.5)])
def test_the_tether_pulls_the_quad_toward_its_anchor(anchor_m: tuple[float, float]) -> None:
    """Level, in calm air, the only horizontal force is the tether's: rho g (anchor - p) at first
    (its weight along the tether), so the quad sets off straight at the anchor."""
    config = _anchored(apply_changes(scenarios.get("nonlinear-climb"), {
        "plant": "nonlinear", "wind_speed_mps": 0.0, "turbulence": "none",
        "gust_amplitude_mps": 0.0, "noise_deg": 0.0, "noise_alt_m": 0.0, "dither_amp_rad": 0.0,
        "roll_amp_rad": 0.0, "pitch_amp_rad": 0.0}), anchor_m)
    # No rotor aerodynamics either: the H-force and the flapping of the quad's own motion would
    # add to the tether's horizontal force.
    config = dataclasses.replace(config, quad=dataclasses.replace(
        config.quad, rotor_drag_kg_per_rad=0.0, rotor_drag_z_kg_per_rad=0.0,
        flap_coeff_kg_m_per_rad=0.0))
    sim = Simulation(config, seed=0)
    frames = sim.run(40)
    T = config.sample_time_s
    to_anchor = np.array(anchor_m) - [_col(sim, frames, "x_m")[0], _col(sim, frames, "y_m")[0]]
    rho, m0, g = config.tether.density_kg_per_m, config.quad.mass0_kg, config.quad.g_mps2
    mass = m0 + rho * float(np.hypot(*to_anchor))  # on the ground, under the quad's start
    v = np.column_stack([_col(sim, frames, "vx_mps"), _col(sim, frames, "vy_mps")])
    np.testing.assert_allclose((v[1] - v[0]) / T, rho * g * to_anchor / mass, rtol=1e-2)
    heading = v[1:] / np.linalg.norm(v[1:], axis=1, keepdims=True)
    np.testing.assert_allclose(heading, np.tile(to_anchor / np.linalg.norm(to_anchor),
                                                (len(heading), 1)), atol=1e-6)


# -- the climb ceiling ------------------------------------------------------------------------------
def _with_quad(**quad: float) -> SimConfig:
    cfg = SimConfig()
    return dataclasses.replace(cfg, quad=dataclasses.replace(cfg.quad, **quad))


def _liftable_kg(cfg: SimConfig) -> float:
    q = cfg.quad
    return 4.0 * q.thrust_coeff_N_s2 * q.omega_max_radps**2 / q.g_mps2


def _with_tether(cfg: SimConfig, density_kg_per_m: float) -> SimConfig:
    return dataclasses.replace(cfg, tether=dataclasses.replace(
        cfg.tether, density_kg_per_m=density_kg_per_m))


def test_the_climb_ceiling_at_its_edges() -> None:
    cfg = SimConfig()
    exact = _with_quad(mass0_kg=_liftable_kg(cfg))
    # Exactly liftable: no height at all, with or without a tether.
    assert climb_limit_m(exact) == 0.0
    assert climb_limit_m(_with_tether(exact, 0.0)) == 0.0
    too_heavy = _with_quad(mass0_kg=_liftable_kg(cfg) * 1.5)
    assert climb_limit_m(too_heavy) == 0.0
    # No tether: no ceiling. A light tether (below 1 kg/m): (liftable - m0) / rho.
    assert climb_limit_m(_with_tether(cfg, 0.0)) == math.inf
    spare_kg = _liftable_kg(cfg) - cfg.quad.mass0_kg
    assert climb_limit_m(_with_tether(cfg, 0.5)) == pytest.approx(spare_kg / 0.5, rel=1e-12)
    assert climb_limit_m(_with_tether(cfg, 1.0)) == pytest.approx(spare_kg, rel=1e-12)


def test_a_target_above_the_ceiling_and_only_above_it_is_a_notice_with_its_figures() -> None:
    """A target exactly at the climb limit can be reached (hover at omega_max): no notice; the
    next float above it cannot."""
    assert Simulation(_cfg()).notices() == []
    cfg = _cfg(tether_density_kg_per_m=2.0)
    h_max = climb_limit_m(cfg)
    assert 0.0 < h_max < cfg.refs.alt_target_m
    (notice,) = Simulation(cfg).notices()
    assert notice == (f"cannot climb above h = {h_max:.1f} m at omega_max = 1300 rad/s "
                      f"(tether 2 kg/m, target {cfg.refs.alt_target_m:g} m)")
    assert Simulation(apply_changes(cfg, {"alt_target_m": h_max})).notices() == []
    above_m = float(np.nextafter(h_max, 200.0))
    (notice,) = Simulation(apply_changes(cfg, {"alt_target_m": above_m})).notices()
    assert notice == (f"cannot climb above h = {h_max:.1f} m at omega_max = 1300 rad/s "
                      f"(tether 2 kg/m, target {above_m:g} m)")
