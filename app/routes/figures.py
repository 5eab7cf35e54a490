"""``GET /api/figures``: the figure definitions the dashboard builds its charts from."""

from __future__ import annotations

from typing import Any

from fastapi import APIRouter

from ..figures import FIGURES, Figure
from ..schemas import error_responses

router = APIRouter(tags=["figures"])


@router.get("/figures", response_model=list[Figure], responses=error_responses(403))
async def figures() -> Any:
    """Every figure of :data:`app.figures.FIGURES` (the same ones report.html draws): id, group,
    title, panels with their axis titles and units, traces (telemetry field, label, colour, display
    scale from the schema), model lines and limits. Twin traces are included; the page leaves out
    those whose field the schema of ``hello`` lacks.
    """
    return list(FIGURES)
