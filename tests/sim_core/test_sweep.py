"""The sweep spec (grids, sets, seeds, chunks), its assembly of chunks, and the robustness maps."""

from __future__ import annotations

import warnings

import numpy as np
import pytest

from sim_core import scenarios
from sim_core.batch import fly_metrics
from sim_core.params import apply_changes
from sim_core.sweep import (
    METRIC_COLUMNS,
    Results,
    SweepError,
    SweepSpec,
    auto_chunk_flights,
    metric_cube,
    nanpercentile,
    parse_grid,
    parse_set,
    robustness_map,
    run_chunk,
    run_local,
    spec_from_cli,
)

#: A value no message may repeat.
SENTINEL = "987654321"


def _spec(**kw) -> SweepSpec:
    base = {"scenario": "paper", "duration_s": 6.0, "grids": (), "sets": (), "seeds": 1}
    return SweepSpec(**{**base, **kw}).validated()


# -- parsing ------------------------------------------------------------------------------------


def test_grid_lists_and_evenly_spaced_ranges() -> None:
    assert parse_grid("tether_density_kg_per_m=0.2,1,2") == (
        "tether_density_kg_per_m", (0.2, 1.0, 2.0))
    assert parse_grid("wind_speed_mps=0:8:5") == ("wind_speed_mps", (0.0, 2.0, 4.0, 6.0, 8.0))
    name, values = parse_grid("noise_deg=0.1:0.3:3")
    assert name == "noise_deg" and values == tuple(np.linspace(0.1, 0.3, 3))
    assert parse_grid("window_length=100:300:3") == ("window_length", (100, 200, 300))
    assert all(type(v) is int for v in parse_grid("window_length=100,200")[1])


def test_any_kind_of_parameter_is_a_grid_or_a_set() -> None:
    assert parse_grid("turbulence=none,moderate") == ("turbulence", ("none", "moderate"))
    assert parse_grid("adaptive=true,false") == ("adaptive", (True, False))
    assert parse_grid("estimator=rls,kalman,nlms")[1] == ("rls", "kalman", "nlms")
    assert parse_set("plant=nonlinear") == ("plant", "nonlinear")
    assert parse_set("omega_max_radps=3500") == ("omega_max_radps", 3500.0)
    assert parse_set("twin=off") == ("twin", False)
    spec = spec_from_cli(scenario="paper", duration_s=10, grids=["turbulence=none,light",
                                                                 "adaptive=true,false"],
                         sets=["omega_max_radps=3500"], seeds=2)
    assert spec.n_combinations == 4 and spec.n_flights == 8
    config = spec.configs([5])[0][0]
    # member 5: combination 2 (turbulence light, adaptive true), seed 1
    assert spec.member(5) == (2, 1)
    assert config.wind.turbulence == "light" and config.estimator.adaptive is True
    assert config.quad.omega_max_radps == 3500.0


@pytest.mark.parametrize(("grid", "expected"), [
    ("wind_speed_mps=" + SENTINEL, "--grid wind_speed_mps: must be between 0 and 30"),
    ("wind_speed_mps=x" + SENTINEL, "--grid wind_speed_mps: must be a number"),
    ("wind_speed_mps=nan", "--grid wind_speed_mps: must be finite"),
    ("turbulence=gale" + SENTINEL, "--grid turbulence: must be one of none, light"),
    ("adaptive=maybe" + SENTINEL, "--grid adaptive: must be true or false"),
    ("window_length=10.5", "--grid window_length: must be an integer"),
    ("window_length=10:11:3", "--grid window_length: the range does not fall on integers"),
    ("wind_speed_mps=1:2", "--grid wind_speed_mps: a range is start:stop:count"),
    ("wind_speed_mps=1:2:0", "--grid wind_speed_mps: the count must be between"),
    ("wind_speed_mps=1,1", "--grid wind_speed_mps: values repeat"),
    ("wind_speed_mps=", "--grid wind_speed_mps: no value given"),
    ("wind_speed_mps", "--grid: expected NAME=VALUE"),
    ("tether_densty=1", "--grid tether_densty: unknown parameter name (did you mean "
                        "tether_density_kg_per_m?)"),
    (f"<{SENTINEL}>=1", "--grid: unknown parameter name"),
])
def test_bad_grids_name_the_option_and_parameter_never_the_value(grid: str,
                                                                  expected: str) -> None:
    with pytest.raises(SweepError) as info:
        spec_from_cli(scenario="paper", duration_s=10, grids=[grid], sets=[], seeds=1)
    assert str(info.value).startswith(expected)
    assert SENTINEL not in str(info.value)


