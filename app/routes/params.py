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
    OrjsonResponse,
    error_responses,
    params_patch_openapi,
    value_error_detail,
)
from .deps import RunnerDep, read_json_object, require_token

router = APIRouter(tags=["params"])

_ERRORS = error_responses(400, 403, 408, 413, 415, 422, 503)


@router.get("/params", response_model=dict[str, Any], responses=error_responses(403, 503))
async def get_params(runner: RunnerDep) -> OrjsonResponse:
    """Every flat parameter of the live flight, plus ``speed`` (the real-time factor)."""
    return OrjsonResponse(runner.params())


@router.patch("/params", response_model=dict[str, Any], responses=_ERRORS,
              dependencies=[Depends(require_token)], openapi_extra=params_patch_openapi())
async def patch_params(request: Request, runner: RunnerDep) -> OrjsonResponse:
    """Change any subset of the flat parameters (and ``speed``), all or nothing.

    The change is validated at once and applied by the loop between two steps; the answer (all
    parameters, as ``GET``) comes once it is in effect. Booleans must be JSON booleans, choices JSON
    strings, numbers finite JSON numbers. The token is checked before the body is read.
    """
    try:
        changes = await read_json_object(request, "mapping parameter names to values")
        params = await runner.update_params(changes)
    except RunnerUnavailableError as exc:
        return OrjsonResponse({"detail": value_error_detail(str(exc), where="server")},
                              status_code=503)
    except ValueError as exc:
        return OrjsonResponse({"detail": value_error_detail(str(exc))}, status_code=422)
    return OrjsonResponse(params)
