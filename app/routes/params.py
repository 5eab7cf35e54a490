"""``GET`` and ``PATCH /api/params``: the one way parameters change.

The ``PATCH`` body is read only after the token check, so FastAPI does not parse it; its OpenAPI is
the generated :data:`app.models.ParamsPatch` schema, and its values are validated once, by
:func:`sim_core.params.apply_changes` (through :class:`app.control.Control`), whose
``"<field>: <reason>"`` messages come back as 422. Answers are checked against
:data:`app.models.Params`.
"""

from __future__ import annotations

from typing import Any

from fastapi import APIRouter, Depends, Request

from ..lab import LabUnavailableError
from ..models import Params, params_patch_openapi
from ..schemas import OrjsonResponse, error_responses, value_error_detail
from .deps import LabDep, read_json_object, require_token

router = APIRouter(tags=["params"])

_ERRORS = error_responses(400, 403, 408, 413, 415, 422, 503)


@router.get("/params", response_model=Params, responses=error_responses(403, 503))
async def get_params(lab: LabDep) -> Any:
    """Every flat parameter of the live flight, plus ``speed`` (the real-time factor)."""
    return lab.params()


@router.patch("/params", response_model=Params, responses=_ERRORS,
              dependencies=[Depends(require_token)], openapi_extra=params_patch_openapi())
async def patch_params(request: Request, lab: LabDep) -> Any:
    """Change any subset of the flat parameters (and ``speed``), all or nothing.

    The change is applied between two steps, before the answer (all parameters, as ``GET``).
    Booleans must be JSON booleans, choices JSON strings, numbers finite JSON numbers. The token is
    checked before the body is read.
    """
    try:
        changes = await read_json_object(request, "mapping parameter names to values")
        return lab.update_params(changes)
    except LabUnavailableError as exc:
        return OrjsonResponse({"detail": value_error_detail(str(exc), where="server")},
                              status_code=503)
    except ValueError as exc:
        return OrjsonResponse({"detail": value_error_detail(str(exc))}, status_code=422)
