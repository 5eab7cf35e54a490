"""Flights as tables: columns of a whole flight, a pandas DataFrame, and telemetry.parquet.

A recording is one float64 column per schema field (:mod:`sim_core.telemetry`), named as in the
schema, ``t_s`` first. In Parquet each field carries its unit and meaning in the field metadata
(``{b"unit": ..., b"meaning": ...}``), so pandas, polars, duckdb and pyarrow read the file as it
is and a reader still knows what each number means.
"""

from __future__ import annotations

import dataclasses
import json
import math
from collections.abc import Mapping, Sequence
from typing import TYPE_CHECKING, Any

import numpy as np

from . import lessons, scenarios
from .params import DEGREE_ALIASES, SimConfig, apply_changes, flat_params
from .simulation import Simulation
from .telemetry import TIME_FIELD, schema

if TYPE_CHECKING:
    import pandas as pd

#: Schema-level key marking a file as tetherlab telemetry (its value is the format's name).
FORMAT_KEY = b"tetherlab"
FORMAT_VALUE = b"telemetry"
#: Schema metadata key of the run a recording comes from: JSON ``{"scenario", "seed", "params"}``.
RUN_KEY = b"tetherlab.run"
#: Largest run description read back (a file's metadata is untrusted input).
MAX_RUN_BYTES = 1 << 16
#: The name used in read errors: never the file's own name or content.
_WHAT = "telemetry.parquet"


def _known_fields() -> dict[str, dict[str, str]]:
    """Unit and meaning of every schema name, the twin's included (fixed-gain wording)."""
    return {f.name: {"name": f.name, "unit": f.unit, "meaning": f.meaning}
            for f in schema(twin=True)}


def fly(lesson_or_preset: lessons.Lesson | str | SimConfig, seed: int | None = None,
        duration_s: float | None = None) -> dict[str, np.ndarray]:
    """The columns of a whole flight, twin included, as the live lab flies it.

    Parameters
    ----------
    lesson_or_preset : Lesson, str or SimConfig
        A lesson (or its name), a preset name, or a configuration. A lesson gives the preset,
        the seed and the duration; a preset flies seed 0 for its lesson's duration.
    seed : int, optional
        Overrides the lesson's seed.
    duration_s : float, optional
        Overrides the duration (required with a SimConfig).

    Returns
    -------
    dict of str to numpy.ndarray
        One float64 array per field of :meth:`Simulation.field_names`, ``t_s`` first, the
        twin's fields prefixed ``twin_``.

    Raises
    ------
    KeyError
        An unknown lesson or preset name (naming the choices).
    ValueError
        A bad duration or seed.
    """
    if isinstance(lesson_or_preset, SimConfig):
        config, default_seed, default_duration = lesson_or_preset, 0, None
    else:
        lesson = (lesson_or_preset if isinstance(lesson_or_preset, lessons.Lesson)
                  else lessons.for_preset(lesson_or_preset) if lesson_or_preset in
                  scenarios.NAMES else lessons.get(lesson_or_preset))
        config = scenarios.get(lesson.preset)
        default_seed, default_duration = lesson.seed, lesson.duration_s
    seed = default_seed if seed is None else seed
    duration_s = default_duration if duration_s is None else duration_s
    if isinstance(seed, bool) or not isinstance(seed, int | np.integer) or seed < 0:
        raise ValueError("seed: must be a non-negative integer")
    if (duration_s is None or isinstance(duration_s, bool)
            or not isinstance(duration_s, int | float) or not math.isfinite(duration_s)
            or duration_s <= 0):
        raise ValueError("duration_s: must be a positive finite number of seconds")
    config = dataclasses.replace(config, twin=True)
    sim = Simulation(config, seed=int(seed))
    rows = sim.run(max(1, round(duration_s / config.sample_time_s)))
    return {name: np.ascontiguousarray(rows[:, i]) for i, name in enumerate(sim.field_names)}


