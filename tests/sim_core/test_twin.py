"""The twin, the comparison flight beside the adaptive one: it flies the main config with its own
control (:meth:`SimConfig.twin_config`); switched on mid-run it flies exactly like a fresh reference
flight switched to fixed gain at that step, and leaves the adaptive flight untouched; its label and
the schema's twin fields say what it flies, with the flight's units."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from sim_core import SimConfig, Simulation, scenarios
from sim_core.params import apply_changes
from sim_core.telemetry import FLIGHT_FIELDS, TWIN_PREFIX, field_names, schema, schema_dicts


def _cfg(**changes: object) -> SimConfig:
    return apply_changes(SimConfig(), changes)


def test_the_twin_flies_the_main_config_with_its_own_control() -> None:
    cfg = apply_changes(SimConfig(), {"twin": True, "forgetting": 0.97, "estimator": "efra"})
    fixed = cfg.twin_config()
    assert fixed.estimator == dataclasses.replace(cfg.estimator, adaptive=False)
    assert dataclasses.replace(fixed, estimator=cfg.estimator) == cfg
    adaptive_cfg = apply_changes(cfg, {"twin_control": "adaptive", "twin_estimator": "kalman",
                                       "twin_model_structure": "known-a",
                                       "twin_forgetting": 0.95})
    twin = adaptive_cfg.twin_config()
    assert twin.estimator == dataclasses.replace(
        adaptive_cfg.estimator, estimator="kalman", model_structure="known-a", forgetting=0.95,
        adaptive=True)
    assert dataclasses.replace(twin, estimator=adaptive_cfg.estimator) == adaptive_cfg
    # An adaptive twin adapts even beside a main flight that does not.
    fixed_main = dataclasses.replace(adaptive_cfg, estimator=dataclasses.replace(
        adaptive_cfg.estimator, adaptive=False))
    assert fixed_main.twin_config().estimator.adaptive is True


def _columns(sim: Simulation, rows: np.ndarray, prefix: str = "") -> dict[str, np.ndarray]:
    names = sim.field_names
    return {n[len(prefix):]: rows[:, i] for i, n in enumerate(names)
            if n.startswith(prefix) and (prefix or not n.startswith("twin_"))}


@pytest.mark.parametrize("preset", ["paper", "nonlinear-climb"])
def test_twin_switched_on_mid_run_flies_like_a_fresh_fixed_gain_reference(preset: str) -> None:
    config = apply_changes(scenarios.get(preset), {"twin": False})
    n_before, n_after = 150, 120
    sim = Simulation(config, seed=4)  # the twin comes on mid-run
    solo = Simulation(config, seed=4)  # never has a twin
    ref = Simulation(config, seed=4)  # switched to fixed gain where the twin comes on
    for s in (sim, solo, ref):
        s.run(n_before)
    sim.set_params(twin=True)
    ref.set_params(adaptive=False)
    assert "twin_roll" in sim.field_names
    rows = sim.run(n_after)
    flight = _columns(sim, rows)
    twin = _columns(sim, rows, "twin_")
    solo_cols = _columns(solo, solo.run(n_after))
    ref_cols = _columns(ref, ref.run(n_after))
    # The adaptive flight does not notice the twin at all ...
    for name, col in solo_cols.items():
        np.testing.assert_array_equal(flight[name], col, err_msg=name)
    # ... and the twin is the fixed-gain reference, frame by frame.
    assert set(twin) <= set(ref_cols)
    for name, col in twin.items():
        np.testing.assert_allclose(col, ref_cols[name], rtol=1e-12, atol=1e-12, err_msg=name)
    # Fixed gain: M is the model value, and differs from the adaptive flight's.
    assert np.all(twin["M_roll"] == twin["M_roll"][0])
    assert not np.array_equal(twin["roll"], flight["roll"])


def test_twin_changes_mid_run_follow_the_reference_too() -> None:
    config = apply_changes(scenarios.get("paper"), {"twin": False})
    sim, ref = Simulation(config, seed=6), Simulation(config, seed=6)
    sim.run(100)
    ref.run(100)
    sim.set_params(twin=True)
    ref.set_params(adaptive=False)
    sim.run(30)
    ref.run(30)
    for s in (sim, ref):
        s.set_params(tether_density_kg_per_m=0.4, Kp=70.0)
    rows = sim.run(60)
    twin = _columns(sim, rows, "twin_")
    ref_cols = _columns(ref, ref.run(60))
    for name, col in twin.items():
        np.testing.assert_allclose(col, ref_cols[name], rtol=1e-12, atol=1e-12, err_msg=name)
    # Off again: no twin columns, and on again starts from the flight's state once more.
    sim.set_params(twin=False)
    assert not any(n.startswith("twin_") for n in sim.field_names)
    assert len(sim.step()) == len(sim.field_names)


# -- what the twin is called ----------------------------------------------------------------------
def test_the_schema_defaults_to_a_fixed_gain_twin_with_the_flights_units() -> None:
    full = schema()
    assert full == schema(twin=True, twin_label="fixed gain")
    assert field_names() == field_names(twin=True) == tuple(f.name for f in full)
    twin = {f.name: f for f in full if f.name.startswith(TWIN_PREFIX)}
    assert len(twin) == len(FLIGHT_FIELDS)
    for f in FLIGHT_FIELDS:
        t = twin[TWIN_PREFIX + f.name]
        assert t.unit == f.unit
        assert t.meaning == f"twin (fixed gain): {f.meaning}"
    assert len(schema(twin=False)) == 1 + len(FLIGHT_FIELDS)
    # As served: the same fields as name, unit and meaning.
    default = schema_dicts()
    assert default == [{"name": f.name, "unit": f.unit, "meaning": f.meaning} for f in full]
    adaptive = schema_dicts(twin_label="adaptive, kalman, known-a")
    assert all(f["meaning"].startswith("twin (adaptive, kalman, known-a): ")
               for f in adaptive if f["name"].startswith(TWIN_PREFIX))
    alone = schema_dicts(False)
    assert [f["name"] for f in alone] == [f["name"] for f in default[:1 + len(FLIGHT_FIELDS)]]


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
