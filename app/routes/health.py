"""``GET /api/health``: liveness for scripts, tests and the dashboard's status line."""

from __future__ import annotations

from typing import Any

from fastapi import APIRouter, Request

from ..lab import Lab
from ..schemas import ErrorResponse, Health, OrjsonResponse

router = APIRouter(tags=["health"])


@router.get("/health", response_model=Health, responses={
    503: {"model": Health, "description": "the simulation loop is not running"},
    403: {"model": ErrorResponse, "description": "Host not allowed (open mode)"}})
async def health(request: Request) -> Any:
    """``{"status": "ok", "t_s", "running", "clients", "view"}``; 503 with ``"error"`` if the loop
    is down. ``view`` is the 3D view's: ``"starting"`` (it starts after the server answers; a
    ``/viser/`` request waits for it), ``"ready"``, ``"failed"`` or ``"off"``."""
    lab: Lab | None = getattr(request.app.state, "lab", None)
    view = getattr(request.app.state, "view_state", "off")
    if lab is None or not lab.alive:
        body = {"status": "error", "t_s": 0.0, "running": False, "clients": 0, "view": view}
        if lab is not None:
            body.update(t_s=lab.state()["t_s"], clients=len(lab.hub))
        return OrjsonResponse(Health.model_validate(body).model_dump(), status_code=503)
    state = lab.state()
    return {"status": "ok", "t_s": state["t_s"], "running": state["running"],
            "clients": state["clients"], "view": view}
