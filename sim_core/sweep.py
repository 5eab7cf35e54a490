"""Parameter sweeps: grids of parameters times seeds, flown in chunks by the batch engine.

A sweep is a :class:`SweepSpec`: a scenario, a duration, grids (each flat parameter with its list
of values), fixed settings (``--set``) and a number of seeds. Every combination of the grid values
(the first grid varies slowest) is flown with seeds ``0 .. K-1``; one (combination, seed) is a
*member*, and :func:`sim_core.batch.fly_metrics` flies each member twice, adaptive and fixed gain
on identical disturbances. A *flight* below is one member with its fixed-gain twin, as in the
engine's flight-seconds per second.

Members are cut into chunks of :attr:`SweepSpec.chunk_size` consecutive members. A chunk is a
pure function of the spec and its index (:func:`run_chunk`), and results are assembled by chunk
index into preallocated columns, so

* the in-process run (:func:`run_local`, one process per core) and a run on a Dask cluster
  (:func:`run_dask`) give the same numbers to the last bit: the same chunks meet the same code;
* a chunk that Dask runs twice (its worker was killed mid-sweep) still fills its rows once;
* memory stays flat in the number of flights: only the metric columns are kept.

The command line syntax (``tetherlab sweep``) is parsed here too (:func:`parse_grid`,
:func:`parse_set`), with errors that name the option and the parameter but never repeat a value.
"""

from __future__ import annotations

import concurrent.futures
import difflib
import hashlib
import json
import logging
import math
import multiprocessing
import os
import re
import threading
import time
import warnings
from collections.abc import Callable, Iterable, Mapping, Sequence
from dataclasses import dataclass, field, replace
from importlib import metadata
from pathlib import Path
from typing import Any

import numpy as np

from . import scenarios
from .batch import CONTROLS, metric_names
from .params import DEGREE_ALIASES, SPEC, SimConfig, apply_changes, climb_limit_m

log = logging.getLogger(__name__)

#: The engine's metric columns, in the order they are written (besides ``member`` and ``control``).
METRIC_COLUMNS: tuple[str, ...] = metric_names()
#: Members per chunk at most unless the spec says otherwise: large enough that the vectorised
#: engine runs near its best speed, small enough that a lost Dask worker costs little to redo.
DEFAULT_CHUNK_FLIGHTS: int = 250
#: Members per chunk at least (when there are that many): fewer run the engine far below its speed.
MIN_CHUNK_FLIGHTS: int = 16
#: Chunks a sweep is cut into when its size allows: enough to keep every core (or a small cluster)
#: busy and to move the progress bar.
TARGET_CHUNKS: int = 16
#: Values one grid may hold.
MAX_GRID_VALUES: int = 1000
#: Flights (members) one sweep may hold.
MAX_FLIGHTS: int = 10_000_000
#: Longest flight of a sweep.
MAX_DURATION_S: float = 3600.0
#: Seeds one sweep may fly.
MAX_SEEDS: int = 100_000
#: Booleans as written on a command line.
_TRUE = ("true", "1", "yes", "on")
_FALSE = ("false", "0", "no", "off")
_SAFE_NAME = re.compile(r"[A-Za-z][A-Za-z0-9_]{0,63}")

Progress = Callable[[int, int], None]
"""``progress(flights_done, flights_total)``, called after every chunk."""


class SweepError(ValueError):
    """A sweep specification that cannot be flown; the message names the option and the field,
    never the value given."""


# --------------------------------------------------------------------------------------------
# names and values
# --------------------------------------------------------------------------------------------


def parameter_names() -> tuple[str, ...]:
    """Every name a grid or a set may use: the flat parameters and the degree aliases."""
    return (*SPEC, *DEGREE_ALIASES)


def _kind(name: str) -> str:
    return SPEC[name].kind if name in SPEC else "number"


def check_name(option: str, name: str) -> str:
    """``name`` if it is a flat parameter, else :class:`SweepError` naming it (when printable).

    A name that is not a plain identifier is not repeated, so nothing a user pasted by mistake
    ends up in a log.
    """
    if name in SPEC or name in DEGREE_ALIASES:
        return name
    if not _SAFE_NAME.fullmatch(name):
        raise SweepError(f"{option}: unknown parameter name")
    close = closest_name(name, parameter_names())
    hint = f" (did you mean {close}?)" if close else ""
    raise SweepError(f"{option} {name}: unknown parameter name{hint}")


#: The unit suffixes of parameter names, which a user typing a name often leaves out.
_UNIT_SUFFIX = re.compile(r"_(kg_per_m|kg_per_m3|kg_m_per_rad|kg_per_rad|radps|rad|mps|m|s|N|deg)$")


def closest_name(name: str, names: Sequence[str], cutoff: float = 0.6) -> str | None:
    """The parameter name most like ``name``, compared with and without its unit suffix (so
    ``tether_densty`` finds ``tether_density_kg_per_m``, not ``tether_nodes``); None below
    ``cutoff``."""
    def score(candidate: str) -> float:
        stem = _UNIT_SUFFIX.sub("", candidate)
        return max(difflib.SequenceMatcher(None, name, c).ratio() for c in (candidate, stem))
    best = max(names, key=score, default=None)
    return best if best is not None and score(best) >= cutoff else None


