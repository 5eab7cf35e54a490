"""``POST /api/control``, ``POST /api/preset``, ``GET /api/state``, ``GET /api/presets`` and
``GET /api/access``."""

from __future__ import annotations

from typing import Any

from fastapi import APIRouter, Depends, Request

from ..runner import RunnerUnavailableError
from ..schemas import (
    ControlRequest,
    ErrorResponse,
    OrjsonResponse,
    PresetRequest,
    PresetsResponse,
    State,
    presets_info,
    value_error_detail,
)
from .deps import RunnerDep, access, require_token

router = APIRouter(tags=["control"])

_ERRORS: dict[int | str, dict[str, Any]] = {
    403: {"model": ErrorResponse, "description": "no lab token (a viewer) or a foreign origin"},
    422: {"model": ErrorResponse, "description": "bad action, name or seed; nothing changed"},
}


async def _run(call: Any) -> OrjsonResponse:
    try:
        return OrjsonResponse(await call)
    except RunnerUnavailableError as exc:
        return OrjsonResponse({"detail": str(exc)}, status_code=503)
    except ValueError as exc:
        return OrjsonResponse({"detail": value_error_detail(str(exc))}, status_code=422)


@router.get("/state", response_model=State)
async def get_state(runner: RunnerDep) -> OrjsonResponse:
    """Running flag, simulated time, speed, measured real-time factor, clients, faults, timing."""
    return OrjsonResponse(runner.state())


@router.post("/control", response_model=State, responses=_ERRORS,
             dependencies=[Depends(require_token)])
async def control(body: ControlRequest, runner: RunnerDep) -> OrjsonResponse:
    """``start`` | ``pause`` | ``step`` (pause, then one frame) | ``reset`` (t = 0, optional seed)."""
    return await _run(runner.control(body.action, body.seed))


@router.post("/preset", response_model=State, responses=_ERRORS,
             dependencies=[Depends(require_token)])
async def preset(body: PresetRequest, runner: RunnerDep) -> OrjsonResponse:
    """Restart the flight from a named scenario (always with the fixed-gain twin)."""
    return await _run(runner.preset(body.name, body.seed))


@router.get("/presets", response_model=PresetsResponse)
async def presets() -> OrjsonResponse:
    """The named scenarios ``POST /api/preset`` accepts."""
    return OrjsonResponse({"presets": presets_info()})


@router.get("/access", tags=["access"])
async def get_access(request: Request) -> OrjsonResponse:
    """``{"control": may this client change anything, "token_required": is a lab token set}``.

    The same object is the ``access`` field of the websocket's ``hello``.
    """
    return OrjsonResponse(access(request))
