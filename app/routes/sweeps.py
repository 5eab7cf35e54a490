"""``/api/sweeps``: start, follow, cancel and list the dashboard's sweeps; their maps and Parquet.

Thin: the request is validated here (pydantic, then the one parameter validator through
:mod:`sim_core.sweep`) and handed to :class:`app.sweeps.SweepManager`. Starting and cancelling
change the lab's work, so they need the token, like every control route; reading does not.
"""

from __future__ import annotations

import re
from typing import Annotated, Any, Literal

from fastapi import APIRouter, Depends, Query, Request
from fastapi.responses import FileResponse
from pydantic import BaseModel, ConfigDict, Field, ValidationError

from sim_core.params import CHANNELS, SPEC
from sim_core.sweep import SweepError

from ..schemas import (
    ErrorResponse,
    OrjsonResponse,
    error_responses,
    format_errors,
    value_error_detail,
)
from ..sweeps import (
    DEFAULT_REQUEST,
    MAX_DURATION_S,
    SweepBusyError,
    SweepManager,
    SweepNotFoundError,
    api_message,
    cli_command,
    spec_from_live,
)
from .deps import LabDep, read_json_object, require_token

router = APIRouter(tags=["sweeps"])

_BUSY: dict[int | str, dict[str, Any]] = {
    409: {"model": ErrorResponse, "description": "another sweep runs, or none runs to cancel"}}
_NOT_FOUND: dict[int | str, dict[str, Any]] = {
    404: {"model": ErrorResponse, "description": "no finished sweep has this id"}}
_CHANGE_ERRORS = {**error_responses(400, 403, 408, 413, 415, 422, 503), **_BUSY}
#: Values one axis of a dashboard sweep may hold.
MAX_AXIS_VALUES: int = 50

Scalar = bool | int | float | str


class SweepAxis(BaseModel):
    """One axis: a flat parameter and its values, listed or as ``start``, ``stop``, ``count``."""

    model_config = ConfigDict(extra="forbid")
    name: str = Field(max_length=64)
    values: list[Scalar] | None = Field(None, min_length=1, max_length=MAX_AXIS_VALUES)
    start: float | None = None
    stop: float | None = None
    count: int | None = Field(None, ge=1, le=MAX_AXIS_VALUES)


class SweepRequest(BaseModel):
    """``POST /api/sweeps``: up to two axes over the live parameters (or over a preset's, with
    ``scenario``), seeds, duration, sets."""

    model_config = ConfigDict(extra="forbid")
    scenario: str | None = Field(
        None, max_length=64, description="a preset to sweep from (its values, not the live "
        "flight's); absent: the live flight's preset and parameters")
    axes: list[SweepAxis] = Field(default_factory=list, max_length=2)
    seeds: int = Field(1, ge=1, le=1000)
    duration_s: float = Field(20.0, gt=0.0, le=MAX_DURATION_S)
    sets: dict[str, Scalar] = Field(default_factory=dict, max_length=len(SPEC))


class SweepStatus(BaseModel):
    """The running (or last) sweep."""

    id: str | None
    state: Literal["idle", "running", "done", "cancelled", "failed"]
    done: int
    total: int
    elapsed_s: float
    error: str | None
    max_flights: int
    duration_s: float | None = None
    spec: dict[str, Any] | None = None


class SweepRecord(BaseModel):
    """A finished sweep."""

    id: str
    spec: dict[str, Any]
    flights: int
    executor: str | None = Field(None, description="where the flights ran: the dashboard's own "
                                 "process or a Dask scheduler (dask tcp://host:port)")
    wall_time_s: float
    flight_s_per_s: float | None
    live: dict[str, Any]
    request: dict[str, Any]
    command: str
    parquet: str


class SweepList(BaseModel):
    """``GET /api/sweeps``: ``default`` is the sweep the form proposes (a ``POST`` body) and
    ``default_command`` the same sweep on the command line."""

    current: SweepStatus
    sweeps: list[SweepRecord]
    default: dict[str, Any]
    default_command: str
    limits: dict[str, dict[str, float]] = Field(
        description="the form's number ranges, from the request model: seeds and duration_s, "
                    "each {min, max, step} (step only for integers)")


def form_limits() -> dict[str, dict[str, float]]:
    """The ranges of the form's numbers, read off :class:`SweepRequest`'s own constraints."""
    props = SweepRequest.model_json_schema()["properties"]
    out: dict[str, dict[str, float]] = {}
    for name in ("seeds", "duration_s"):
        p = props[name]
        limit = {"min": p.get("minimum", p.get("exclusiveMinimum")), "max": p["maximum"]}
        if p.get("type") == "integer":
            limit["step"] = 1
        out[name] = limit
    return out


def _inline_refs(schema: dict[str, Any]) -> dict[str, Any]:
    """``schema`` with every ``#/$defs/...`` reference replaced by its definition and ``$defs``
    dropped: pydantic's references are local to its own document and do not resolve inside
    the OpenAPI document they are pasted into (the models here are not recursive)."""
    defs = schema.get("$defs", {})

    def walk(node: Any) -> Any:
        if isinstance(node, dict):
            ref = node.get("$ref")
            if isinstance(ref, str) and ref.startswith("#/$defs/"):
                return walk(defs[ref.removeprefix("#/$defs/")])
            return {k: walk(v) for k, v in node.items() if k != "$defs"}
        if isinstance(node, list):
            return [walk(v) for v in node]
        return node

    return walk(schema)


