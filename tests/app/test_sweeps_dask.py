"""The dashboard's sweeps on a Dask cluster: with ``TETHERLAB_DASK_SCHEDULER`` set, a sweep started
through ``POST /api/sweeps`` on the real server runs as tasks of that scheduler (a ``dask
scheduler`` and two ``dask worker`` processes on loopback), its record names the scheduler as
executor, and its numbers equal the same sweep flown here. A malformed address refuses sweeps,
naming the variable, and runs none elsewhere."""

from __future__ import annotations

import importlib.util
import json
from collections.abc import Callable, Iterator
from contextlib import AbstractContextManager as ContextManager
from pathlib import Path

import numpy as np
import pytest

from app.sweeps import SCHEDULER_ENV, SweepManager
from sim_core.sweep import SweepSpec, read_parquet, run_local

pytest.importorskip("distributed")

TOKEN = "sweep-dask-token-0123456789"
AUTH = {"Authorization": f"Bearer {TOKEN}"}


def _load(path: Path, name: str):
    spec = importlib.util.spec_from_file_location(name, path)
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


# The cluster of the engine's own Dask test (a scheduler and two single-threaded workers) and the
# request helpers of the sweeps API test, not copies of them.
_TESTS = Path(__file__).resolve().parents[1]
_dask = _load(_TESTS / "sim_core" / "test_sweep_dask.py", "_sweep_dask_cluster")
_api = _load(_TESTS / "app" / "test_sweeps_api.py", "_sweeps_api_helpers")
call, wait_state, SMALL = _api.call, _api.wait_state, _api.SMALL


@pytest.fixture(scope="module")
def cluster(tmp_path_factory: pytest.TempPathFactory) -> Iterator:
    if not _dask.DASK.exists():
        pytest.skip(f"{_dask.DASK} is not installed")
    log_dir = tmp_path_factory.mktemp("dask")
    c = _dask.Cluster(log_dir)
    try:
        c.wait(2)
        yield c
    except Exception:
        for log in sorted(log_dir.glob("*.log")):
            print(log.name, log.read_text(errors="replace")[-3000:])
        raise
    finally:
        c.close()


def _prefix_states(address: str) -> dict[str, int]:
    """How many of the scheduler's tasks keyed ``tetherlab-sweep-...`` entered each state."""
    from distributed import Client

    def counts(dask_scheduler) -> dict[str, int]:
        prefix = dask_scheduler.task_prefixes.get("tetherlab-sweep")
        return dict(prefix.state_counts) if prefix is not None else {}

    with Client(address, timeout=30) as client:
        return client.run_on_scheduler(counts)


def test_a_dashboard_sweep_runs_on_the_configured_dask_cluster(
        serve: Callable[..., ContextManager[str]], cluster,
        tmp_path_factory: pytest.TempPathFactory) -> None:
    store = tmp_path_factory.mktemp("sweeps") / "store"
    env = {"TETHERLAB_TOKEN": TOKEN, "TETHERLAB_VISER": "0", "TETHERLAB_AUTOSTART": "0",
           "TETHERLAB_SWEEP_DIR": str(store), SCHEDULER_ENV: cluster.address}
    assert _prefix_states(cluster.address).get("memory", 0) == 0
    with serve("sweeps_dask", env, startup_s=120.0) as base:
        status, started = call(base, "POST", "/api/sweeps", SMALL, AUTH)
        assert status == 202, started
        final = wait_state(base, {"done", "failed", "cancelled"}, timeout_s=240.0)
        assert final["current"]["state"] == "done", final["current"]
        assert final["current"]["done"] == 4 == final["current"]["total"]
        # The dashboard's list says where it ran.
        status, listed = call(base, "GET", "/api/sweeps", None, AUTH)
        assert status == 200
        assert [s["executor"] for s in listed["sweeps"]] == [f"dask {cluster.address}"]

    record = json.loads((store / started["id"] / "sweep.json").read_text(encoding="utf-8"))
    assert record["executor"] == f"dask {cluster.address}"
    # The scheduler ran every chunk: each task entered memory on a worker.
    assert _prefix_states(cluster.address).get("memory", 0) == record["chunks"] >= 1

    spec = SweepSpec.from_dict(record["spec"]).validated()
    local = run_local(spec, workers=1).table()
    table = read_parquet(store / started["id"] / "results.parquet")
    assert list(table) == list(local)
    for name in local:
        np.testing.assert_array_equal(table[name], local[name], err_msg=name)


@pytest.mark.parametrize("address", ["scheduler:8786", "tcp://host/path", "tcp:// spaced"])
def test_a_malformed_scheduler_address_refuses_sweeps_naming_the_variable(
        tmp_path: Path, address: str) -> None:
    manager = SweepManager(lambda kind, message: None, root=tmp_path, scheduler=address)
    spec = SweepSpec(scenario="paper", duration_s=2.0, grids=(), sets=(), seeds=1)
    with pytest.raises(ValueError, match=f"^{SCHEDULER_ENV}: must be an address") as err:
        manager.start(spec)
    assert address not in str(err.value)
    assert not manager.running and list(tmp_path.iterdir()) == []


def test_without_a_scheduler_the_dashboard_flies_its_sweeps_itself(
        monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.delenv(SCHEDULER_ENV, raising=False)
    assert SweepManager(lambda kind, message: None).executor == "dashboard, 1 process"
    monkeypatch.setenv(SCHEDULER_ENV, "tcp://10.0.0.5:8786")
    assert SweepManager(lambda kind, message: None).executor == "dask tcp://10.0.0.5:8786"