def parse_value(option: str, name: str, text: str) -> Any:
    """One value of parameter ``name`` from its command-line text, typed as the parameter is.

    Numbers become floats (integers ints), booleans accept true/false, 1/0, yes/no, on/off, and
    choices are kept as strings; the range is checked later, by :func:`check_value`.
    """
    kind = _kind(name)
    text = text.strip()
    where = f"{option} {name}"
    if kind == "choice":
        return text
    if kind == "boolean":
        low = text.lower()
        if low in _TRUE:
            return True
        if low in _FALSE:
            return False
        raise SweepError(f"{where}: must be true or false")
    try:
        number = float(text)
    except ValueError:
        raise SweepError(f"{where}: must be a number") from None
    # Finite, integer and in range: the one validator decides (check_value).
    return int(number) if kind == "integer" and number.is_integer() else number


def check_value(option: str, name: str, value: Any, base: SimConfig | None = None) -> None:
    """Validate one value with the one validator (:func:`sim_core.params.apply_changes`)."""
    try:
        apply_changes(base if base is not None else SimConfig(), {name: value})
    except ValueError as exc:
        reason = str(exc).partition(": ")[2] or "invalid value"
        raise SweepError(f"{option} {name}: {reason}") from None


def _split_assignment(option: str, text: str) -> tuple[str, str]:
    name, sep, values = text.partition("=")
    if not sep or not name.strip():
        raise SweepError(f"{option}: expected NAME=VALUE")
    name = check_name(option, name.strip())
    if not values.strip():
        raise SweepError(f"{option} {name}: no value given")
    return name, values


def parse_grid(text: str, option: str = "--grid") -> tuple[str, tuple[Any, ...]]:
    """``NAME=v1,v2,...`` or ``NAME=start:stop:count`` as ``(name, values)``.

    ``start:stop:count`` spaces ``count`` values evenly from ``start`` to ``stop`` inclusive
    (:func:`numpy.linspace`), for numbers only. Values must be distinct.

    Raises
    ------
    SweepError
        Naming the option and the parameter, never the value.
    """
    name, values = _split_assignment(option, text)
    where = f"{option} {name}"
    kind = _kind(name)
    if ":" in values and kind in ("number", "integer"):
        parts = values.split(":")
        if len(parts) != 3:
            raise SweepError(f"{where}: a range is start:stop:count")
        start, stop = (parse_value(option, name, p) for p in parts[:2])
        try:
            count = int(parts[2])
        except ValueError:
            raise SweepError(f"{where}: the count of start:stop:count must be an integer") \
                from None
        if not 1 <= count <= MAX_GRID_VALUES:
            raise SweepError(f"{where}: the count must be between 1 and {MAX_GRID_VALUES}")
        spaced = np.linspace(float(start), float(stop), count)
        out: tuple[Any, ...] = tuple(float(v) for v in spaced)
        if kind == "integer":
            if any(v != round(v) for v in out):
                raise SweepError(f"{where}: the range does not fall on integers")
            out = tuple(round(v) for v in out)
    else:
        items = values.split(",")
        if len(items) > MAX_GRID_VALUES:
            raise SweepError(f"{where}: at most {MAX_GRID_VALUES} values")
        out = tuple(parse_value(option, name, item) for item in items)
    if len(set(out)) != len(out):
        raise SweepError(f"{where}: values repeat")
    return name, out


def parse_set(text: str, option: str = "--set") -> tuple[str, Any]:
    """``NAME=value`` as ``(name, value)`` (see :func:`parse_value`)."""
    name, value = _split_assignment(option, text)
    return name, parse_value(option, name, value)