def test_bad_spec_fields_are_named() -> None:
    def message(**kw) -> str:
        args = {"scenario": "paper", "duration_s": 10.0, "grids": [], "sets": [], "seeds": 1}
        with pytest.raises(SweepError) as info:
            spec_from_cli(**{**args, **kw})
        return str(info.value)

    assert message(scenario="nope").startswith("--scenario: must be one of paper")
    assert message(duration_s=-1.0).startswith("--duration:")
    assert message(seeds=0).startswith("--seeds:")
    assert message(sets=["noise_deg=" + SENTINEL]) == "--set noise_deg: must be between 0 and 10"
    assert message(grids=["noise_deg=1,2"], sets=["noise_deg=1"]).startswith(
        "--grid/--set noise_deg: given more than once")
    assert message(grids=["wind_dir_deg=1,2"], sets=["wind_dir_rad=1"]).startswith(
        "--grid/--set wind_dir_deg: given more than once")


# -- members and chunks ---------------------------------------------------------------------


def test_members_are_combinations_times_seeds_and_chunks_cover_each_once() -> None:
    spec = _spec(grids=(("tether_density_kg_per_m", (0.2, 1.0, 2.0)),
                        ("wind_speed_mps", (0.0, 4.0))), seeds=5, chunk_flights=7)
    assert spec.shape == (3, 2) and spec.n_flights == 30 and spec.n_chunks == 5
    covered = [m for i in range(spec.n_chunks) for m in spec.chunk(i)]
    assert covered == list(range(30))
    # the first grid varies slowest, seeds fastest
    assert spec.combination(0) == {"tether_density_kg_per_m": 0.2, "wind_speed_mps": 0.0}
    assert spec.combination(1) == {"tether_density_kg_per_m": 0.2, "wind_speed_mps": 4.0}
    assert spec.combination(5) == {"tether_density_kg_per_m": 2.0, "wind_speed_mps": 4.0}
    assert spec.member(13) == (2, 3)
    assert SweepSpec.from_dict(spec.to_dict()).validated() == spec


def test_automatic_chunks_depend_on_the_size_only() -> None:
    assert auto_chunk_flights(1) == 16
    assert auto_chunk_flights(1000) == 63
    assert auto_chunk_flights(100_000) == 250
    spec = _spec(grids=(("noise_deg", tuple(np.linspace(0, 1, 100))),), seeds=10)
    assert spec.chunk_flights == 63 and spec.n_chunks == 16


def test_chunks_fill_their_rows_once_with_the_engine_numbers() -> None:
    spec = _spec(grids=(("tether_density_kg_per_m", (0.2, 2.0)),),
                 sets=(("omega_max_radps", 3500.0),), seeds=2, chunk_flights=3)
    results = Results(spec)
    chunks = [run_chunk(spec.to_dict(), i) for i in range(spec.n_chunks)]
    for i in reversed(range(spec.n_chunks)):  # any order of arrival
        assert results.add(i, chunks[i])
    assert not results.add(0, chunks[1 % spec.n_chunks])  # a rerun of a chunk changes nothing
    table = results.table()
    assert len(table["seed"]) == 2 * spec.n_flights == 8
    assert list(table["control"]) == ["adaptive", "fixed"] * 4
    assert list(table["seed"]) == [0, 0, 1, 1, 0, 0, 1, 1]
    assert list(table["tether_density_kg_per_m"]) == [0.2] * 4 + [2.0] * 4
    # member 3: density 2, seed 1 -- the same numbers as flying it alone
    base = apply_changes(scenarios.get("paper"), {"omega_max_radps": 3500.0})
    alone = fly_metrics([apply_changes(base, {"tether_density_kg_per_m": 2.0})], [1], 6.0)
    for name in METRIC_COLUMNS:
        np.testing.assert_array_equal(table[name][6:8], alone[name], err_msg=name)
    assert table["final_mass_kg"][6] > table["final_mass_kg"][0]  # the heavier tether weighs more


