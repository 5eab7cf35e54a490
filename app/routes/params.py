"""``GET`` and ``PATCH /api/params``: the one way parameters change.

The ``PATCH`` body is parsed by hand rather than by a pydantic model: the set of names is the
engine's (:data:`sim_core.params.FLAT_PARAMS`), every value is checked by
:func:`sim_core.params.apply_changes`, and JSON's non-standard ``NaN``/``Infinity`` literals must be
refused as ``"<field>: must be finite"`` rather than accepted or echoed.
"""

from __future__ import annotations

from typing import Any

from fastapi import APIRouter, Depends, Request

from ..runner import RunnerUnavailableError
from ..schemas import (
    ErrorResponse,
    OrjsonResponse,
    params_patch_openapi,
    parse_json,
    value_error_detail,
)
from .deps import RunnerDep, require_token

router = APIRouter(tags=["params"])

_ERRORS: dict[int | str, dict[str, Any]] = {
    403: {"model": ErrorResponse, "description": "no lab token (a viewer) or a foreign origin"},
    413: {"model": ErrorResponse, "description": "body larger than 64 KiB"},
    415: {"model": ErrorResponse, "description": "body is not application/json"},
    422: {"model": ErrorResponse, "description": "a field is unknown, of the wrong type, not "
                                                 "finite or out of range; nothing was changed"},
}


def is_json_content_type(value: str | None) -> bool:
    """True for ``application/json`` (any parameters) and ``application/*+json``."""
    if not value:
        return False
    mime = value.split(";", 1)[0].strip().lower()
    return mime == "application/json" or (mime.startswith("application/")
                                          and mime.endswith("+json"))


@router.get("/params", response_model=dict[str, Any])
async def get_params(runner: RunnerDep) -> OrjsonResponse:
    """Every flat parameter of the live flight, plus ``speed`` (the real-time factor)."""
    return OrjsonResponse(runner.params())


@router.patch("/params", response_model=dict[str, Any], responses=_ERRORS,
              dependencies=[Depends(require_token)], openapi_extra=params_patch_openapi())
async def patch_params(request: Request, runner: RunnerDep) -> OrjsonResponse:
    """Change any subset of the flat parameters (and ``speed``), all or nothing.

    The change is validated at once and applied by the loop between two steps; the answer (all
    parameters, as ``GET``) comes once it is in effect. Booleans must be JSON booleans, choices JSON
    strings, numbers finite JSON numbers.
    """
    if not is_json_content_type(request.headers.get("content-type")):
        return OrjsonResponse({"detail": [{"loc": ["header", "content-type"],
                                           "msg": "content-type: must be application/json",
                                           "type": "unsupported_media_type"}]},
                              status_code=415)
    body = await request.body()
    try:
        changes = parse_json(body)
        if not isinstance(changes, dict):
            raise ValueError("body: must be a JSON object mapping parameter names to values")
        params = await runner.update_params(changes)
    except RunnerUnavailableError as exc:
        return OrjsonResponse({"detail": str(exc)}, status_code=503)
    except ValueError as exc:
        return OrjsonResponse({"detail": value_error_detail(str(exc))}, status_code=422)
    return OrjsonResponse(params)
