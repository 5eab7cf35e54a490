"""A recording's run description comes back as it was written: every valid seed, zero (the
default seed of the lab and of most lessons) included, and no negative or non-integer one."""

from __future__ import annotations

import pytest

from sim_core import SimConfig, Simulation
from sim_core.params import flat_params
from sim_core.recording import read_run, write_parquet


def _write(path, seed: object) -> None:
    sim = Simulation(SimConfig(), seed=0)
    rows = sim.run(3)
    write_parquet(path, sim.field_names, rows, sim.schema(),
                  {"scenario": "paper", "seed": seed, "params": flat_params(SimConfig())})


@pytest.mark.parametrize("seed", [0, 1, 2**31])
def test_a_valid_recorded_seed_is_read_back(tmp_path, seed: int) -> None:
    path = tmp_path / "t.parquet"
    _write(path, seed)
    run = read_run(path)
    assert run is not None and run["seed"] == seed and run["scenario"] == "paper"


@pytest.mark.parametrize("seed", [-1, 1.5, True, "0"])
def test_an_invalid_recorded_seed_is_read_as_unknown(tmp_path, seed: object) -> None:
    path = tmp_path / "t.parquet"
    _write(path, seed)
    run = read_run(path)
    assert run is not None and run["seed"] is None