# --------------------------------------------------------------------------------------------
# the spec
# --------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class SweepSpec:
    """What a sweep flies; a plain value, JSON-ready through :meth:`to_dict`.

    Parameters
    ----------
    scenario : str
        The preset every flight starts from (:mod:`sim_core.scenarios`).
    duration_s : float
        Simulated seconds per flight.
    grids : tuple of (name, values)
        The swept parameters, in order; the first varies slowest.
    sets : tuple of (name, value)
        Fixed changes to the scenario, applied before the grid values.
    seeds : int
        Seeds ``0 .. seeds-1`` fly every combination.
    chunk_flights : int, optional
        Members per chunk (the unit of work of a process or a Dask task); by default
        :func:`auto_chunk_flights` of the sweep's size. Recorded in ``sweep.json``: the same
        chunks give the same numbers.
    keep_traces : int
        Down-sampled flights to keep for plotting, if the engine offers them.
    """

    scenario: str = "paper"
    duration_s: float = 80.0
    grids: tuple[tuple[str, tuple[Any, ...]], ...] = ()
    sets: tuple[tuple[str, Any], ...] = ()
    seeds: int = 1
    chunk_flights: int | None = None
    keep_traces: int = 0
    _base: SimConfig | None = field(default=None, compare=False, repr=False)

    # -- sizes ---------------------------------------------------------------------------------
    @property
    def grid_names(self) -> tuple[str, ...]:
        """The swept parameters' names, in order."""
        return tuple(name for name, _ in self.grids)

    @property
    def shape(self) -> tuple[int, ...]:
        """Values per grid."""
        return tuple(len(values) for _, values in self.grids)

    @property
    def n_combinations(self) -> int:
        """Combinations of grid values (1 without grids)."""
        return math.prod(self.shape)

    @property
    def n_flights(self) -> int:
        """Members: combinations times seeds."""
        return self.n_combinations * self.seeds

    @property
    def chunk_size(self) -> int:
        """Members per chunk."""
        return self.chunk_flights or auto_chunk_flights(self.n_flights)

    @property
    def n_chunks(self) -> int:
        """Chunks of at most :attr:`chunk_size` members."""
        return -(-self.n_flights // self.chunk_size)

    # -- members ---------------------------------------------------------------------------------
    def base_config(self) -> SimConfig:
        """The scenario with the fixed settings applied."""
        if self._base is not None:
            return self._base
        return apply_changes(scenarios.get(self.scenario), dict(self.sets))

    def combination(self, index: int) -> dict[str, Any]:
        """The grid values of combination ``index`` (C order: the last grid varies fastest)."""
        where = np.unravel_index(index, self.shape) if self.grids else ()
        return {name: values[int(i)] for (name, values), i in zip(self.grids, where, strict=True)}

    def member(self, index: int) -> tuple[int, int]:
        """``(combination, seed)`` of member ``index``: seeds vary fastest."""
        return divmod(index, self.seeds)

    def chunk(self, index: int) -> range:
        """The members of chunk ``index``."""
        start = index * self.chunk_size
        return range(start, min(start + self.chunk_size, self.n_flights))

    def configs(self, members: Iterable[int]) -> tuple[list[SimConfig], list[int]]:
        """The configuration and seed of each member (one config built per combination)."""
        base = self.base_config()
        built: dict[int, SimConfig] = {}
        configs, seeds = [], []
        for m in members:
            combo, seed = self.member(m)
            if combo not in built:
                built[combo] = apply_changes(base, self.combination(combo))
            configs.append(built[combo])
            seeds.append(seed)
        return configs, seeds

    # -- checking ---------------------------------------------------------------------------------
    def validated(self) -> SweepSpec:
        """This spec after every check, with its base configuration built once.

        Raises
        ------
        SweepError
            Naming the option (``--scenario``, ``--duration``, ``--seeds``, ``--grid NAME``,
            ``--set NAME``) and the reason.
        """
        if self.scenario not in scenarios.NAMES:
            raise SweepError(f"--scenario: must be one of {', '.join(scenarios.NAMES)}")
        if not (isinstance(self.duration_s, int | float) and math.isfinite(self.duration_s)
                and 0.0 < self.duration_s <= MAX_DURATION_S):
            raise SweepError(f"--duration: must be > 0 and <= {MAX_DURATION_S:g} s")
        if isinstance(self.seeds, bool) or not isinstance(self.seeds, int) \
                or not 1 <= self.seeds <= MAX_SEEDS:
            raise SweepError(f"--seeds: must be an integer between 1 and {MAX_SEEDS}")
        if self.chunk_flights is not None and (
                isinstance(self.chunk_flights, bool) or not isinstance(self.chunk_flights, int)
                or self.chunk_flights < 1):
            raise SweepError("--chunk-flights: must be a positive integer")
        if isinstance(self.keep_traces, bool) or not isinstance(self.keep_traces, int) \
                or self.keep_traces < 0:
            raise SweepError("--keep-traces: must be a non-negative integer")
        names = [n for n, _ in self.sets] + list(self.grid_names)
        for name in names:
            check_name("--grid" if name in self.grid_names else "--set", name)
        seen: set[str] = set()
        for name in names:
            canonical = DEGREE_ALIASES.get(name, name)
            if canonical in seen:
                raise SweepError(f"--grid/--set {name}: given more than once")
            seen.add(canonical)
        scenario = scenarios.get(self.scenario)
        for name, value in self.sets:
            check_value("--set", name, value, scenario)
        base = apply_changes(scenario, dict(self.sets))
        for name, values in self.grids:
            if not values:
                raise SweepError(f"--grid {name}: no values")
            for value in values:
                check_value("--grid", name, value, base)
        if self.n_flights > MAX_FLIGHTS:
            raise SweepError(f"--grid/--seeds: more than {MAX_FLIGHTS} flights")
        chunk = self.chunk_flights or auto_chunk_flights(self.n_flights)
        return replace(self, chunk_flights=chunk, _base=base)

    # -- serialisation ----------------------------------------------------------------------------
    def to_dict(self) -> dict[str, Any]:
        """JSON-ready form (``sweep.json``'s ``spec``; the payload of every chunk)."""
        return {
            "scenario": self.scenario, "duration_s": self.duration_s,
            "grids": {name: list(values) for name, values in self.grids},
            "sets": dict(self.sets), "seeds": self.seeds, "chunk_flights": self.chunk_size,
            "keep_traces": self.keep_traces,
        }

    @classmethod
    def from_dict(cls, data: Mapping[str, Any]) -> SweepSpec:
        """The spec :meth:`to_dict` wrote (not validated: call :meth:`validated`)."""
        return cls(
            scenario=data["scenario"], duration_s=data["duration_s"],
            grids=tuple((name, tuple(values)) for name, values in data["grids"].items()),
            sets=tuple(data.get("sets", {}).items()), seeds=data["seeds"],
            chunk_flights=data.get("chunk_flights"),
            keep_traces=data.get("keep_traces", 0),
        )

    def token(self) -> str:
        """A short digest of the spec: the same spec gets the same Dask task keys."""
        text = json.dumps(self.to_dict(), sort_keys=True)
        return hashlib.sha256(text.encode()).hexdigest()[:16]


def auto_chunk_flights(n_flights: int) -> int:
    """Members per chunk for a sweep of ``n_flights``: about :data:`TARGET_CHUNKS` chunks, each
    of :data:`MIN_CHUNK_FLIGHTS` to :data:`DEFAULT_CHUNK_FLIGHTS` members.

    It depends on the sweep's size only, never on the machine, so a local run and a cluster run
    of one spec cut the same chunks.
    """
    return min(DEFAULT_CHUNK_FLIGHTS, max(MIN_CHUNK_FLIGHTS, -(-n_flights // TARGET_CHUNKS)))


def spec_from_cli(*, scenario: str, duration_s: float | None, grids: Sequence[str],
                  sets: Sequence[str], seeds: int, keep_traces: int = 0,
                  chunk_flights: int | None = None) -> SweepSpec:
    """The validated spec of ``tetherlab sweep``'s options (texts as typed)."""
    if scenario not in scenarios.NAMES:
        raise SweepError(f"--scenario: must be one of {', '.join(scenarios.NAMES)}")
    duration = scenarios.DEFAULT_DURATION_S[scenario] if duration_s is None else duration_s
    spec = SweepSpec(scenario=scenario, duration_s=duration,
                     grids=tuple(parse_grid(g) for g in grids),
                     sets=tuple(parse_set(s) for s in sets), seeds=seeds,
                     chunk_flights=chunk_flights, keep_traces=keep_traces)
    return spec.validated()


# --------------------------------------------------------------------------------------------
# flying
# --------------------------------------------------------------------------------------------


def run_chunk(spec_dict: Mapping[str, Any], index: int) -> dict[str, np.ndarray]:
    """Fly chunk ``index`` of the sweep: a pure function of its arguments (Dask may rerun it).

    Parameters
    ----------
    spec_dict : mapping
        :meth:`SweepSpec.to_dict` of the sweep.
    index : int
        The chunk.

    Returns
    -------
    dict of str to numpy.ndarray
        The engine's columns for the chunk's members, ``2 * len(chunk)`` rows, member-major
        (adaptive, then fixed).
    """
    from .batch import fly_metrics  # the engine: imported where the chunk runs

    spec = SweepSpec.from_dict(spec_dict)
    members = spec.chunk(index)
    configs, seeds = spec.configs(members)
    # Traces only for the first keep_traces members of the sweep.
    keep = max(0, min(spec.keep_traces - members.start, len(members)))
    kwargs = {"keep_traces": keep} if keep else {}
    return fly_metrics(configs, seeds, spec.duration_s, **kwargs)


class Results:
    """The sweep's metric columns, preallocated and filled by chunk index.

    Parameters
    ----------
    spec : SweepSpec
        The sweep (its size fixes the number of rows: two per member).
    """

    def __init__(self, spec: SweepSpec) -> None:
        self.spec = spec
        self.rows = 2 * spec.n_flights
        self.columns: dict[str, np.ndarray] = {}
        self.filled = np.zeros(spec.n_chunks, dtype=bool)
        self.traces: dict[int, np.ndarray] = {}

    def add(self, index: int, chunk: Mapping[str, Any]) -> bool:
        """Store chunk ``index``'s rows; False (and nothing changed) if it was stored already."""
        if self.filled[index]:
            return False
        members = self.spec.chunk(index)
        lo, hi = 2 * members.start, 2 * members.stop
        for name in METRIC_COLUMNS:
            values = np.asarray(chunk[name])
            if values.shape != (hi - lo,):
                raise RuntimeError(f"engine: column {name} of chunk {index} has the wrong length")
            if name not in self.columns:
                self.columns[name] = np.empty(self.rows, dtype=values.dtype)
            self.columns[name][lo:hi] = values
        control = np.asarray(chunk["control"]).astype(str)
        if not (control[0::2] == CONTROLS[0]).all() or not (control[1::2] == CONTROLS[1]).all():
            raise RuntimeError(f"engine: rows of chunk {index} are not adaptive/fixed pairs")
        if "traces" in chunk:
            self.traces[index] = np.asarray(chunk["traces"])
        self.filled[index] = True
        return True

    def kept_traces(self) -> np.ndarray | None:
        """The kept flights' traces in member order, shape (flight, control, signal, sample)
        (see :func:`sim_core.batch.fly_metrics`); None if none were kept."""
        if not self.traces:
            return None
        return np.concatenate([self.traces[i] for i in sorted(self.traces)])

    @property
    def complete(self) -> bool:
        """True once every chunk is in."""
        return bool(self.filled.all())

    def table(self) -> dict[str, np.ndarray]:
        """One row per (combination, seed, control): the grid values, ``seed``, ``control``,
        then the metrics."""
        if not self.complete:
            raise RuntimeError("sweep: not every chunk has arrived")
        spec = self.spec
        member = np.arange(self.rows) // 2
        combo, seed = np.divmod(member, spec.seeds)
        out: dict[str, np.ndarray] = {}
        where = np.unravel_index(combo, spec.shape) if spec.grids else ()
        for (name, values), idx in zip(spec.grids, where, strict=True):
            out[name] = np.asarray(values)[idx]
        out["seed"] = seed.astype(np.int64)
        out["control"] = np.tile(np.asarray(CONTROLS), spec.n_flights)
        for name in METRIC_COLUMNS:
            out[name] = self.columns[name]
        out["diverged"] = out["diverged"].astype(bool)
        return out


def default_workers() -> int:
    """Cores this process may use."""
    try:
        return max(1, len(os.sched_getaffinity(0)))
    except AttributeError:  # not Linux
        return max(1, os.cpu_count() or 1)


def _pool_context() -> multiprocessing.context.BaseContext:
    # fork starts a worker in milliseconds with the engine already imported (the sweep's whole
    # budget is a few seconds); forking a process that runs threads is unsafe, so a threaded
    # parent (a server, a test harness) gets a forkserver instead.
    if threading.active_count() == 1 and "fork" in multiprocessing.get_all_start_methods():
        return multiprocessing.get_context("fork")
    return multiprocessing.get_context("forkserver" if os.name == "posix" else "spawn")


def run_local(spec: SweepSpec, *, workers: int | None = None,
              progress: Progress | None = None,
              cancelled: Callable[[], bool] | None = None) -> Results:
    """Fly the sweep in this machine's processes.

    Parameters
    ----------
    spec : SweepSpec
        A validated spec.
    workers : int, optional
        Processes; every core by default. One (or a sweep of one chunk) flies in this process.
    progress : callable, optional
        ``progress(flights_done, flights_total)`` after every chunk.
    cancelled : callable, optional
        Polled between chunks; True stops the sweep (``RuntimeError``).

    Returns
    -------
    Results
        Every chunk's rows.
    """
    results = Results(spec)
    payload = spec.to_dict()
    total = spec.n_flights
    workers = min(workers or default_workers(), spec.n_chunks)
    done = 0

    def store(index: int, chunk: Mapping[str, Any]) -> None:
        nonlocal done
        if results.add(index, chunk):
            done += len(spec.chunk(index))
            if progress is not None:
                progress(done, total)

    if workers <= 1:
        for index in range(spec.n_chunks):
            if cancelled is not None and cancelled():
                raise RuntimeError("sweep: cancelled")
            store(index, run_chunk(payload, index))
        return results
    context = _pool_context()
    if context.get_start_method() == "fork":
        # Load the compiled engine once, here: forked workers inherit it instead of each loading
        # it from numba's cache (about a second of CPU apiece).
        from .batch import fly_metrics

        base = spec.base_config()
        fly_metrics([base], [0], base.sample_time_s)
    with concurrent.futures.ProcessPoolExecutor(workers, mp_context=context) as pool:
        futures = {pool.submit(run_chunk, payload, i): i for i in range(spec.n_chunks)}
        try:
            for fut in concurrent.futures.as_completed(futures):
                store(futures[fut], fut.result())
                if cancelled is not None and cancelled():
                    raise RuntimeError("sweep: cancelled")
        except BaseException:
            for fut in futures:
                fut.cancel()
            raise
    return results


def run_dask(spec: SweepSpec, address: str, *, progress: Progress | None = None,
             timeout_s: float = 30.0) -> Results:
    """Fly the sweep as chunks on an existing Dask distributed cluster.

    Each chunk is one task, keyed by the spec's digest and the chunk index, so a task the
    scheduler reruns after losing its worker fills the same rows, once.

    Parameters
    ----------
    spec : SweepSpec
        A validated spec.
    address : str
        The scheduler, e.g. ``tcp://10.0.0.5:8786``.
    progress : callable, optional
        ``progress(flights_done, flights_total)`` after every chunk.
    timeout_s : float
        How long to wait for the scheduler to answer.
    """
    from distributed import Client, as_completed

    results = Results(spec)
    payload = spec.to_dict()
    token = spec.token()
    done = 0
    with Client(address, timeout=timeout_s) as client:
        futures = [client.submit(run_chunk, payload, i, key=f"tetherlab-sweep-{token}-{i}",
                                 pure=False)
                   for i in range(spec.n_chunks)]
        index = {fut.key: i for i, fut in enumerate(futures)}
        for fut in as_completed(futures):
            i = index[fut.key]
            if results.add(i, fut.result()):
                done += len(spec.chunk(i))
                if progress is not None:
                    progress(done, spec.n_flights)
            fut.release()
    return results


# --------------------------------------------------------------------------------------------
# writing
# --------------------------------------------------------------------------------------------


def versions() -> dict[str, str | None]:
    """Installed versions of tetherlab and of what flies the sweep (None: not installed)."""
    out: dict[str, str | None] = {}
    for name in ("tetherlab", "numpy", "numba", "dask", "distributed", "pyarrow"):
        try:
            out[name] = metadata.version(name)
        except metadata.PackageNotFoundError:
            out[name] = None
    return out


def write_parquet(path: Path, table: Mapping[str, np.ndarray]) -> None:
    """``results.parquet``: one column per entry of ``table``, in order."""
    import pyarrow as pa
    import pyarrow.parquet as pq

    pq.write_table(pa.table({name: pa.array(values) for name, values in table.items()}), path)


def read_parquet(path: Path) -> dict[str, np.ndarray]:
    """The columns :func:`write_parquet` wrote."""
    import pyarrow.parquet as pq

    t = pq.read_table(path)
    return {name: t.column(name).to_numpy(zero_copy_only=False) for name in t.column_names}


def summary_record(spec: SweepSpec, *, wall_s: float, executor: str,
                   extra: Mapping[str, Any] | None = None) -> dict[str, Any]:
    """``sweep.json``: the spec, versions, wall time and flight-seconds per wall second."""
    flight_s = spec.n_flights * spec.duration_s
    return {
        "spec": spec.to_dict(), "flights": spec.n_flights, "rows": 2 * spec.n_flights,
        "combinations": spec.n_combinations, "chunks": spec.n_chunks, "executor": executor,
        "versions": versions(), "wall_time_s": wall_s,
        "flight_s_per_s": flight_s / wall_s if wall_s > 0 else None,
        **(extra or {}),
    }


def write_outputs(out: Path, spec: SweepSpec, results: Results, *, wall_s: float,
                  executor: str, extra: Mapping[str, Any] | None = None) -> dict[str, Path]:
    """Write ``results.parquet`` and ``sweep.json`` (and ``traces.npz`` if traces were kept)."""
    out.mkdir(parents=True, exist_ok=True)
    paths = {"results": out / "results.parquet", "sweep": out / "sweep.json"}
    write_parquet(paths["results"], results.table())
    record = summary_record(spec, wall_s=wall_s, executor=executor, extra=extra)
    paths["sweep"].write_text(json.dumps(record, indent=2, allow_nan=False) + "\n",
                              encoding="utf-8")
    traces = results.kept_traces()
    if traces is not None:
        from .batch import TRACE_SIGNALS

        paths["traces"] = out / "traces.npz"
        np.savez_compressed(paths["traces"], traces=traces, signals=np.array(
            ["t_s", *TRACE_SIGNALS]), controls=np.array(CONTROLS))
    return paths


#: What a Dask scheduler address looks like (``tcp://HOST:PORT``): checked before a sweep is
#: sent to one (``tetherlab sweep --scheduler``, the dashboard's ``TETHERLAB_DASK_SCHEDULER``).
SCHEDULER_PATTERN = re.compile(r"[a-z+]+://[^\s/]+")


def run(spec: SweepSpec, *, scheduler: str | None = None, workers: int | None = None,
        progress: Progress | None = None) -> tuple[Results, float, str]:
    """Fly ``spec`` locally or on ``scheduler``; ``(results, wall seconds, executor)``."""
    t0 = time.perf_counter()
    if scheduler:
        results = run_dask(spec, scheduler, progress=progress)
        executor = f"dask {scheduler}"
    else:
        n = min(workers or default_workers(), spec.n_chunks)
        results = run_local(spec, workers=n, progress=progress)
        executor = f"local, {n} process{'es' if n > 1 else ''}"
    return results, time.perf_counter() - t0, executor


# --------------------------------------------------------------------------------------------
# robustness maps
# --------------------------------------------------------------------------------------------


def metric_cube(table: Mapping[str, np.ndarray], spec: SweepSpec, column: str,
                control: str) -> np.ndarray:
    """``column`` of one control as an array of shape ``(*spec.shape, spec.seeds)``.

    The table's rows are in member order (combination-major, seeds fastest), adaptive and fixed
    alternating, so one control's rows reshape into the grid.
    """
    values = np.asarray(table[column])[CONTROLS.index(control)::2]
    return values.astype(float).reshape(*spec.shape, spec.seeds)


def _cells(cube: np.ndarray, axes: Sequence[int]) -> np.ndarray:
    """``cube`` with the map's axes first (y, then x) and every other axis and the seeds
    flattened into one last axis: the samples of each cell."""
    keep = list(axes)
    rest = [a for a in range(cube.ndim) if a not in keep]
    moved = np.transpose(cube, [*keep, *rest])
    return moved.reshape(*moved.shape[:len(keep)], -1)


def nanpercentile(values: np.ndarray, q: float, axis: int = -1) -> np.ndarray:
    """``numpy.nanpercentile(values, q, axis=axis)``, the same numbers, faster along many rows.

    numpy's goes one row at a time (the seeds' quartiles of 100 combinations took 0.75 s of a
    1000-flight sweep); here the rows without a NaN go through ``numpy.percentile`` at once,
    which gives the same numbers for them, and only the others through numpy's own.

    Parameters
    ----------
    values : array_like
        The samples, NaN where missing.
    q : float
        The percentile, 0 to 100.
    axis : int
        The axis of the samples.

    Returns
    -------
    numpy.ndarray
        ``values``' shape without ``axis`` (a 0-d array for 1-D ``values``).
    """
    values = np.moveaxis(np.asarray(values), axis, -1)
    if values.ndim < 2 or values.shape[-1] == 0:
        return np.asarray(np.nanpercentile(values, q, axis=-1))
    out = np.percentile(values, q, axis=-1)
    gaps = np.isnan(values).any(axis=-1)
    if gaps.any():
        out[gaps] = np.nanpercentile(values[gaps], q, axis=-1)
    return out


def _nan_stat(func: Callable[..., np.ndarray], values: np.ndarray, *args: Any) -> np.ndarray:
    # An all-NaN cell (every flight diverged) is NaN on the map, not a warning in the log.
    with np.errstate(all="ignore"), warnings.catch_warnings():
        warnings.simplefilter("ignore", RuntimeWarning)
        return func(values, *args, axis=-1)


#: The ratio map's colour scale spans this many decades either side of 1 (0.1 ... 10): symmetric
#: in log, so halving and doubling the error sit equally far from the centre.
RATIO_DECADES: float = 1.0
#: Diverging colours from the low end (fixed gain better) through neutral at ratio 1 to the high
#: end (adaptation pays), evenly spaced in log10(ratio) (ColorBrewer RdBu, 7 classes, reversed).
RATIO_COLOURS: tuple[str, ...] = ("#2166ac", "#67a9cf", "#d1e5f0", "#f7f7f7", "#fddbc7",
                                  "#ef8a62", "#b2182b")
#: Tick labels of the ratio scale.
RATIO_TICKS: tuple[float, ...] = (0.1, 0.2, 0.5, 1.0, 2.0, 5.0, 10.0)


def ratio_position(ratio: float | None) -> float:
    """Where ``ratio`` sits on the colour scale, 0 (10^-RATIO_DECADES or less) to 1
    (10^RATIO_DECADES or more), 0.5 at 1; NaN for a missing or non-positive ratio."""
    if ratio is None or not (isinstance(ratio, int | float) and ratio > 0.0
                             and math.isfinite(ratio)):
        return math.nan
    return min(max(0.5 + 0.5 * math.log10(ratio) / RATIO_DECADES, 0.0), 1.0)


def ratio_colour(ratio: float | None) -> str | None:
    """The colour of ``ratio`` as ``#rrggbb``: :data:`RATIO_COLOURS` interpolated linearly in RGB
    along :func:`ratio_position` (as plotly interpolates a colour scale); None when missing."""
    t = ratio_position(ratio)
    if math.isnan(t):
        return None
    x = t * (len(RATIO_COLOURS) - 1)
    i = min(int(x), len(RATIO_COLOURS) - 2)
    f = x - i
    lo, hi = (tuple(int(c[k:k + 2], 16) for k in (1, 3, 5)) for c in RATIO_COLOURS[i:i + 2])
    return "#" + "".join(f"{round(a + f * (b - a)):02x}" for a, b in zip(lo, hi, strict=True))


def ratio_scale() -> dict[str, Any]:
    """The ratio map's colour scale as the page and the report draw it: ``decades``,
    ``colorscale`` (plotly's ``[[position, colour], ...]`` over log10(ratio) from -decades to
    +decades) and the ``ticks`` (ratios) with their ``positions``."""
    n = len(RATIO_COLOURS) - 1
    return {"decades": RATIO_DECADES,
            "colorscale": [[k / n, c] for k, c in enumerate(RATIO_COLOURS)],
            "ticks": list(RATIO_TICKS), "positions": [ratio_position(r) for r in RATIO_TICKS],
            "labels": [f"{r:g}" for r in RATIO_TICKS]}


def axis_info(name: str, values: Sequence[Any]) -> dict[str, Any]:
    """A map axis: ``name``, ``values``, the parameter's ``label`` and SI ``unit`` (the values'),
    and ``title``, e.g. "Tether density ρ [kg/m]"."""
    p = SPEC.get(name)
    label = p.label if p is not None else name
    unit = p.unit if p is not None else ("deg" if name.endswith("_deg") else "")
    return {"name": name, "values": list(values), "label": label, "unit": unit,
            "title": f"{label} [{unit}]" if unit else label}


def reaches_target(config: SimConfig) -> tuple[bool, float]:
    """``(reaches, ceiling_m)``: whether the rotors at ``omega_max`` can carry the quad and its
    tether up to the altitude target (:func:`sim_core.params.climb_limit_m`), and that ceiling."""
    ceiling = climb_limit_m(config)
    return ceiling >= config.refs.alt_target_m, ceiling


def _ceiling_cube(spec: SweepSpec) -> np.ndarray:
    """The climb ceiling of every combination, shaped like the grid (one config per
    combination: the seeds do not change it)."""
    base = spec.base_config()
    out = np.empty(spec.n_combinations)
    for combo in range(spec.n_combinations):
        config = apply_changes(base, spec.combination(combo))
        reaches, ceiling = reaches_target(config)
        # A combination that reaches its own target counts as unlimited, so a target on an axis
        # compares each cell against its own target.
        out[combo] = math.inf if reaches else ceiling
    return out.reshape(spec.shape) if spec.grids else out.reshape(())


def robustness_map(table: Mapping[str, np.ndarray], spec: SweepSpec, x: str | None = None,
                   y: str | None = None, channel: str = "roll") -> dict[str, Any]:
    """The figures of one robustness map over grid axes ``x`` (and ``y``) for one channel.

    Every cell pools the seeds (and any grid axis not on the map). Arrays are indexed
    ``[y][x]`` (one row without ``y``), NaN where every flight of the cell diverged.

    Returns
    -------
    dict
        ``x``, ``y``: ``{"name", "values"}`` (None when absent); ``adaptive_rms``,
        ``fixed_rms``: medians of ``rms_error_{channel}``; ``ratio``: median of fixed over
        adaptive RMS, flight by flight (identical disturbances); ``adaptive_spread`` and
        ``fixed_spread``: min, 25 %, 75 % and max; ``fixed_diverged_fraction`` and
        ``fixed_fails`` (fixed gain diverged in more than half the flights: the failure
        boundary); ``cannot_climb`` (some combination of the cell cannot carry its tether up to
        the altitude target: :func:`reaches_target`) with ``ceiling_m`` (the lowest such
        ceiling, None where every flight can climb) and ``alt_target_m``; ``ratio_colour``
        (:func:`ratio_colour` of every cell) and ``ratio_scale`` (:func:`ratio_scale`);
        ``member``: the flight nearest the cell's adaptive median, with its ``seed`` and grid
        values in ``params`` (to fly it again). ``x`` and ``y`` are :func:`axis_info`.
    """
    names = spec.grid_names
    for option, name in (("x", x), ("y", y)):
        if name is not None and name not in names:
            raise SweepError(f"{option}: not a grid axis of this sweep")
    if x is None and y is not None:
        raise SweepError("x: must be given with y")
    if x is not None and x == y:
        raise SweepError("y: must differ from x")
    if f"rms_error_{channel}" not in table:
        raise SweepError("channel: must be one of roll, pitch, yaw, alt")
    axes = [names.index(a) for a in (y, x) if a is not None]
    column = f"rms_error_{channel}"
    adaptive = metric_cube(table, spec, column, "adaptive")
    fixed = metric_cube(table, spec, column, "fixed")
    diverged = metric_cube(table, spec, "diverged", "fixed")
    members = np.arange(spec.n_flights, dtype=float).reshape(*spec.shape, spec.seeds)
    # Every cell's samples along the last axis, the map (y, x) always two-dimensional.
    lead = (1,) * (2 - len(axes))
    with np.errstate(all="ignore"):
        cubes = {"a": adaptive, "f": fixed, "r": fixed / adaptive, "d": diverged, "m": members}
    cells = {k: _cells(v, axes).reshape(*lead, *_cells(v, axes).shape)
             for k, v in cubes.items()}
    a_med = _nan_stat(np.nanmedian, cells["a"])
    # The member whose adaptive RMS is nearest the median stands for the cell.
    distance = np.where(np.isfinite(cells["a"]), np.abs(cells["a"] - a_med[..., None]), np.inf)
    pick = np.take_along_axis(cells["m"], np.argmin(distance, axis=-1)[..., None], -1)[..., 0]
    pick = pick.astype(int)

    def spread(values: np.ndarray) -> dict[str, Any]:
        return {name: _nan_stat(func, values, *args).tolist() for name, func, args in (
            ("min", np.nanmin, ()), ("q25", nanpercentile, (25,)),
            ("q75", nanpercentile, (75,)), ("max", np.nanmax, ()))}

    fraction = cells["d"].mean(axis=-1)
    ceilings = _ceiling_cube(spec)
    ceiling_cells = _cells(ceilings[..., None], axes).reshape(*lead, *_cells(
        ceilings[..., None], axes).shape).min(axis=-1)
    ratio = _nan_stat(np.nanmedian, cells["r"])
    member_info = [[{"member": int(m), "seed": spec.member(int(m))[1],
                     "params": spec.combination(spec.member(int(m))[0])} for m in row]
                   for row in pick]
    return {
        "x": None if x is None else axis_info(x, spec.grids[names.index(x)][1]),
        "y": None if y is None else axis_info(y, spec.grids[names.index(y)][1]),
        "channel": channel, "seeds": spec.seeds,
        "adaptive_rms": a_med.tolist(),
        "fixed_rms": _nan_stat(np.nanmedian, cells["f"]).tolist(),
        "ratio": ratio.tolist(),
        "ratio_colour": [[ratio_colour(float(v)) for v in row] for row in ratio],
        "ratio_scale": ratio_scale(),
        "cannot_climb": np.isfinite(ceiling_cells).tolist(),
        "ceiling_m": [[float(v) if math.isfinite(v) else None for v in row]
                      for row in ceiling_cells],
        "alt_target_m": spec.base_config().refs.alt_target_m,
        "adaptive_spread": spread(cells["a"]), "fixed_spread": spread(cells["f"]),
        "fixed_diverged_fraction": fraction.tolist(),
        "fixed_fails": (fraction > 0.5).tolist(),
        "member": member_info,
    }


def default_axes(spec: SweepSpec) -> tuple[str | None, str | None]:
    """The map's axes when none are chosen: the first two grids (x first)."""
    names = spec.grid_names
    return (names[0] if names else None, names[1] if len(names) > 1 else None)
