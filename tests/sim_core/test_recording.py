"""Recordings: a flight's columns, its DataFrame, and telemetry.parquet read back bit for bit."""

from __future__ import annotations

import dataclasses
import io

import numpy as np
import pandas as pd
import pyarrow as pa
import pyarrow.parquet as pq
import pytest

from sim_core import Simulation, lessons, scenarios, to_dataframe
from sim_core.params import apply_changes, flat_params
from sim_core.recording import fly, read_parquet, read_run, run_config, write_parquet


@pytest.fixture(scope="module")
def recorded() -> tuple[tuple[str, ...], np.ndarray, list[dict[str, str]]]:
    """Five seconds of the estimator-race flight (an adaptive twin), with a NaN and an inf."""
    sim = Simulation(dataclasses.replace(scenarios.get("estimator-race"), twin=True), seed=3)
    rows = sim.run(250)
    rows[7, 5] = np.nan
    rows[8, 6] = -np.inf
    return sim.field_names, rows, sim.schema()


def test_parquet_round_trip_is_bit_for_bit(tmp_path, recorded) -> None:
    names, rows, fields = recorded
    path = tmp_path / "telemetry.parquet"
    write_parquet(path, names, rows, fields)
    names2, rows2, fields2 = read_parquet(path)
    assert names2 == tuple(names)
    assert rows2.dtype == np.float64
    assert rows2.tobytes() == rows.tobytes()  # NaN, inf and every last bit
    assert fields2 == fields
    # A file object reads the same.
    buffer = io.BytesIO(path.read_bytes())
    assert read_parquet(buffer)[1].tobytes() == rows.tobytes()


def test_each_field_carries_its_unit_and_meaning(tmp_path, recorded) -> None:
    names, rows, fields = recorded
    path = tmp_path / "telemetry.parquet"
    write_parquet(path, names, rows, fields)
    schema = pq.read_schema(path)
    assert schema.names == list(names)
    for field, meta in zip(schema, fields, strict=True):
        assert field.type == pa.float64()
        assert field.metadata == {b"unit": meta["unit"].encode(),
                                  b"meaning": meta["meaning"].encode()}
    assert schema.field("twin_M_roll").metadata[b"meaning"].startswith(
        b"twin (adaptive, kalman, arx4)")
    assert schema.field("roll").metadata[b"unit"] == b"rad"


def test_pandas_and_pyarrow_read_the_file_as_it_is(tmp_path, recorded) -> None:
    names, rows, fields = recorded
    path = tmp_path / "telemetry.parquet"
    write_parquet(path, names, rows, fields)
    df = pd.read_parquet(path)
    assert list(df.columns) == list(names)
    assert (df.dtypes == np.float64).all()
    np.testing.assert_array_equal(df.to_numpy(), rows)
    table = pq.read_table(path)
    np.testing.assert_array_equal(table.column("t_s").to_numpy(), rows[:, 0])


def test_write_refuses_rows_and_fields_that_do_not_match(tmp_path, recorded) -> None:
    names, rows, fields = recorded
    path = tmp_path / "x.parquet"
    with pytest.raises(ValueError, match=r"^rows_2d: "):
        write_parquet(path, names, rows[:, :-1], fields)
    with pytest.raises(ValueError, match=r"^fields_meta: "):
        write_parquet(path, names, rows, fields[::-1])
    with pytest.raises(ValueError, match=r"^names: must include t_s$"):
        write_parquet(path, names[1:], rows[:, 1:], fields[1:])
    assert not path.exists()


SECRET = "s3cret-column-content"


def _write_table(path, columns: dict) -> None:
    pq.write_table(pa.table(columns), path)


@pytest.mark.parametrize(("make", "reason"), [
    (lambda p: p.write_bytes(SECRET.encode() * 10), "not a readable Parquet file"),
    (lambda p: _write_table(p, {SECRET: [1.0, 2.0]}), "no t_s column"),
    (lambda p: _write_table(p, {"t_s": [0.0, 0.02], "roll": [SECRET, SECRET]}),
     "column 1 is not numeric"),
    (lambda p: _write_table(p, {"t_s": [0.04, 0.02], "roll": [0.0, 1.0]}),
     "t_s must be finite and non-decreasing"),
    (lambda p: _write_table(p, {"t_s": [0.0, np.nan]}), "t_s must be finite"),
])
def test_read_refuses_what_is_not_telemetry_without_echoing_it(tmp_path, make, reason) -> None:
    path = tmp_path / f"{SECRET}.parquet"
    make(path)
    with pytest.raises(ValueError) as info:
        read_parquet(path)
    message = str(info.value)
    assert message.startswith("telemetry.parquet: ") and reason in message
    assert SECRET not in message