def get_sweeps(request: Request, lab: LabDep) -> SweepManager:
    """The app's sweep manager, made on first use; it publishes on the lab's hub."""
    manager: SweepManager | None = getattr(request.app.state, "sweeps", None)
    if manager is None:
        manager = SweepManager(lambda kind, message: lab.hub.publish(kind, message))
        request.app.state.sweeps = manager
    return manager


SweepsDep = Annotated[SweepManager, Depends(get_sweeps)]


def _refusal(exc: Exception) -> OrjsonResponse:
    if isinstance(exc, ValidationError):
        errors = [{**e, "loc": ("body", *e.get("loc", ()))} for e in exc.errors()]
        return OrjsonResponse({"detail": format_errors(errors)}, status_code=422)
    if isinstance(exc, SweepBusyError | SweepNotFoundError):
        return OrjsonResponse({"detail": value_error_detail(str(exc))}, status_code=409)
    return OrjsonResponse({"detail": value_error_detail(api_message(str(exc)))},
                          status_code=422)


@router.get("/sweeps", response_model=SweepList, responses=error_responses(503))
async def list_sweeps(sweeps: SweepsDep) -> Any:
    """The running (or last) sweep and every finished one, newest first."""
    return {"current": sweeps.status(), "sweeps": sweeps.finished(), "default": DEFAULT_REQUEST,
            "default_command": cli_command(DEFAULT_REQUEST), "limits": form_limits()}


@router.post("/sweeps", response_model=SweepStatus, status_code=202,
             responses=_CHANGE_ERRORS, dependencies=[Depends(require_token)],
             openapi_extra={"requestBody": {"required": True, "content": {"application/json": {
                 "schema": _inline_refs(SweepRequest.model_json_schema()),
                 "example": DEFAULT_REQUEST}}}})
async def start_sweep(request: Request, lab: LabDep, sweeps: SweepsDep) -> Any:
    """Start a sweep over up to two axes from the live parameters (one at a time, capped).

    Progress goes out on the websocket as ``{"type": "sweep", "sweep": status}`` messages.
    409 while another sweep runs; 422 naming the field past the cap or for a bad value.
    """
    try:
        body = SweepRequest.model_validate(await read_json_object(request))
        spec, live = spec_from_live(
            lab.control.sim.config, lab.control.preset_name,
            axes=[a.model_dump(exclude_none=True) for a in body.axes], seeds=body.seeds,
            duration_s=body.duration_s, sets=body.sets, scenario=body.scenario)
        return sweeps.start(spec, live=live, request=body.model_dump(exclude_none=True))
    except (ValidationError, SweepBusyError, ValueError) as exc:
        return _refusal(exc)


@router.post("/sweeps/cancel", response_model=SweepStatus, responses=_CHANGE_ERRORS,
             dependencies=[Depends(require_token)])
async def cancel_sweep(sweeps: SweepsDep) -> Any:
    """Cancel the running sweep (409 if none runs)."""
    try:
        return sweeps.cancel()
    except SweepNotFoundError as exc:
        return _refusal(exc)


def _finished(call: Any) -> Any:
    try:
        return call()
    except SweepNotFoundError as exc:
        return OrjsonResponse({"detail": value_error_detail(str(exc), where="path")},
                              status_code=404)
    except SweepError as exc:
        return OrjsonResponse({"detail": value_error_detail(str(exc), where="query")},
                              status_code=422)


@router.get("/sweeps/{sweep_id}", response_model=SweepRecord, responses=_NOT_FOUND)
async def get_sweep(sweep_id: str, sweeps: SweepsDep) -> Any:
    """A finished sweep: its spec, size, speed and the live params it started from."""
    return _finished(lambda: sweeps.record(sweep_id))


_SAFE_AXIS = re.compile(r"[A-Za-z][A-Za-z0-9_]{0,63}")


@router.get("/sweeps/{sweep_id}/map", responses={**_NOT_FOUND, **error_responses(422)})
async def get_map(sweep_id: str, sweeps: SweepsDep,
                  x: Annotated[str | None, Query(pattern=_SAFE_AXIS.pattern)] = None,
                  y: Annotated[str | None, Query(pattern=_SAFE_AXIS.pattern)] = None,
                  channel: Annotated[Literal[CHANNELS], Query()] = "roll") -> Any:  # type: ignore[valid-type]
    """The robustness map over ``x`` (and ``y``): medians, ratio, failure boundary, spread,
    and the flight that stands for each cell (NaN as ``null``)."""
    return _finished(lambda: sweeps.map(sweep_id, x, y, channel))


@router.get("/sweeps/{sweep_id}/results.parquet", response_class=FileResponse,
            responses=_NOT_FOUND)
async def get_parquet(sweep_id: str, sweeps: SweepsDep) -> Any:
    """The sweep's ``results.parquet``: one row per (combination, seed, control)."""
    result = _finished(lambda: sweeps.parquet(sweep_id))
    if isinstance(result, OrjsonResponse):
        return result
    return FileResponse(result, media_type="application/vnd.apache.parquet",
                        filename=f"sweep-{sweep_id}.parquet")