def test_processes_give_the_numbers_of_one_process_to_the_last_bit() -> None:
    spec = _spec(grids=(("noise_deg", (0.5, 3.0)),), seeds=3, chunk_flights=2)
    one = run_local(spec, workers=1).table()
    seen: list[tuple[int, int]] = []
    two = run_local(spec, workers=2, progress=lambda d, t: seen.append((d, t))).table()
    assert set(one) == set(two)
    for name in one:
        np.testing.assert_array_equal(one[name], two[name], err_msg=name)
    assert sorted(seen)[-1] == (6, 6) and len(seen) == spec.n_chunks


def test_a_cancelled_sweep_stops_between_chunks() -> None:
    spec = _spec(seeds=3, chunk_flights=1)
    calls = []

    def cancelled() -> bool:
        calls.append(1)
        return len(calls) > 1

    with pytest.raises(RuntimeError, match="cancelled"):
        run_local(spec, workers=1, cancelled=cancelled)
    assert len(calls) == 2


# -- maps -------------------------------------------------------------------------------------


def _synthetic(spec: SweepSpec, rng: np.random.Generator) -> dict[str, np.ndarray]:
    """Metric columns made up for a map test: random RMS, fixed diverging where density is 2."""
    n = 2 * spec.n_flights
    table: dict[str, np.ndarray] = {name: rng.uniform(0.01, 1.0, n) for name in METRIC_COLUMNS}
    member = np.arange(n) // 2
    combo, seed = np.divmod(member, spec.seeds)
    density = np.asarray(spec.grids[0][1])[np.unravel_index(combo, spec.shape)[0]]
    fixed = np.arange(n) % 2 == 1
    # fixed gain diverges at density 2 in all seeds but seed 0, at density 1 in seed 0 only
    table["diverged"] = fixed & (((density == 2.0) & (seed > 0)) | ((density == 1.0) & (seed == 0)))
    table["rms_error_roll"][fixed & (density == 2.0) & (seed > 0)] = np.nan
    return table


def test_robustness_map_medians_ratio_boundary_and_spread() -> None:
    spec = _spec(grids=(("tether_density_kg_per_m", (0.2, 1.0, 2.0)),
                        ("wind_speed_mps", (0.0, 4.0)),
                        ("noise_deg", (0.5, 1.0))), seeds=3)
    table = _synthetic(spec, np.random.default_rng(1))
    m = robustness_map(table, spec, "wind_speed_mps", "tether_density_kg_per_m", "roll")
    assert {k: m["x"][k] for k in ("name", "values", "title")} == {
        "name": "wind_speed_mps", "values": [0.0, 4.0], "title": "Wind speed [m/s]"}
    assert m["y"]["values"] == [0.2, 1.0, 2.0]
    a = metric_cube(table, spec, "rms_error_roll", "adaptive")   # (3, 2, 2, 3)
    f = metric_cube(table, spec, "rms_error_roll", "fixed")
    for iy in range(3):
        for ix in range(2):
            cell_a, cell_f = a[iy, ix].ravel(), f[iy, ix].ravel()
            assert m["adaptive_rms"][iy][ix] == pytest.approx(np.median(cell_a))
            assert m["adaptive_spread"]["max"][iy][ix] == pytest.approx(cell_a.max())
            assert m["adaptive_spread"]["q25"][iy][ix] == pytest.approx(
                np.percentile(cell_a, 25))
            ratio = cell_f / cell_a
            assert m["ratio"][iy][ix] == pytest.approx(np.nanmedian(ratio))
            # the representative flight's adaptive RMS is the one nearest the median
            pick = m["member"][iy][ix]
            _, seed = spec.member(pick["member"])
            assert pick["seed"] == seed
            assert pick["params"]["tether_density_kg_per_m"] == spec.grids[0][1][iy]
            assert pick["params"]["wind_speed_mps"] == spec.grids[1][1][ix]
            rows = 2 * pick["member"]
            assert abs(table["rms_error_roll"][rows] - np.median(cell_a)) == pytest.approx(
                np.min(np.abs(cell_a - np.median(cell_a))))
    # diverged in 2 of 3 seeds at density 2 (> half: the failure boundary), 1 of 3 at density 1
    assert m["fixed_diverged_fraction"] == [[0.0, 0.0], [pytest.approx(1 / 3)] * 2,
                                            [pytest.approx(2 / 3)] * 2]
    assert m["fixed_fails"] == [[False, False], [False, False], [True, True]]
    assert np.isfinite(m["fixed_rms"][2][0])  # the median skips the diverged (NaN) flights


