"""``GET /api/spec``: every parameter's declaration (name, unit, default, range, choices, ...)."""

from __future__ import annotations

from typing import Any

from fastapi import APIRouter

from ..schemas import ParamSpecItem, error_responses, spec_info

router = APIRouter(tags=["params"])


@router.get("/spec", response_model=list[ParamSpecItem], responses=error_responses(403))
async def spec() -> Any:
    """The parameter declarations of :func:`sim_core.params.spec_dicts`: ``name``, ``unit``,
    ``default``, ``min``, ``max``, ``choices``, ``kind``, ``label``, ``group``, ``help``, display
    scale and whether it changes live. The websocket's ``hello`` carries the same list as ``spec``.
    """
    return spec_info()
