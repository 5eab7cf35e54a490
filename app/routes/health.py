"""``GET /api/health``: liveness for scripts, tests and the dashboard's status line."""

from __future__ import annotations

from fastapi import APIRouter, Request

from ..runner import Runner
from ..schemas import ErrorResponse, Health, OrjsonResponse

router = APIRouter(tags=["health"])


@router.get("/health", response_model=Health, responses={
    503: {"model": Health, "description": "the simulation loop is not running"},
    403: {"model": ErrorResponse, "description": "Host not allowed (open mode)"}})
async def health(request: Request) -> OrjsonResponse:
    """``{"status": "ok", "t_s", "running", "clients"}``; 503 with ``"error"`` if the loop is down."""
    runner: Runner | None = getattr(request.app.state, "runner", None)
    if runner is None or not runner.alive:
        body = {"status": "error", "t_s": 0.0, "running": False, "clients": 0}
        if runner is not None:
            body.update(t_s=runner.state()["t_s"], clients=runner.clients)
        return OrjsonResponse(body, status_code=503)
    state = runner.state()
    return OrjsonResponse({"status": "ok", "t_s": state["t_s"], "running": state["running"],
                           "clients": state["clients"]})