def to_dataframe(source: Simulation | Mapping[str, Any] | Sequence[str],
                 rows: np.ndarray | None = None, *, duration_s: float | None = None,
                 time_index: bool = False) -> pd.DataFrame:
    """A flight as a pandas DataFrame, one column per field (for notebooks).

    Parameters
    ----------
    source : Simulation, Mapping or sequence of str
        A :class:`Simulation` (flown on for ``duration_s`` from where it is), columns (a
        mapping from field name to 1-D array, e.g. :func:`fly`'s), or the field names of
        ``rows``.
    rows : numpy.ndarray, optional
        (n, len(names)) frames when ``source`` is the names.
    duration_s : float, optional
        How long to fly a Simulation.
    time_index : bool
        Make ``t_s`` the index instead of a column.

    Returns
    -------
    pandas.DataFrame
        float64 columns named as in the schema. ``df.attrs["units"]`` and
        ``df.attrs["meanings"]`` map each known field to its unit and meaning.

    Raises
    ------
    ValueError
        Names and rows that do not match, a Simulation without a duration, columns of
        different lengths.
    ImportError
        pandas is not installed (it comes with the ``notebook`` extra).
    """
    try:
        import pandas as pd
    except ImportError as exc:
        raise ImportError("to_dataframe needs pandas: pip install 'tetherlab[notebook]'") from exc

    meta = _known_fields()
    if isinstance(source, Simulation):
        if duration_s is None or not isinstance(duration_s, int | float) or duration_s <= 0:
            raise ValueError("duration_s: a Simulation needs a positive duration to fly")
        meta.update({f["name"]: f for f in source.schema()})
        frames = source.run(max(1, round(duration_s / source.config.sample_time_s)))
        columns = {n: frames[:, i] for i, n in enumerate(source.field_names)}
    elif isinstance(source, Mapping):
        columns = dict(source)
    else:
        names = list(source)
        data = np.asarray(rows, dtype=float) if rows is not None else None
        if data is None or data.ndim != 2 or data.shape[1] != len(names):
            raise ValueError("rows: must be a 2-D array with one column per name")
        columns = {n: data[:, i] for i, n in enumerate(names)}
    lengths = {np.asarray(v).shape for v in columns.values()}
    if len(lengths) > 1:
        raise ValueError("columns: must all be 1-D arrays of one length")
    df = pd.DataFrame({n: np.asarray(v, dtype=np.float64) for n, v in columns.items()})
    df.attrs["units"] = {n: meta[n]["unit"] for n in df.columns if n in meta}
    df.attrs["meanings"] = {n: meta[n]["meaning"] for n in df.columns if n in meta}
    if time_index and TIME_FIELD.name in df.columns:
        df = df.set_index(TIME_FIELD.name)
    return df


def write_parquet(path: Any, names: Sequence[str], rows_2d: np.ndarray,
                  fields_meta: Sequence[Mapping[str, str]],
                  run: Mapping[str, Any] | None = None) -> None:
    """Write frames as telemetry.parquet: one float64 column per field, unit and meaning in
    each field's metadata.

    Parameters
    ----------
    path : str, os.PathLike or a writable binary file
        Where to write.
    names : sequence of str
        Column names in frame order (``t_s`` among them).
    rows_2d : numpy.ndarray
        (n, len(names)) frames.
    fields_meta : sequence of Mapping
        ``{"name", "unit", "meaning"}`` per field in the same order
        (:meth:`Simulation.schema`).
    run : Mapping, optional
        The run the frames come from, ``{"scenario": str, "seed": int, "params": {flat name:
        value}}`` (:func:`sim_core.params.flat_params`), kept in the schema metadata so that a
        replay shows the recorded flight's parameters (:func:`read_run`).

    Raises
    ------
    ValueError
        Names, rows and field descriptions that do not match.
    """
    import pyarrow as pa
    import pyarrow.parquet as pq

    names = list(names)
    rows = np.asarray(rows_2d, dtype=np.float64)
    if rows.ndim != 2 or rows.shape[1] != len(names):
        raise ValueError("rows_2d: must be a 2-D array with one column per name")
    if [f.get("name") for f in fields_meta] != names:
        raise ValueError("fields_meta: must describe the names, in their order")
    if TIME_FIELD.name not in names:
        raise ValueError("names: must include t_s")
    fields = [pa.field(f["name"], pa.float64(), nullable=False,
                       metadata={b"unit": str(f.get("unit", "")).encode(),
                                 b"meaning": str(f.get("meaning", "")).encode()})
              for f in fields_meta]
    metadata = {FORMAT_KEY: FORMAT_VALUE}
    if run is not None:
        metadata[RUN_KEY] = json.dumps(dict(run), allow_nan=False).encode()
    table = pa.Table.from_arrays([pa.array(rows[:, i]) for i in range(len(names))],
                                 schema=pa.schema(fields, metadata=metadata))
    pq.write_table(table, path)


