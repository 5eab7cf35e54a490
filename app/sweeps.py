"""The dashboard's sweep manager: one sweep at a time, in a process of its own, capped.

A sweep started from the dashboard runs in a separate process (``spawn``: the server runs
threads), niced and on one core, so the 50 Hz loop keeps its thread, its process and its rate. The
child flies the chunks with :func:`sim_core.sweep.run_local` and reports progress through a pipe;
the server's event loop polls the pipe without ever blocking and publishes each step as a
``sweep`` message on the websocket (through the hub's ``publish``). Cancel terminates the child.

Finished sweeps live in :attr:`SweepManager.root`, one directory each (``results.parquet``,
``sweep.json``): ``TETHERLAB_SWEEP_DIR`` if set, else a temporary directory of this server. They
are listed, mapped and downloaded by id.
"""

from __future__ import annotations

import asyncio
import atexit
import contextlib
import json
import logging
import math
import multiprocessing
import os
import re
import shutil
import tempfile
import threading
import time
from collections.abc import Callable, Mapping, Sequence
from multiprocessing.connection import Connection
from pathlib import Path
from typing import Any

import numpy as np

from sim_core import scenarios
from sim_core import sweep as sweeps_core
from sim_core.params import SPEC, SimConfig, flat_params

log = logging.getLogger(__name__)

#: Flights one dashboard sweep may fly (each adaptive and fixed gain): a sweep is a lesson's
#: question, and the command line (``tetherlab sweep``, or Dask) is there for more.
MAX_FLIGHTS: int = 2000
#: Longest flight of a dashboard sweep.
MAX_DURATION_S: float = 120.0
#: How often the server looks at the child's pipe.
POLL_S: float = 0.1
#: Niceness added to the child: the live loop goes first on a busy machine (on an idle one the
#: child still has a core to itself).
CHILD_NICE: int = 19
#: What a sweep id looks like (ids come back in URLs).
ID_PATTERN = re.compile(r"[0-9]{8}T[0-9]{6}-[0-9]{3}")
#: Environment variable naming the directory of finished sweeps.
ROOT_ENV = "TETHERLAB_SWEEP_DIR"

Publish = Callable[[str, dict[str, Any]], None]


class SweepBusyError(RuntimeError):
    """A sweep is already running (one at a time)."""


class SweepNotFoundError(LookupError):
    """No finished sweep has this id."""


def _child(spec_dict: dict[str, Any], out: str, conn: Connection) -> None:
    """The sweep's process: fly, write the results, report over ``conn``."""
    with contextlib.suppress(OSError):
        os.nice(CHILD_NICE)
    try:
        spec = sweeps_core.SweepSpec.from_dict(spec_dict).validated()
        t0 = time.perf_counter()
        results = sweeps_core.run_local(
            spec, workers=1, progress=lambda done, total: conn.send(("progress", done, total)))
        wall = time.perf_counter() - t0
        sweeps_core.write_outputs(Path(out), spec, results, wall_s=wall,
                                  executor="dashboard, 1 process")
        conn.send(("done", wall))
    except Exception as exc:  # reported to the page; the traceback stays in the server log
        log.exception("sweep failed")
        conn.send(("failed", f"{type(exc).__name__}: {exc}"[:300]))
    finally:
        conn.close()


def api_message(text: str) -> str:
    """A sweep error (named as on the command line) named as in this API's body."""
    for option, field in (("--grid/--set ", "axes."), ("--grid ", "axes."), ("--set ", "sets."),
                          ("axes ", "axes."), ("sets ", "sets."), ("--seeds", "seeds"),
                          ("--duration", "duration_s")):
        if text.startswith(option):
            return field + text[len(option):]
    return text


def _axis_values(axis: Mapping[str, Any]) -> tuple[Any, ...]:
    """An axis's values: listed, or ``count`` evenly from ``start`` to ``stop``."""
    name = axis["name"]
    ranged = [axis.get(k) for k in ("start", "stop", "count")]
    if axis.get("values") is not None:
        if any(v is not None for v in ranged):
            raise ValueError(f"axes.{name}: give values or start, stop and count")
        return tuple(axis["values"])
    start, stop, count = ranged
    if start is None or stop is None or count is None:
        raise ValueError(f"axes.{name}: give values or start, stop and count")
    if not (math.isfinite(start) and math.isfinite(stop)):
        raise ValueError(f"axes.{name}: must be finite")
    values = tuple(float(v) for v in np.linspace(start, stop, count))
    if name in SPEC and SPEC[name].kind == "integer":
        return tuple(round(v) for v in values)
    return values


