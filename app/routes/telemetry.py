"""``GET /api/schema`` and ``GET /api/telemetry.csv``."""

from __future__ import annotations

import asyncio
from collections.abc import AsyncIterator
from typing import Any

from fastapi import APIRouter, Request
from fastapi.responses import Response, StreamingResponse

from ..history import csv_chunks
from ..schemas import OrjsonResponse, SchemaResponse, error_responses
from .deps import LabDep

router = APIRouter(tags=["telemetry"])

#: Concurrent CSV downloads allowed; formatting competes with the loop for the CPU.
MAX_CSV_DOWNLOADS: int = 2


@router.get("/schema", response_model=SchemaResponse, responses=error_responses(403, 503))
async def schema(lab: LabDep) -> Any:
    """Every field of a frame, in column order, with its unit and meaning."""
    return {"fields": lab.schema()}


@router.get("/telemetry.csv", response_class=StreamingResponse, response_model=None,
            responses={200: {"content": {"text/csv": {"schema": {"type": "string"}}},
                             "description": "header of field names, one row per frame"},
                       **error_responses(403, 429, 503)})
async def telemetry_csv(request: Request, lab: LabDep) -> Response:
    """The buffered frames (up to the last 10 minutes since the last reset or preset) as CSV.

    The header is the current field names; values are written at full precision, NaN as ``nan``
    (the format of ``tetherlab run``'s ``telemetry.csv``). The snapshot is taken when the request
    arrives and streamed in chunks, so the loop keeps its timing.
    """
    state = request.app.state
    active = getattr(state, "csv_downloads", 0)
    if active >= MAX_CSV_DOWNLOADS:
        return OrjsonResponse({"detail": [{"loc": ["server"], "type": "too_many_requests",
                                           "msg": "telemetry.csv: too many downloads at once, "
                                                  "retry"}]},
                              status_code=429, headers={"Retry-After": "1"})
    names, rows = lab.history.snapshot()
    state.csv_downloads = active + 1

    async def body() -> AsyncIterator[str]:
        try:
            for chunk in csv_chunks(names, rows):
                yield chunk
                await asyncio.sleep(0)
        finally:
            state.csv_downloads = getattr(state, "csv_downloads", 1) - 1

    return StreamingResponse(body(), media_type="text/csv; charset=utf-8",
                             headers={"Content-Disposition":
                                      'attachment; filename="telemetry.csv"',
                                      "Cache-Control": "no-store"})
