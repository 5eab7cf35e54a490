"""The parameter declarations, held to what the validator does: every declaration served by
``GET /api/spec`` (:func:`sim_core.params.spec_dicts`) describes the value ``apply_changes``
accepts (a choice's every value, a range's limits, nothing just outside them), each refusal
names its field and says what is allowed; non-numbers, fractions of integer fields and a
non-positive sample time are refused; the degree alias of the wind direction has the same edges.
"""

from __future__ import annotations

import math
from dataclasses import replace
from typing import Any

import pytest

from sim_core import Simulation, params
from sim_core.params import SimConfig, apply_changes, flat_params, spec_dicts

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
    """Read at test time from the served declarations and ``params.RANGES``, so the cases follow
    the table."""
    (d,) = [d for d in spec_dicts() if d["name"] == name]  # served now, not at collection
    cfg = SimConfig()
    if d["kind"] == "choice":
        assert d["min"] is None and d["max"] is None
        assert d["choices"] == list(params.CHOICES[name]) and d["default"] in d["choices"]
        for choice in d["choices"]:
            assert flat_params(apply_changes(cfg, {name: choice}))[name] == choice
        with pytest.raises(ValueError) as info:
            apply_changes(cfg, {name: d["choices"][0] + "x"})
        assert str(info.value) == f"{name}: must be one of {', '.join(d['choices'])}"
        return
    assert d["choices"] is None
    if d["kind"] == "boolean":
        assert isinstance(d["default"], bool) and d["min"] is None and d["max"] is None
        return
    lo, hi = d["min"], d["max"]
    assert (lo, hi) == params.RANGES[name] and lo < hi
    assert lo <= d["default"] <= hi
    for edge in (lo, hi):
        new = apply_changes(cfg, {name: edge})
        assert flat_params(new)[name] == edge
        assert Simulation(cfg).set_params(**{name: edge}) == new
        assert new != cfg or edge == d["default"]
    for outside in (math.nextafter(lo, -math.inf), math.nextafter(hi, math.inf)):
        with pytest.raises(ValueError, match=f"^{name}: must be between"):
            apply_changes(cfg, {name: outside})
    if d["kind"] == "integer":
        assert isinstance(d["default"], int) and not isinstance(d["default"], bool)
    if d["unit"] == "rad":
        assert d["display_unit"] == "deg" and d["display_scale"] == pytest.approx(180 / math.pi)
    else:
        assert d["display_unit"] == d["unit"] and d["display_scale"] == 1.0


@pytest.mark.parametrize("bad", [math.nan, math.inf, -math.inf, "1.0", None, True])
def test_non_numbers_are_refused_naming_the_field(bad: Any) -> None:
    for name in sorted(params.RANGES):
        with pytest.raises(ValueError) as info:
            apply_changes(SimConfig(), {name: bad})
        assert str(info.value).startswith(f"{name}:")


def test_integer_fields_refuse_fractions_and_keep_integers() -> None:
    new = apply_changes(SimConfig(), {"physics_substeps": 3.0})
    assert new.physics_substeps == 3 and isinstance(new.physics_substeps, int)
    with pytest.raises(ValueError, match=r"^physics_substeps:"):
        apply_changes(SimConfig(), {"physics_substeps": 2.5})


def test_a_config_with_a_non_positive_sample_time_is_refused_naming_the_field() -> None:
    for T in (0.0, -0.02):
        with pytest.raises(ValueError, match=r"^sample_time_s: must be positive$"):
            params.validate(replace(SimConfig(), sample_time_s=T))


@pytest.mark.parametrize("value", ["north", None, [1.0], True])
def test_a_degree_alias_that_is_no_number_is_refused_by_its_own_name(value: object) -> None:
    with pytest.raises(ValueError, match=r"^wind_dir_deg: must be a number$"):
        apply_changes(SimConfig(), {"wind_dir_deg": value})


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