def spec_from_live(config: SimConfig, preset: str, *, axes: Sequence[Mapping[str, Any]],
                   seeds: int, duration_s: float,
                   sets: Mapping[str, Any] | None = None) -> tuple[sweeps_core.SweepSpec,
                                                                 dict[str, Any]]:
    """The sweep the dashboard asks for, from the live flight.

    Its base is the live preset, plus every live parameter that differs from it, plus ``sets``;
    the axes (``{"name", "values"}`` or ``{"name", "start", "stop", "count"}``) go on top.

    Returns
    -------
    spec : SweepSpec
        Not yet validated (:meth:`SweepManager.start` does it).
    live : dict
        The live flat parameters (to load a cell's flight later).

    Raises
    ------
    ValueError
        ``"axes.<name>: ..."`` or ``"sets.<name>: ..."``, never echoing a value.
    """
    live = flat_params(config)
    scenario = flat_params(scenarios.get(preset))
    names = [sweeps_core.check_name("axes", axis["name"]) for axis in axes]
    if len(set(names)) != len(names):
        raise ValueError("axes: the two axes must differ")
    fixed = {name: value for name, value in live.items()
             if name in SPEC and value != scenario[name] and name not in names}
    for name, value in (sets or {}).items():
        sweeps_core.check_value("sets", sweeps_core.check_name("sets", name), value)
        fixed[name] = value
    spec = sweeps_core.SweepSpec(
        scenario=preset, duration_s=duration_s,
        grids=tuple((axis["name"], _axis_values(axis)) for axis in axes),
        sets=tuple((k, v) for k, v in fixed.items() if k not in names), seeds=seeds)
    return spec, live


