"""``GET`` and ``POST /api/timeline``: the buffered flight's marks, and a moment shown while paused.

``POST`` is a control action (token and origin as ``POST /api/control``): while paused, the
buffered frame nearest ``t_s`` goes to the 3D view and the state's ``cursor_t_s`` names its time
until the flight runs again.
"""

from __future__ import annotations

from typing import Any

from fastapi import APIRouter, Depends, Request

from ..schemas import State, TimelineRequest, TimelineResponse, error_responses
from .control import CONFLICT, body_openapi, run_action
from .deps import LabDep, require_token

router = APIRouter(tags=["timeline"])


@router.get("/timeline", response_model=TimelineResponse, responses=error_responses(403, 503))
async def get_timeline(lab: LabDep) -> Any:
    """``t0_s`` and ``t1_s`` of the buffered flight, and its marks: ``param`` (``"name = value,
    ..."``, SI units), ``lesson`` (start, end), ``preset``, ``reset``."""
    return lab.timeline()


@router.post("/timeline", response_model=State,
             responses={**error_responses(400, 403, 408, 413, 415, 422, 503), **CONFLICT},
             dependencies=[Depends(require_token)],
             openapi_extra=body_openapi(TimelineRequest, {"t_s": 12.5}))
async def post_timeline(request: Request, lab: LabDep) -> Any:
    """Show the buffered frame nearest ``t_s`` in the 3D view (only while paused: 409 while
    running; 422 naming ``t_s`` unless it is a finite number inside the buffered flight)."""
    return await run_action(request, TimelineRequest, lambda body: lab.show_time(body.t_s))