def test_a_foreign_numeric_file_reads_with_units_from_the_schema(tmp_path) -> None:
    # Written by another tool without field metadata: the schema's units fill in, integers cast.
    path = tmp_path / "other.parquet"
    _write_table(path, {"t_s": [0.0, 0.02], "fault": pa.array([0, 2], pa.int32()),
                        "extra": [1.5, 2.5]})
    names, rows, fields = read_parquet(path)
    assert names == ("t_s", "fault", "extra")
    np.testing.assert_array_equal(rows, [[0.0, 0.0, 1.5], [0.02, 2.0, 2.5]])
    assert fields[0]["unit"] == "s" and fields[1]["unit"] == "bits"
    assert fields[2] == {"name": "extra", "unit": "", "meaning": ""}


def test_fly_is_the_live_simulation_with_its_twin() -> None:
    columns = fly("heavy-tether", seed=2, duration_s=3.0)
    sim = Simulation(dataclasses.replace(scenarios.get("heavy-tether"), twin=True), seed=2)
    rows = sim.run(150)
    assert tuple(columns) == sim.field_names
    np.testing.assert_array_equal(np.column_stack(list(columns.values())), rows)


def test_fly_takes_a_lessons_seed_and_duration() -> None:
    lesson = dataclasses.replace(lessons.get("paper"), seed=4, duration_s=1.0)
    columns = fly(lesson)
    assert len(columns["t_s"]) == 50
    assert np.array_equal(columns["roll_meas"], fly("paper", seed=4, duration_s=1.0)["roll_meas"])
    assert not np.array_equal(columns["roll_meas"],
                              fly("paper", seed=0, duration_s=1.0)["roll_meas"])
    with pytest.raises(KeyError, match="choose one of"):
        fly("nowhere")
    with pytest.raises(ValueError, match=r"^duration_s: "):
        fly("paper", duration_s=-1.0)
    with pytest.raises(ValueError, match=r"^seed: "):
        fly("paper", seed=-1)
    with pytest.raises(ValueError, match=r"^duration_s: "):
        fly(scenarios.get("paper"))  # a config has no duration of its own


def test_to_dataframe_from_columns_rows_and_a_simulation() -> None:
    columns = fly("paper", duration_s=1.0)
    df = to_dataframe(columns)
    assert list(df.columns) == list(columns) and len(df) == 50
    assert df.attrs["units"]["roll"] == "rad" and df.attrs["units"]["twin_mass_kg"] == "kg"
    indexed = to_dataframe(columns, time_index=True)
    assert indexed.index.name == "t_s" and "t_s" not in indexed.columns
    np.testing.assert_array_equal(indexed["roll"].to_numpy(), columns["roll"])

    names = tuple(columns)
    rows = np.column_stack(list(columns.values()))
    pd.testing.assert_frame_equal(to_dataframe(names, rows), df)

    sim = Simulation(dataclasses.replace(scenarios.get("paper"), twin=True), seed=0)
    from_sim = to_dataframe(sim, duration_s=1.0)
    pd.testing.assert_frame_equal(from_sim, df)
    assert from_sim.attrs["meanings"]["twin_roll"].startswith("twin (fixed gain)")
    with pytest.raises(ValueError, match=r"^duration_s: "):
        to_dataframe(sim)
    with pytest.raises(ValueError, match=r"^rows: "):
        to_dataframe(names, rows[:, 1:])


def test_the_run_travels_with_the_file_and_is_checked_on_the_way_back(tmp_path) -> None:
    config = apply_changes(scenarios.get("heavy-tether"), {"wind_speed_mps": 3.0})
    sim = Simulation(config, seed=4)
    rows = sim.run(5)
    run = {"scenario": "heavy-tether", "seed": 4, "params": flat_params(config)}
    path = tmp_path / "t.parquet"
    write_parquet(path, sim.field_names, rows, sim.schema(), run)
    assert read_run(path) == {"scenario": "heavy-tether", "seed": 4,
                              "params": flat_params(config)}
    assert run_config(read_run(path)) == config  # the recorded flight's configuration again
    # Without a run, or with one that does not validate, nothing is read (never a half-run).
    write_parquet(path, sim.field_names, rows, sim.schema())
    assert read_run(path) is None
    for bad in ({**run, "params": {**run["params"], "tether_density_kg_per_m": -1.0}},
                {**run, "params": {"no_such_parameter": 1.0}}, {"scenario": "paper"}):
        write_parquet(path, sim.field_names, rows, sim.schema(), bad)
        assert read_run(path) is None, bad
    write_parquet(path, sim.field_names, rows, sim.schema(),
                  {**run, "scenario": "not-a-preset", "seed": -2})
    got = read_run(path)
    assert got is not None and got["scenario"] is None and got["seed"] is None
