"""``/api/lessons``: the declared lessons, running one, the current one and its report.

Running a lesson is a control action (the token and origin rules of ``POST /api/control``): it
restarts the flight at t = 0 with the lesson's preset and seed, flies at the current speed and
pauses at the lesson's ``duration_s``; then ``GET /api/lessons/current`` holds the summary
(``tetherlab run``'s ``summary.json`` numbers and the claims checked on the flight) and the link
to its report.
"""

from __future__ import annotations

from typing import Any

from fastapi import APIRouter, Depends, Request
from fastapi.responses import HTMLResponse, Response

from sim_core import lessons

from ..schemas import (
    EmptyRequest,
    ErrorResponse,
    LessonCurrent,
    LessonsResponse,
    error_responses,
)
from .control import body_openapi, refusal, run_action
from .deps import LabDep, require_token

router = APIRouter(tags=["lessons"])

#: The report's own policy: one self-contained page of inline plotly scripts, in a sandbox (an
#: opaque origin: it reaches neither the lab's API nor its cookie).
REPORT_CSP = ("default-src 'none'; script-src 'unsafe-inline'; style-src 'unsafe-inline'; "
              "img-src data: blob:; font-src data:; base-uri 'none'; form-action 'none'; "
              "frame-ancestors 'self'; sandbox allow-scripts allow-downloads allow-popups")

_NOT_FOUND: dict[int | str, dict[str, Any]] = {
    404: {"model": ErrorResponse, "description": "no lesson has this name"}}


@router.get("/lessons", response_model=LessonsResponse, responses=error_responses(403))
async def list_lessons() -> Any:
    """Every lesson: name, title, preset, seed, duration, what to watch, its claims (as data),
    the teacher's steps and the questions for the class."""
    return {"lessons": [lessons.lesson_info(lesson) for lesson in lessons.LESSONS.values()]}


@router.get("/lessons/current", response_model=LessonCurrent,
            response_model_exclude_unset=True, responses=error_responses(403, 503))
async def current_lesson(lab: LabDep) -> Any:
    """The lesson on the flight: ``name``, ``title``, ``t_s``, ``duration_s``, ``state``
    (``idle`` when there is none, ``ready``, ``running``, ``paused``, ``done``) and, once done,
    ``summary`` and ``report_url``."""
    return lab.lesson_current()


@router.get("/lessons/current/report.html", response_class=Response, response_model=None,
            responses={200: {"content": {"text/html": {"schema": {"type": "string"}}},
                             "description": "the report"},
                       404: {"model": ErrorResponse, "description": "no lesson is done"},
                       **error_responses(403, 503)})
async def lesson_report(lab: LabDep) -> Response:
    """The finished lesson's self-contained report (figures, summary, claims), built once."""
    try:
        text = await lab.lesson_report()
    except LookupError as exc:
        return refusal(exc, 404, where="path")
    return HTMLResponse(text, headers={"Content-Security-Policy": REPORT_CSP,
                                       "Cache-Control": "no-store"})


@router.post("/lessons/{name}/run", response_model=LessonCurrent,
             response_model_exclude_unset=True,
             responses={**error_responses(400, 403, 408, 413, 415, 422, 503), **_NOT_FOUND},
             dependencies=[Depends(require_token)],
             openapi_extra=body_openapi(EmptyRequest, {}, required=False))
async def run_lesson(name: str, request: Request, lab: LabDep) -> Any:
    """Restart at t = 0 with the lesson's preset and seed and run it at the current speed; it
    pauses at its ``duration_s``. Answers as ``GET /api/lessons/current``; 404 for an unknown
    name (the choices named, the name not repeated)."""
    if name not in lessons.LESSONS:
        return refusal(ValueError(f"name: must be one of {', '.join(lessons.NAMES)}"), 404,
                       where="path")
    return await run_action(request, EmptyRequest, lambda _: lab.run_lesson(name),
                            optional=True)
