"""The robustness map's teaching marks: the fixed/adaptive ratio on a log colour scale centred on
1, the cells that cannot climb to the target (against the closed-form ceiling), axes with units,
and the heavy-tether boundary (the fixed gain loses the loop above about 19 kg lifted)."""

from __future__ import annotations

import math

import numpy as np
import pytest

from sim_core import scenarios
from sim_core.params import SPEC
from sim_core.sweep import (
    RATIO_COLOURS,
    RATIO_DECADES,
    SweepSpec,
    ratio_colour,
    ratio_position,
    ratio_scale,
    robustness_map,
    run_local,
)

CENTRE = RATIO_COLOURS[len(RATIO_COLOURS) // 2]


def test_a_ratio_of_one_gets_the_centre_colour_and_the_scale_is_symmetric_in_log() -> None:
    assert ratio_position(1.0) == 0.5 and ratio_colour(1.0) == CENTRE
    top = 10.0 ** RATIO_DECADES
    assert ratio_colour(top) == RATIO_COLOURS[-1] and ratio_colour(1 / top) == RATIO_COLOURS[0]
    assert ratio_colour(100 * top) == RATIO_COLOURS[-1]  # clipped, not wrapped
    for r in (0.13, 0.5, 1.7, 3.0, 9.0):
        assert ratio_position(r) + ratio_position(1.0 / r) == pytest.approx(1.0)
        # halving and doubling lie equally far from the centre, on either side
        assert (ratio_position(r) > 0.5) == (r > 1.0)
    assert ratio_colour(None) is None and ratio_colour(float("nan")) is None
    assert ratio_colour(0.0) is None and ratio_colour(-1.0) is None
    scale = ratio_scale()
    assert scale["colorscale"][len(RATIO_COLOURS) // 2] == [0.5, CENTRE]
    assert scale["positions"][scale["ticks"].index(1.0)] == 0.5
    assert scale["labels"][0] == "0.1" and scale["labels"][-1] == "10"


def _ceiling_m(density: float, omega_max: float) -> float:
    """Hover at omega_max carries 4 b omega^2 / g kilograms: m0 + rho h up to this h."""
    q = scenarios.get("heavy-tether").quad
    return (4 * q.thrust_coeff_N_s2 * omega_max**2 / q.g_mps2 - q.mass0_kg) / density


@pytest.fixture(scope="module")
def heavy_map() -> tuple[SweepSpec, dict]:
    spec = SweepSpec(scenario="heavy-tether", duration_s=80.0,
                     grids=(("tether_density_kg_per_m", (0.5, 1.5, 2.5)),
                            ("omega_max_radps", (2000.0, 3500.0))), seeds=1).validated()
    table = run_local(spec, workers=1).table()
    HEAVY_TABLE[:] = [table]
    return spec, robustness_map(table, spec, "tether_density_kg_per_m", "omega_max_radps")


HEAVY_TABLE: list = []


def test_cells_that_cannot_climb_are_those_under_the_closed_form_ceiling(heavy_map) -> None:
    _spec, m = heavy_map
    target = scenarios.get("heavy-tether").refs.alt_target_m
    assert m["alt_target_m"] == target
    for iy, omega in enumerate(m["y"]["values"]):
        for ix, density in enumerate(m["x"]["values"]):
            ceiling = _ceiling_m(density, omega)
            assert m["cannot_climb"][iy][ix] == (ceiling < target), (density, omega)
            if ceiling < target:
                assert m["ceiling_m"][iy][ix] == pytest.approx(ceiling)
            else:
                assert m["ceiling_m"][iy][ix] is None
    # the heavy tethers on weak motors cannot climb; strong motors carry every tether
    assert m["cannot_climb"][0][2] and not any(m["cannot_climb"][1])


def test_the_heavy_tether_boundary_and_the_ratio_colours(heavy_map) -> None:
    _spec, m = heavy_map
    m0 = scenarios.get("heavy-tether").quad.mass0_kg
    target = scenarios.get("heavy-tether").refs.alt_target_m
    strong = 1  # omega_max 3500: every tether climbs to the target
    for ix, density in enumerate(m["x"]["values"]):
        lifted_kg = m0 + density * target
        # the fixed gain's margin is sqrt(m / m0) ~ 3: it fails past about 19 kg, never below 17
        if lifted_kg > 20.0:
            assert m["fixed_fails"][strong][ix] and m["ratio"][strong][ix] > 10.0
        if lifted_kg < 17.5:
            assert not m["fixed_fails"][strong][ix]
    ratio = np.array(m["ratio"], dtype=float)
    assert [[ratio_colour(v) for v in row] for row in ratio] == m["ratio_colour"]
    assert m["ratio_scale"] == ratio_scale()


def test_axes_carry_their_label_and_unit_from_the_spec(heavy_map) -> None:
    _, m = heavy_map
    for axis in (m["x"], m["y"]):
        p = SPEC[axis["name"]]
        assert axis["label"] == p.label and axis["unit"] == p.unit
        assert axis["title"] == f"{p.label} [{p.unit}]"
    assert m["y"]["title"].endswith("[rad/s]") and math.isfinite(m["y"]["values"][0])


def test_the_offline_report_draws_the_same_scale_and_flags(heavy_map) -> None:
    from app.sweep_report import _map_figure, log_ratio

    spec, m = heavy_map
    fig = _map_figure(HEAVY_TABLE[0], spec, "tether_density_kg_per_m", "omega_max_radps")
    ratio = next(t for t in fig["data"] if t.get("name", "").startswith("fixed / adaptive"))
    scale = ratio_scale()
    assert ratio["colorscale"] == scale["colorscale"]
    assert ratio["zmin"] == -RATIO_DECADES and ratio["zmax"] == RATIO_DECADES
    # z is log10(ratio): a ratio of 1 sits at 0, the middle of [zmin, zmax], the centre colour
    assert log_ratio([[1.0, 10.0, 1000.0, None]]) == [[0.0, 1.0, RATIO_DECADES, None]]
    assert (0.0 - ratio["zmin"]) / (ratio["zmax"] - ratio["zmin"]) == 0.5
    assert ratio["z"] == log_ratio(m["ratio"]) and ratio["customdata"] == m["ratio"]
    assert ratio["colorbar"]["ticktext"] == scale["labels"]
    assert ratio["colorbar"]["tickvals"] == pytest.approx([math.log10(t) for t in scale["ticks"]])
    flags = [t for t in fig["data"] if t.get("name", "").startswith("cannot climb")]
    assert len(flags) == 4  # one per map
    xs, ys = [f"{v:g}" for v in m["x"]["values"]], [f"{v:g}" for v in m["y"]["values"]]
    flagged = {(ys[iy], xs[ix]) for iy, row in enumerate(m["cannot_climb"])
               for ix, v in enumerate(row) if v}
    assert set(zip(flags[0]["y"], flags[0]["x"], strict=True)) == flagged and flagged
    assert fig["layout"]["xaxis"]["title"]["text"] == m["x"]["title"]
    assert fig["layout"]["yaxis"]["title"]["text"] == m["y"]["title"]