def test_robustness_map_on_one_axis_and_on_none() -> None:
    spec = _spec(grids=(("tether_density_kg_per_m", (0.2, 1.0, 2.0)),), seeds=3)
    table = _synthetic(spec, np.random.default_rng(2))
    one = robustness_map(table, spec, "tether_density_kg_per_m", None, "pitch")
    assert one["y"] is None and np.shape(one["adaptive_rms"]) == (1, 3)
    assert one["fixed_fails"] == [[False, False, True]]
    none = robustness_map(table, spec, None, None, "alt")
    assert np.shape(none["adaptive_rms"]) == (1, 1)
    assert none["adaptive_rms"][0][0] == pytest.approx(
        np.median(table["rms_error_alt"][0::2]))
    for kwargs, field in (({"x": "noise_deg"}, "x"), ({"y": "tether_density_kg_per_m"}, "x"),
                          ({"x": "tether_density_kg_per_m", "channel": "up"}, "channel")):
        with pytest.raises(SweepError, match=f"^{field}:"):
            robustness_map(table, spec, **kwargs)


def test_choices_and_booleans_fly_as_grids_and_write_to_parquet(tmp_path) -> None:
    from sim_core.sweep import read_parquet, write_outputs

    spec = _spec(grids=(("turbulence", ("none", "light")), ("estimator", ("rls", "kalman")),
                        ("dither_alt_m", (0.0, 0.05))), sets=(("adaptive", True),), seeds=1)
    results = run_local(spec, workers=1)
    paths = write_outputs(tmp_path, spec, results, wall_s=1.0, executor="test")
    table = read_parquet(paths["results"])
    assert list(table["turbulence"]) == ["none"] * 8 + ["light"] * 8
    assert list(table["estimator"][:8]) == ["rls"] * 4 + ["kalman"] * 4
    assert table["dither_alt_m"].dtype == np.float64
    # a member's two flights climb the same tether: their final masses nearly agree
    assert np.isfinite(table["rms_error_roll"]).all()
    np.testing.assert_allclose(table["final_mass_kg"][0::2], table["final_mass_kg"][1::2],
                               rtol=1e-3)


@pytest.mark.parametrize("axis", [-1, 0, 1])
def test_nanpercentile_equals_numpys_bit_for_bit(axis: int) -> None:
    rng = np.random.default_rng(3)
    values = rng.normal(size=(40, 9, 7)) * 10.0
    some = np.zeros(values.shape, dtype=bool)  # NaNs in the first rows along every axis only
    some[:10, :3, :2] = rng.random((10, 3, 2)) < 0.5
    values[some] = np.nan
    values[20, 5, 5] = np.inf
    values[21, :, :] = 1.0  # ties
    values[0, 0, :] = values[:, 1, 1] = values[2, :, 2] = np.nan  # all-NaN rows on each axis
    rows = np.moveaxis(values, axis, -1)
    assert (~np.isnan(rows).any(axis=-1)).any() and np.isnan(rows).all(axis=-1).any()
    for q in (0, 25, 50, 75, 100, 33.3):
        with np.errstate(all="ignore"), warnings.catch_warnings():
            warnings.simplefilter("ignore", RuntimeWarning)  # numpy's all-NaN warning
            expected = np.nanpercentile(values, q, axis=axis)
            got = nanpercentile(values, q, axis=axis)
        np.testing.assert_array_equal(got, expected)


def test_nanpercentile_keeps_numpys_dtype_and_its_one_dimensional_and_empty_cases() -> None:
    single = np.array([3.0, np.nan, 1.0, 2.0])
    assert nanpercentile(single, 50) == np.nanpercentile(single, 50) == 2.0
    float32 = np.array([[1.0, 2.5, np.nan], [4.0, 5.0, 6.5]], dtype=np.float32)
    got = nanpercentile(float32, 25)
    assert got.dtype == np.nanpercentile(float32, 25, axis=-1).dtype
    np.testing.assert_array_equal(got, np.nanpercentile(float32, 25, axis=-1))
    with np.errstate(all="ignore"), warnings.catch_warnings():
        warnings.simplefilter("ignore", RuntimeWarning)
        empty = np.empty((3, 0))
        np.testing.assert_array_equal(nanpercentile(empty, 50), np.nanpercentile(empty, 50,
                                                                                 axis=-1))