def read_parquet(path_or_file: Any) -> tuple[tuple[str, ...], np.ndarray, list[dict[str, str]]]:
    """Read a telemetry.parquet back.

    Parameters
    ----------
    path_or_file : str, os.PathLike or a readable binary file

    Returns
    -------
    names : tuple of str
    rows : numpy.ndarray
        (n, len(names)) float64 frames.
    fields : list of dict
        ``{"name", "unit", "meaning"}`` per column: from the file's field metadata, else from
        the schema for a known name, else empty strings.

    Raises
    ------
    ValueError
        The file is not tetherlab telemetry: not Parquet, no ``t_s`` column, a column that is
        not numeric, duplicate names, ``t_s`` not finite and non-decreasing. The message says
        which check failed, never what the file holds.
    """
    import pyarrow as pa
    import pyarrow.parquet as pq

    try:
        table = pq.read_table(path_or_file)
    except (pa.ArrowException, OSError, ValueError, TypeError):
        raise ValueError(f"{_WHAT}: not a readable Parquet file") from None
    names = tuple(table.schema.names)
    if len(set(names)) != len(names):
        raise ValueError(f"{_WHAT}: duplicate column names")
    if TIME_FIELD.name not in names:
        raise ValueError(f"{_WHAT}: no t_s column, not a tetherlab telemetry file")
    known = _known_fields()
    fields, columns = [], []
    for i, f in enumerate(table.schema):
        if not (pa.types.is_floating(f.type) or pa.types.is_integer(f.type)
                or pa.types.is_boolean(f.type)):
            raise ValueError(f"{_WHAT}: column {i} is not numeric")
        meta = f.metadata or {}
        fallback = known.get(f.name, {})
        fields.append({
            "name": f.name,
            "unit": meta[b"unit"].decode("utf-8", "replace") if b"unit" in meta
            else fallback.get("unit", ""),
            "meaning": meta[b"meaning"].decode("utf-8", "replace") if b"meaning" in meta
            else fallback.get("meaning", ""),
        })
        col = table.column(i).cast(pa.float64()).to_numpy(zero_copy_only=False)
        columns.append(np.asarray(col, dtype=np.float64))
    rows = np.column_stack(columns) if columns else np.empty((0, 0))
    t = rows[:, names.index(TIME_FIELD.name)]
    if not np.isfinite(t).all() or (t.size > 1 and (np.diff(t) < 0).any()):
        raise ValueError(f"{_WHAT}: t_s must be finite and non-decreasing")
    return names, rows, fields


__all__ = ["FORMAT_KEY", "FORMAT_VALUE", "fly", "read_parquet", "to_dataframe", "write_parquet"]


def read_run(path_or_file: Any) -> dict[str, Any] | None:
    """The run a telemetry.parquet comes from (:func:`write_parquet`'s ``run``), checked.

    Parameters
    ----------
    path_or_file : str, os.PathLike or a readable binary file

    Returns
    -------
    dict or None
        ``{"scenario": str | None, "seed": int | None, "params": {flat name: value}}`` with every
        parameter validated as a change to the default configuration, or None when the file has
        no run description or one that does not validate (a replay then shows no parameters).
    """
    import pyarrow as pa
    import pyarrow.parquet as pq

    try:
        meta = pq.read_schema(path_or_file).metadata or {}
    except (pa.ArrowException, OSError, ValueError, TypeError):
        return None
    raw = meta.get(RUN_KEY)
    if raw is None or len(raw) > MAX_RUN_BYTES:
        return None
    try:
        run = json.loads(raw)
        config = run_config(run)
    except (ValueError, TypeError, KeyError, AttributeError):
        return None
    scenario, seed = run.get("scenario"), run.get("seed")
    return {"scenario": scenario if scenario in scenarios.NAMES else None,
            "seed": seed if isinstance(seed, int) and not isinstance(seed, bool) and seed >= 0
            else None,
            "params": flat_params(config)}


def run_config(run: Mapping[str, Any]) -> SimConfig:
    """The configuration a run description's flat ``params`` give (:func:`read_run`).

    Raises
    ------
    ValueError, TypeError, KeyError, AttributeError
        Parameters that do not validate as changes to the default configuration.
    """
    params = {k: v for k, v in run["params"].items() if k not in DEGREE_ALIASES}
    return apply_changes(SimConfig(), params)
