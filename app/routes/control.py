"""``POST /api/control``, ``POST /api/preset``, ``GET /api/state``, ``GET /api/presets`` and
``GET /api/access``."""

from __future__ import annotations

from typing import Any

from fastapi import APIRouter, Depends, Request
from pydantic import BaseModel, ValidationError

from ..lab import LabConflictError, LabUnavailableError
from ..schemas import (
    AccessResponse,
    ControlRequest,
    ErrorResponse,
    OrjsonResponse,
    PresetRequest,
    PresetsResponse,
    State,
    error_responses,
    format_errors,
    presets_info,
    value_error_detail,
)
from .deps import LabDep, access, read_json_object, require_token

router = APIRouter(tags=["control"])

_ERRORS = error_responses(400, 403, 408, 413, 415, 422, 503)


#: The answer to a request the lab's present state rules out (e.g. the timeline while running).
CONFLICT = {409: {"model": ErrorResponse,
                  "description": "not now: the lab's state rules it out (the reason says why)"}}


def body_openapi(model: type[BaseModel], example: dict[str, Any], *,
                 required: bool = True) -> dict[str, Any]:
    """``openapi_extra`` documenting a JSON body that the route parses itself (after the token)."""
    return {"requestBody": {"required": required, "content": {"application/json": {
        "schema": model.model_json_schema(), "example": example}}}}


async def _parsed(request: Request, model: type[BaseModel], optional: bool) -> Any:
    """The body validated as ``model``; ValueError / ValidationError as for any bad input."""
    if optional and not await request.body():
        return model.model_validate({})
    data = await read_json_object(request)
    return model.model_validate(data)


async def run_action(request: Request, model: type[BaseModel], call: Any, *,
                     optional: bool = False) -> Any:
    """``call(body)`` (checked by the route's response model) or the refusal: 422 for bad input,
    409 when the lab's state rules the action out, 503 without the loop.

    Parameters
    ----------
    optional : bool
        An empty body reads as ``{}``.
    """
    try:
        body = await _parsed(request, model, optional)
        return call(body)
    except ValidationError as exc:
        errors = [{**e, "loc": ("body", *e.get("loc", ()))} for e in exc.errors()]
        return OrjsonResponse({"detail": format_errors(errors)}, status_code=422)
    except LabUnavailableError as exc:
        return OrjsonResponse({"detail": value_error_detail(str(exc), where="server")},
                              status_code=503)
    except LabConflictError as exc:
        return refusal(exc, 409)
    except ValueError as exc:
        return refusal(exc, 422)


def refusal(exc: Exception, status: int, where: str = "body") -> OrjsonResponse:
    """The error answer for a ``"<field>: <reason>"`` exception."""
    return OrjsonResponse({"detail": value_error_detail(str(exc), where=where)},
                          status_code=status)


@router.get("/state", response_model=State, responses=error_responses(403, 503))
async def get_state(lab: LabDep) -> Any:
    """Running flag, simulated time, speed, measured real-time factor, clients, faults, timing."""
    return lab.state()


@router.post("/control", response_model=State, responses=_ERRORS,
             dependencies=[Depends(require_token)],
             openapi_extra=body_openapi(ControlRequest, {"action": "reset", "seed": 7}))
async def control(request: Request, lab: LabDep) -> Any:
    """``start`` | ``pause`` | ``step`` (pause, then one frame) | ``reset`` (t = 0, optional seed).

    Body: ``{"action": ..., "seed": optional}`` (:class:`~app.schemas.ControlRequest`), read only
    after the token check.
    """
    return await run_action(request, ControlRequest,
                      lambda body: lab.run_control(body.action, body.seed))


@router.post("/preset", response_model=State, responses=_ERRORS,
             dependencies=[Depends(require_token)],
             openapi_extra=body_openapi(PresetRequest, {"name": "paper"}))
async def preset(request: Request, lab: LabDep) -> Any:
    """Restart the flight from a named scenario (always with the fixed-gain twin).

    Body: ``{"name": ..., "seed": optional}`` (:class:`~app.schemas.PresetRequest`).
    """
    return await run_action(request, PresetRequest, lambda body: lab.preset(body.name, body.seed))


@router.get("/presets", response_model=PresetsResponse, responses=error_responses(403))
async def presets() -> Any:
    """The named scenarios ``POST /api/preset`` accepts, with what to watch in each."""
    return {"presets": presets_info()}


@router.get("/access", tags=["access"], response_model=AccessResponse,
            responses=error_responses(403))
async def get_access(request: Request) -> Any:
    """``{"control": may this client change anything, "token_required": is a lab token set}``.

    The same object is the ``access`` field of the websocket's ``hello``.
    """
    return access(request)