class SweepManager:
    """Start, follow, cancel and list the dashboard's sweeps.

    Parameters
    ----------
    publish : callable
        ``publish(kind, message)``: the hub's, called on the event loop's thread.
    root : pathlib.Path, optional
        Where finished sweeps are kept (default: ``TETHERLAB_SWEEP_DIR`` or a temporary
        directory).
    max_flights : int
        The cap on a sweep's flights.
    """

    def __init__(self, publish: Publish, *, root: Path | None = None,
                 max_flights: int = MAX_FLIGHTS) -> None:
        self._publish = publish
        configured = root or (Path(os.environ[ROOT_ENV]) if os.environ.get(ROOT_ENV) else None)
        self._root = configured
        self.max_flights = max_flights
        self._current: dict[str, Any] | None = None
        self._process: multiprocessing.process.BaseProcess | None = None
        self._conn: Connection | None = None
        self._task: asyncio.Task[None] | None = None
        self._serial = 0

    @property
    def root(self) -> Path:
        """The directory of finished sweeps (a temporary one, made on the first sweep and removed
        when the server exits, unless configured)."""
        if self._root is None:
            self._root = Path(tempfile.mkdtemp(prefix="tetherlab-sweeps-"))
            atexit.register(shutil.rmtree, self._root, True)
        self._root.mkdir(parents=True, exist_ok=True)
        return self._root

    # -- starting and stopping ----------------------------------------------------------------
    def check(self, spec: sweeps_core.SweepSpec) -> sweeps_core.SweepSpec:
        """``spec`` validated and within the dashboard's limits (``ValueError`` naming why)."""
        spec = spec.validated()
        if spec.n_flights > self.max_flights:
            raise ValueError(f"seeds: {spec.n_flights} flights is more than the "
                             f"{self.max_flights} a dashboard sweep may fly (fewer values or "
                             "seeds, or tetherlab sweep)")
        if spec.duration_s > MAX_DURATION_S:
            raise ValueError(f"duration_s: must be at most {MAX_DURATION_S:g} s")
        if len(spec.grids) > 2:
            raise ValueError("axes: at most two")
        return spec

    def start(self, spec: sweeps_core.SweepSpec,
              live: dict[str, Any] | None = None) -> dict[str, Any]:
        """Start ``spec`` in its own process; the running sweep's status.

        Raises
        ------
        SweepBusyError
            While another sweep runs.
        ValueError
            ``"<field>: <reason>"`` for a spec that cannot run here.
        """
        if self.running:
            raise SweepBusyError("sweep: one is running already (cancel it or wait)")
        spec = self.check(spec)
        self._serial = (self._serial + 1) % 1000
        sweep_id = time.strftime("%Y%m%dT%H%M%S", time.gmtime()) + f"-{self._serial:03d}"
        out = self.root / sweep_id
        out.mkdir()
        (out / "dashboard.json").write_text(json.dumps({"live": live or {}}), encoding="utf-8")
        ctx = multiprocessing.get_context("spawn")
        receive, send = ctx.Pipe(duplex=False)
        process = ctx.Process(target=_child, args=(spec.to_dict(), str(out), send),
                              name=f"tetherlab-sweep-{sweep_id}", daemon=True)
        process.start()
        send.close()  # the child holds the only writing end: its exit ends the pipe
        self._process, self._conn = process, receive
        self._current = {"id": sweep_id, "state": "running", "done": 0,
                         "total": spec.n_flights, "duration_s": spec.duration_s,
                         "started": time.time(), "elapsed_s": 0.0, "error": None,
                         "spec": spec.to_dict()}
        self._task = asyncio.get_running_loop().create_task(self._follow(), name="sweep")
        log.info("sweep %s started: %d flights", sweep_id, spec.n_flights)
        self._announce()
        return self.status()

    def cancel(self) -> dict[str, Any]:
        """Stop the running sweep (its directory goes); the status after it."""
        if not self.running:
            raise SweepNotFoundError("sweep: none is running")
        self._finish("cancelled", None)
        return self.status()

    async def close(self) -> None:
        """Stop any running sweep and the task following it."""
        if self.running:
            self._finish("cancelled", None)
        task, self._task = self._task, None
        if task is not None:
            task.cancel()
            with contextlib.suppress(asyncio.CancelledError):
                await task

    @property
    def running(self) -> bool:
        """True while a sweep flies."""
        return self._current is not None and self._current["state"] == "running"

    # -- following ----------------------------------------------------------------------------
    async def _follow(self) -> None:
        """Poll the child's pipe (never blocking the loop) until it reports its end."""
        try:
            while self.running:
                self._drain()
                if self.running:
                    await asyncio.sleep(POLL_S)
        except Exception:
            log.exception("following the sweep failed")
            self._finish("failed", "server: lost the sweep process")

    def _drain(self) -> None:
        conn, current = self._conn, self._current
        if conn is None or current is None:
            return
        progressed = False
        try:
            while conn.poll(0):
                message = conn.recv()
                if message[0] == "progress":
                    current["done"], progressed = int(message[1]), True
                elif message[0] == "done":
                    self._finish("done", None)
                    return
                else:
                    self._finish("failed", str(message[1]))
                    return
        except (EOFError, OSError):
            self._finish("failed", "sweep: the process ended without results")
            return
        if progressed:
            self._announce()

    def _finish(self, state: str, error: str | None) -> None:
        current, process, conn = self._current, self._process, self._conn
        self._process = self._conn = None
        if process is not None:
            if process.is_alive():
                process.terminate()
            # Reaped off the loop's thread: the live stream never waits for a child to exit.
            threading.Thread(target=process.join, name="sweep-reaper", daemon=True).start()
        if conn is not None:
            conn.close()
        if current is None:
            return
        current["state"], current["error"] = state, error
        current["elapsed_s"] = time.time() - current["started"]
        if state != "done":
            shutil.rmtree(self.root / current["id"], ignore_errors=True)
        log.info("sweep %s %s", current["id"], state)
        self._announce()

    def _announce(self) -> None:
        try:
            self._publish("sweep", {"type": "sweep", "sweep": self.status()})
        except Exception:  # the page learns from the next message; the sweep goes on
            log.exception("publishing the sweep's progress failed")

    # -- reading ------------------------------------------------------------------------------
    def status(self) -> dict[str, Any]:
        """The current (or last) sweep: id, state, flights done of total, elapsed, error."""
        if self._current is None:
            return {"id": None, "state": "idle", "done": 0, "total": 0, "elapsed_s": 0.0,
                    "error": None, "max_flights": self.max_flights}
        current = dict(self._current)
        if current["state"] == "running":
            current["elapsed_s"] = time.time() - current["started"]
        current.pop("started", None)
        return {**current, "max_flights": self.max_flights}

    def _dir(self, sweep_id: str) -> Path:
        if self._root is None or not ID_PATTERN.fullmatch(sweep_id):
            raise SweepNotFoundError("id: no such sweep")
        path = self._root / sweep_id
        if not (path / "results.parquet").is_file() or not (path / "sweep.json").is_file():
            raise SweepNotFoundError("id: no such sweep")
        return path

    def record(self, sweep_id: str) -> dict[str, Any]:
        """A finished sweep's ``sweep.json`` with its id and the live params it started from."""
        path = self._dir(sweep_id)
        record = json.loads((path / "sweep.json").read_text(encoding="utf-8"))
        extra = path / "dashboard.json"
        live = json.loads(extra.read_text(encoding="utf-8"))["live"] if extra.is_file() else {}
        return {"id": sweep_id, "spec": record["spec"], "flights": record["flights"],
                "wall_time_s": record["wall_time_s"],
                "flight_s_per_s": record["flight_s_per_s"], "live": live,
                "parquet": f"/api/sweeps/{sweep_id}/results.parquet"}

    def finished(self) -> list[dict[str, Any]]:
        """Every finished sweep, newest first."""
        out: list[dict[str, Any]] = []
        if self._root is None or not self._root.is_dir():
            return out
        for path in sorted(self._root.iterdir(), reverse=True):
            with contextlib.suppress(SweepNotFoundError, OSError, ValueError, KeyError):
                out.append(self.record(path.name))
        return out

    def parquet(self, sweep_id: str) -> Path:
        """The results file of a finished sweep."""
        return self._dir(sweep_id) / "results.parquet"

    def map(self, sweep_id: str, x: str | None, y: str | None,
            channel: str) -> dict[str, Any]:
        """The robustness map of a finished sweep (see :func:`sim_core.sweep.robustness_map`)."""
        path = self._dir(sweep_id)
        spec = sweeps_core.SweepSpec.from_dict(
            json.loads((path / "sweep.json").read_text(encoding="utf-8"))["spec"])
        table = sweeps_core.read_parquet(path / "results.parquet")
        if x is None and y is None:
            x, y = sweeps_core.default_axes(spec)
        return {"id": sweep_id, **sweeps_core.robustness_map(table, spec, x, y, channel)}
