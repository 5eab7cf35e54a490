"""What the engine tells a client about its parameters and signals, held to what it does: every
declaration served by ``GET /api/spec`` (:func:`sim_core.params.spec_dicts`) describes the value
the validator accepts, the schema's twin fields say what the twin flies, and the climb ceiling of
the motors at its edges (exactly liftable, no tether, a light tether)."""

from __future__ import annotations

import dataclasses
import math

import pytest

from sim_core import params
from sim_core.params import SimConfig, apply_changes, climb_limit_m, flat_params, spec_dicts
from sim_core.telemetry import FLIGHT_FIELDS, TWIN_PREFIX, schema_dicts

SPEC_KEYS = {"name", "kind", "default", "unit", "min", "max", "choices", "label", "group", "help",
             "display_unit", "display_scale", "step", "live", "ui"}


def test_every_served_declaration_has_the_documented_keys_and_the_running_default() -> None:
    served = spec_dicts()
    assert [d["name"] for d in served] == list(params.SPEC)
    defaults = flat_params(SimConfig())
    for d in served:
        assert set(d) == SPEC_KEYS, d["name"]
        assert d["default"] == defaults[d["name"]], d["name"]
        assert d["label"] and d["group"] in params.GROUP_ORDER, d["name"]
        assert isinstance(d["live"], bool) and isinstance(d["ui"], bool)
        assert d["display_scale"] > 0.0


@pytest.mark.parametrize("name", list(params.SPEC))
def test_a_served_declaration_is_what_the_validator_accepts(name: str) -> None:
    (d,) = [d for d in spec_dicts() if d["name"] == name]  # served now, not at collection
    cfg = SimConfig()
    if d["kind"] == "choice":
        assert d["min"] is None and d["max"] is None
        assert d["choices"] == list(params.CHOICES[name]) and d["default"] in d["choices"]
        for choice in d["choices"]:
            assert flat_params(apply_changes(cfg, {name: choice}))[name] == choice
        with pytest.raises(ValueError, match=f"^{name}: must be one of"):
            apply_changes(cfg, {name: d["choices"][0] + "x"})
        return
    assert d["choices"] is None
    if d["kind"] == "boolean":
        assert isinstance(d["default"], bool) and d["min"] is None and d["max"] is None
        return
    lo, hi = d["min"], d["max"]
    assert lo <= d["default"] <= hi
    for edge in (lo, hi):
        assert flat_params(apply_changes(cfg, {name: edge}))[name] == edge
    for outside in (math.nextafter(lo, -math.inf), math.nextafter(hi, math.inf)):
        with pytest.raises(ValueError, match=f"^{name}: must be between"):
            apply_changes(cfg, {name: outside})
    if d["kind"] == "integer":
        assert isinstance(d["default"], int) and not isinstance(d["default"], bool)
    if d["unit"] == "rad":
        assert d["display_unit"] == "deg" and d["display_scale"] == pytest.approx(180 / math.pi)
    else:
        assert d["display_unit"] == d["unit"] and d["display_scale"] == 1.0


def test_the_twin_fields_say_what_the_twin_flies() -> None:
    default = schema_dicts()
    assert len(default) == 1 + 2 * len(FLIGHT_FIELDS)
    twin = [f for f in default if f["name"].startswith(TWIN_PREFIX)]
    assert twin and all(f["meaning"].startswith("twin (fixed gain): ") for f in twin)
    adaptive = schema_dicts(twin_label="adaptive, kalman, known-a")
    assert all(f["meaning"].startswith("twin (adaptive, kalman, known-a): ")
               for f in adaptive if f["name"].startswith(TWIN_PREFIX))
    alone = schema_dicts(False)
    assert [f["name"] for f in alone] == [f["name"] for f in default[:1 + len(FLIGHT_FIELDS)]]
    assert all(set(f) == {"name", "unit", "meaning"} for f in default)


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


def test_the_degree_alias_of_the_wind_direction_has_the_same_edges() -> None:
    cfg = SimConfig()
    for deg in (-180.0, 0.0, 90.0, 180.0):
        got = apply_changes(cfg, {"wind_dir_deg": deg}).wind.dir_rad
        assert got == pytest.approx(math.radians(deg), abs=1e-12)
        assert flat_params(apply_changes(cfg, {"wind_dir_deg": deg}))["wind_dir_deg"] == (
            pytest.approx(deg, abs=1e-9))
    for deg in (math.nextafter(-180.0, -math.inf), 180.001, 360.0):
        with pytest.raises(ValueError) as info:
            apply_changes(cfg, {"wind_dir_deg": deg})
        assert str(info.value) == "wind_dir_deg: must be between -180 and 180"
