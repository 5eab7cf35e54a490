"""Sweeps on a real Dask cluster: a ``dask scheduler`` and two ``dask worker`` processes on loopback.

The results equal the local run to the last bit, and a worker killed (SIGKILL) mid-sweep still
leaves every row exactly once.
"""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import threading
from collections.abc import Iterator
from pathlib import Path

import numpy as np
import pytest

from app.server import free_port
from sim_core.sweep import SweepSpec, run_dask, run_local

pytest.importorskip("distributed")

DASK = Path(sys.executable).with_name("dask")
ROOT = Path(__file__).resolve().parents[2]


def _spec(seeds: int, chunk_flights: int) -> SweepSpec:
    return SweepSpec(scenario="paper", duration_s=6.0,
                     grids=(("tether_density_kg_per_m", (0.2, 2.0)), ("noise_deg", (0.5, 3.0))),
                     sets=(("omega_max_radps", 3500.0),), seeds=seeds,
                     chunk_flights=chunk_flights).validated()


class Cluster:
    """A scheduler and two single-threaded workers (no nanny: a killed worker stays dead)."""

    def __init__(self, log_dir: Path) -> None:
        self.port = free_port()
        self.address = f"tcp://127.0.0.1:{self.port}"
        self.log_dir = log_dir
        self.procs: list[subprocess.Popen] = []
        env = {**os.environ, "OMP_NUM_THREADS": "1", "OPENBLAS_NUM_THREADS": "1"}
        self.scheduler = self._spawn("scheduler", [
            "scheduler", "--host", "127.0.0.1", "--port", str(self.port),
            "--no-dashboard", "--no-show"], env)
        self.workers = [self._spawn(f"worker{i}", [
            "worker", self.address, "--nthreads", "1", "--no-nanny", "--no-dashboard",
            "--host", "127.0.0.1", "--name", f"w{i}"], env) for i in range(2)]

    def _spawn(self, name: str, args: list[str], env: dict[str, str]) -> subprocess.Popen:
        out = (self.log_dir / f"{name}.log").open("wb")
        proc = subprocess.Popen([str(DASK), *args], stdout=out, stderr=subprocess.STDOUT,
                                cwd=ROOT, env=env)
        self.procs.append(proc)
        return proc

    def wait(self, n_workers: int, timeout_s: float = 60.0) -> None:
        from distributed import Client

        with Client(self.address, timeout=timeout_s) as client:
            client.wait_for_workers(n_workers, timeout=timeout_s)

    def processing(self, name: str) -> int:
        """Tasks the scheduler counts as running on worker ``name``."""
        from distributed import Client

        with Client(self.address, timeout=30) as client:
            workers = client.scheduler_info()["workers"]
            address = next(a for a, w in workers.items() if w["name"] == name)
            return len(client.processing()[address])

    def close(self) -> None:
        for proc in reversed(self.procs):
            if proc.poll() is None:
                proc.terminate()
        for proc in self.procs:
            try:
                proc.wait(10)
            except subprocess.TimeoutExpired:
                proc.kill()
                proc.wait()


@pytest.fixture
def cluster(tmp_path: Path) -> Iterator[Cluster]:
    if not DASK.exists():
        pytest.skip(f"{DASK} is not installed")
    c = Cluster(tmp_path)
    try:
        c.wait(2)
        yield c
    except Exception:
        for log in sorted(tmp_path.glob("*.log")):
            print(log.name, log.read_text(errors="replace")[-3000:])
        raise
    finally:
        c.close()


def _assert_tables_equal(a: dict[str, np.ndarray], b: dict[str, np.ndarray]) -> None:
    assert list(a) == list(b)
    for name in a:
        np.testing.assert_array_equal(a[name], b[name], err_msg=name)


def test_dask_equals_local_to_the_last_bit_and_survives_a_killed_worker(
        cluster: Cluster) -> None:
    spec = _spec(seeds=3, chunk_flights=2)  # 12 flights in 6 chunks
    local = run_local(spec, workers=1).table()
    _assert_tables_equal(run_dask(spec, cluster.address).table(), local)

    # A longer sweep; one worker is killed while it holds chunks. It is stopped (SIGSTOP) before
    # the sweep starts, so whatever the engine's speed its chunks cannot finish before the kill.
    spec = _spec(seeds=6, chunk_flights=2)  # 24 flights in 12 chunks
    local = run_local(spec, workers=1).table()
    first_chunk = threading.Event()
    progress: list[int] = []

    def on_progress(done: int, total: int) -> None:
        progress.append(done)
        first_chunk.set()

    outcome: dict[str, object] = {}

    def sweep() -> None:
        try:
            outcome["table"] = run_dask(spec, cluster.address, progress=on_progress).table()
        except BaseException as exc:  # reported by the main thread
            outcome["error"] = exc

    victim = cluster.workers[0]
    victim.send_signal(signal.SIGSTOP)
    thread = threading.Thread(target=sweep)
    thread.start()
    try:
        assert first_chunk.wait(120), "no chunk finished"
        held = cluster.processing("w0")
        done_at_kill = progress[-1]
    finally:
        victim.send_signal(signal.SIGKILL)
    victim.wait(10)
    thread.join(300)
    assert not thread.is_alive()
    assert "error" not in outcome, outcome.get("error")
    assert held > 0, "the killed worker held no chunk"
    assert done_at_kill < spec.n_flights, "the sweep ended before the worker was killed"
    assert victim.returncode == -signal.SIGKILL
    table = outcome["table"]
    assert isinstance(table, dict)
    # every (combination, seed, control) exactly once, with the local numbers
    keys = list(zip(table["tether_density_kg_per_m"], table["noise_deg"], table["seed"],
                    table["control"], strict=True))
    assert len(keys) == len(set(keys)) == 2 * spec.n_flights
    _assert_tables_equal(table, local)
    # progress counted every chunk once
    assert progress[-1] == spec.n_flights and len(progress) == spec.n_chunks
