"""``GET /api/schema``, ``GET /api/telemetry.csv``, ``GET /api/telemetry.parquet`` and
``GET /api/telemetry/rows``: the buffered flight (up to an hour since the last restart).

Each answer is made from one snapshot of the history taken when the request arrives (no copy);
the formatting runs in chunks (CSV) or in a worker thread (Parquet, rows), so the loop keeps its
timing.
"""

from __future__ import annotations

import asyncio
import contextlib
import os
import tempfile
from collections.abc import AsyncIterator
from typing import Annotated, Any

from fastapi import APIRouter, Query, Request
from fastapi.responses import FileResponse, Response, StreamingResponse
from starlette.background import BackgroundTask

from ..history import Snapshot, csv_chunks
from ..schemas import (
    OrjsonResponse,
    SchemaResponse,
    TelemetryRows,
    dumps,
    error_responses,
    value_error_detail,
)
from .deps import LabDep

router = APIRouter(tags=["telemetry"])

#: Concurrent downloads allowed per format; formatting competes with the loop for the CPU.
MAX_CSV_DOWNLOADS: int = 2
MAX_PARQUET_DOWNLOADS: int = 2
#: Rows ``GET /api/telemetry/rows`` returns at most (and by default).
MAX_ROWS: int = 20_000
DEFAULT_ROWS: int = 2_000
PARQUET_TYPE = "application/vnd.apache.parquet"


def _busy(what: str) -> OrjsonResponse:
    return OrjsonResponse({"detail": [{"loc": ["server"], "type": "too_many_requests",
                                       "msg": f"{what}: too many downloads at once, retry"}]},
                          status_code=429, headers={"Retry-After": "1"})


@router.get("/schema", response_model=SchemaResponse, responses=error_responses(403, 503))
async def schema(lab: LabDep) -> Any:
    """Every field of a frame, in column order, with its unit and meaning."""
    return {"fields": lab.schema()}


@router.get("/telemetry.csv", response_class=StreamingResponse, response_model=None,
            responses={200: {"content": {"text/csv": {"schema": {"type": "string"}}},
                             "description": "header of field names, one row per frame"},
                       **error_responses(403, 429, 503)})
async def telemetry_csv(request: Request, lab: LabDep) -> Response:
    """The buffered frames (up to the last hour since the last restart) as CSV.

    The header is the current field names; values are written at full precision, NaN as ``nan``
    (the format of ``tetherlab run``'s ``telemetry.csv``). The snapshot is taken when the request
    arrives and streamed in chunks, so the loop keeps its timing.
    """
    state = request.app.state
    active = getattr(state, "csv_downloads", 0)
    if active >= MAX_CSV_DOWNLOADS:
        return _busy("telemetry.csv")
    snap = lab.history.snapshot()
    state.csv_downloads = active + 1

    async def body() -> AsyncIterator[str]:
        try:
            for chunk in csv_chunks(snap.names, snap.rows()):
                yield chunk
                await asyncio.sleep(0)
        finally:
            state.csv_downloads = getattr(state, "csv_downloads", 1) - 1

    return StreamingResponse(body(), media_type="text/csv; charset=utf-8",
                             headers={"Content-Disposition":
                                      'attachment; filename="telemetry.csv"',
                                      "Cache-Control": "no-store"})


def _write_parquet(path: str, snap: Snapshot, fields: list[dict[str, str]],
                   run: dict[str, Any] | None) -> None:
    from sim_core.recording import write_parquet  # pyarrow: only once a file is asked for

    write_parquet(path, snap.names, snap.array(), fields, run)


@router.get("/telemetry.parquet", response_class=FileResponse, response_model=None,
            responses={200: {"content": {PARQUET_TYPE: {"schema": {"type": "string",
                                                                   "format": "binary"}}},
                             "description": "one float64 column per field, with its unit and "
                                            "meaning in the field metadata"},
                       **error_responses(403, 429, 503)})
async def telemetry_parquet(request: Request, lab: LabDep) -> Response:
    """The buffered frames as Parquet (:func:`sim_core.recording.write_parquet`): the file
    ``tetherlab run`` writes beside its CSV, which the replay reads back."""
    state = request.app.state
    active = getattr(state, "parquet_downloads", 0)
    if active >= MAX_PARQUET_DOWNLOADS:
        return _busy("telemetry.parquet")
    snap, fields, run = lab.history.snapshot(), lab.schema(), lab.run_description()
    state.parquet_downloads = active + 1

    def done(path: str) -> None:
        state.parquet_downloads = getattr(state, "parquet_downloads", 1) - 1
        with contextlib.suppress(OSError):
            os.unlink(path)

    fd, path = tempfile.mkstemp(prefix="tetherlab-", suffix=".parquet")
    os.close(fd)
    try:
        await asyncio.to_thread(_write_parquet, path, snap, fields, run)
    except BaseException:
        done(path)
        raise
    return FileResponse(path, media_type=PARQUET_TYPE, filename="telemetry.parquet",
                        headers={"Cache-Control": "no-store"}, background=BackgroundTask(done, path))


@router.get("/telemetry/rows", response_model=TelemetryRows,
            responses=error_responses(403, 422, 503))
async def telemetry_rows(
        lab: LabDep,
        max_rows: Annotated[int, Query(ge=1, le=MAX_ROWS,
                                       description="rows returned at most")] = DEFAULT_ROWS,
        t0_s: Annotated[float | None, Query(allow_inf_nan=False,
                                            description="first time, s")] = None,
        t1_s: Annotated[float | None, Query(allow_inf_nan=False,
                                            description="last time, s")] = None) -> Response:
    """The buffered flight between ``t0_s`` and ``t1_s`` (default: all of it), every
    ``stride``-th frame so that at most ``max_rows`` rows come back: for the whole-flight view and
    a page opened mid-lesson. Rows are in the order of ``names`` (the layout ``schema_id``);
    non-finite values are ``null``."""
    if t0_s is not None and t1_s is not None and t1_s < t0_s:
        return OrjsonResponse({"detail": value_error_detail("t1_s: must not be before t0_s",
                                                            where="query")}, status_code=422)
    snap, schema_id = lab.history.snapshot(), lab.schema_id

    def build() -> bytes:
        rows, stride = snap.decimated(max_rows, t0_s, t1_s)
        return dumps({"schema_id": schema_id, "names": list(snap.names), "rows": rows,
                      "stride": stride})

    return Response(await asyncio.to_thread(build), media_type="application/json")
