"""Request and response models of the REST and websocket API, and the one validation vocabulary.

Every refusal, whichever way it arrives (REST body, websocket message), is reported as the text
``"<field>: <reason>"``; over REST it is wrapped as FastAPI's usual 422 body::

    {"detail": [{"loc": ["body", "noise_deg"],
                 "msg": "noise_deg: must be between 0 and 10, got 99",
                 "type": "value_error"}]}

The client's input is never echoed back: FastAPI's default ``input`` and ``ctx`` keys are dropped,
unknown names are reported as ``"params: unknown parameter name"``, a ``", got ..."`` tail or a quoted
value in a message is removed (:func:`without_echo`), control characters and lone surrogates are
replaced (:func:`safe_text`), and messages are cut to :data:`MAX_MESSAGE_CHARS`.
"""

from __future__ import annotations

import json
import math
import re
from collections.abc import Iterable, Mapping
from typing import Any, Literal

import orjson
from pydantic import BaseModel, ConfigDict, Field
from starlette.responses import JSONResponse

from sim_core import scenarios

#: Largest request body (REST) or websocket message accepted, bytes.
MAX_BODY_BYTES: int = 64 * 1024
#: Error messages longer than this are cut (with an ellipsis).
MAX_MESSAGE_CHARS: int = 300
#: Real-time speed factors accepted by ``PATCH /api/params {"speed": ...}``.
SPEED_MIN: float = 0.25
SPEED_MAX: float = 10.0
#: Largest seed accepted (the CLI's bound).
SEED_MAX: int = 2**63 - 1
#: Integer literals longer than this many digits are read as a number too large for any field.
MAX_INT_DIGITS: int = 400
#: Request ids (websocket ``id``) echoed in replies: short tokens or JSON-safe integers only.
_SAFE_ID = re.compile(r"[A-Za-z0-9_.:-]{1,64}")
ID_INT_MAX: int = 2**53

Action = Literal["start", "pause", "step", "reset"]
PresetName = Literal[tuple(scenarios.NAMES)]  # type: ignore[valid-type]


# --------------------------------------------------------------------------------------------
# JSON in and out
# --------------------------------------------------------------------------------------------


def dumps(obj: Any) -> bytes:
    """Encode ``obj`` as JSON with orjson; NaN and infinities become ``null``.

    Parameters
    ----------
    obj : Any
        Plain data (dicts, lists, numbers, strings, numpy arrays and scalars).

    Returns
    -------
    bytes
        UTF-8 JSON, never containing the non-standard ``NaN``/``Infinity`` tokens.
    """
    try:
        return orjson.dumps(obj, option=orjson.OPT_SERIALIZE_NUMPY)
    except (orjson.JSONEncodeError, TypeError):
        # A lone surrogate or an integer beyond 64 bits that slipped into a message: never a 500.
        return orjson.dumps(_json_safe(obj), option=orjson.OPT_SERIALIZE_NUMPY)


def _json_safe(obj: Any, depth: int = 0) -> Any:
    if depth > 64:
        return None
    if isinstance(obj, str):
        return safe_text(obj, limit=None)
    if isinstance(obj, bool) or obj is None or isinstance(obj, float):
        return obj
    if isinstance(obj, int):
        return obj if -(2**63) <= obj < 2**64 else None
    if isinstance(obj, Mapping):
        return {safe_text(str(k), limit=None): _json_safe(v, depth + 1) for k, v in obj.items()}
    if isinstance(obj, list | tuple):
        return [_json_safe(v, depth + 1) for v in obj]
    return obj


class OrjsonResponse(JSONResponse):
    """A JSON response rendered by :func:`dumps` (NaN-safe, numpy-aware)."""

    def render(self, content: Any) -> bytes:
        """Serialize ``content``."""
        return dumps(content)


def parse_json(data: str | bytes | bytearray) -> Any:
    """Parse a client's JSON text; ``NaN``/``Infinity`` literals become float NaN/inf.

    Python's :mod:`json` accepts those non-standard literals; they are kept as non-finite floats so
    that the field's own check refuses them with ``"<field>: must be finite"`` instead of a vague
    syntax error.

    Parameters
    ----------
    data : str or bytes
        The raw text (bytes in UTF-8, UTF-16 or UTF-32).

    Returns
    -------
    Any
        The decoded value.

    Raises
    ------
    ValueError
        ``"body: not valid JSON (<reason>)"`` for malformed text, bad encodings, nesting too deep
        or integers too long to convert.
    """
    try:
        return json.loads(data, parse_constant=float, parse_int=_parse_int)
    except json.JSONDecodeError as exc:
        raise ValueError(f"body: not valid JSON ({exc.msg} at position {exc.pos})") from None
    except UnicodeDecodeError:
        raise ValueError("body: not valid JSON (text is not valid UTF-8)") from None
    except RecursionError:
        raise ValueError("body: not valid JSON (nested too deeply)") from None
    except ValueError:
        raise ValueError("body: not valid JSON") from None


def _parse_int(text: str) -> int:
    """JSON integer literal -> int; one with more than :data:`MAX_INT_DIGITS` digits -> 10**400.

    So ``{"speed": 1000...0}`` of any length reaches the field's own check (``"speed: out of
    range"``) instead of Python's integer-conversion limit.
    """
    digits = len(text) - (text[:1] == "-")
    if digits > MAX_INT_DIGITS:
        return -(10**MAX_INT_DIGITS) if text.startswith("-") else 10**MAX_INT_DIGITS
    return int(text)


# --------------------------------------------------------------------------------------------
# errors
# --------------------------------------------------------------------------------------------


def clip(text: str, limit: int = MAX_MESSAGE_CHARS) -> str:
    """``text`` cut to ``limit`` characters (an ellipsis marks a cut)."""
    return text if len(text) <= limit else text[: limit - 1] + "…"


_UNSAFE_CHARS = re.compile(r"[\x00-\x1f\x7f-\x9f\ud800-\udfff\u2028\u2029\u202a-\u202e"
                           r"\u2066-\u2069]")


def safe_text(text: str, limit: int | None = MAX_MESSAGE_CHARS) -> str:
    """``text`` with control characters, lone surrogates and bidi overrides replaced by U+FFFD.

    Safe to encode as UTF-8 JSON and to print in a log or a terminal; cut to ``limit``.
    """
    cleaned = _UNSAFE_CHARS.sub("\ufffd", text)
    return cleaned if limit is None else clip(cleaned, limit)


_GOT_TAIL = re.compile(r",?\s+got\s.*$", re.DOTALL)
_QUOTED = re.compile(r"'[^']*'|\"[^\"]*\"")


def without_echo(message: str, *, quoted: bool = True) -> str:
    """A ``"<field>: <reason>"`` message without any part that could repeat the client's input.

    A ``", got <value>"`` tail and (with ``quoted``) quoted text are dropped; what remains is made
    :func:`safe_text`. The field name is kept only if it looks like an identifier. Pydantic's
    messages quote the expected values, never the input: they are passed with ``quoted=False``.
    """
    field, sep, reason = message.partition(": ")
    if not sep or not re.fullmatch(r"[A-Za-z_][A-Za-z0-9_.]{0,99}", field):
        field, reason = "body", message if not sep else reason
    reason = _GOT_TAIL.sub("", reason)
    if quoted:
        reason = _QUOTED.sub("(value)", reason)
    reason = reason.strip() or "invalid value"
    return safe_text(f"{field}: {reason}")


def safe_id(value: Any) -> str | int | None:
    """A websocket request ``id`` that may be echoed: a short token or a JSON-safe integer."""
    if isinstance(value, bool):
        return None
    if isinstance(value, int) and -ID_INT_MAX <= value <= ID_INT_MAX:
        return value
    if isinstance(value, str) and _SAFE_ID.fullmatch(value):
        return value
    return None


def field_of(message: str) -> str:
    """The field named at the start of a ``"<field>: <reason>"`` message (``"body"`` if none)."""
    name, sep, _ = message.partition(": ")
    if sep and name and " " not in name:
        return clip(name, 100)
    return "body"


def value_error_detail(message: str, *, where: str = "body") -> list[dict[str, Any]]:
    """The 422 ``detail`` list for one ``"<field>: <reason>"`` message.

    Parameters
    ----------
    message : str
        The error text, e.g. from :func:`sim_core.params.apply_changes`.
    where : str
        First element of ``loc`` (``"body"`` or ``"query"``).

    Returns
    -------
    list of dict
        ``[{"loc": [where, field], "msg": message, "type": "value_error"}]``; ``loc`` is just
        ``[where]`` when the message concerns the whole body.
    """
    message = without_echo(message)
    field = field_of(message)
    loc = [where] if field == where else [where, field]
    return [{"loc": loc, "msg": message, "type": "value_error"}]


def format_errors(errors: Iterable[Mapping[str, Any]]) -> list[dict[str, Any]]:
    """Pydantic/FastAPI validation errors as ``{"loc", "msg", "type"}`` without the input.

    ``msg`` becomes ``"<field>: <reason>"`` with the reason's first letter in lower case, e.g.
    ``"seed: input should be a valid integer"``.

    Parameters
    ----------
    errors : iterable of mapping
        ``ValidationError.errors()`` or ``RequestValidationError.errors()``.

    Returns
    -------
    list of dict
        JSON-safe error items.
    """
    out: list[dict[str, Any]] = []
    for err in errors:
        raw_loc = tuple(err.get("loc", ()) or ())
        if err.get("type") == "extra_forbidden" and raw_loc:
            # The last part is the client's own key: never repeated.
            raw_loc = raw_loc[:-1] or ("body",)
            err = {**err, "msg": "unknown field (not one of the documented fields)"}
        loc: list[str | int] = [p if isinstance(p, int) else safe_text(str(p), 100)
                                for p in raw_loc]
        names = [str(p) for p in loc
                 if not isinstance(p, int) and p not in ("body", "query", "path", "header")]
        field = ".".join(names) or (str(loc[0]) if loc else "body")
        reason = str(err.get("msg", "invalid value"))
        reason = reason.removeprefix("Value error, ")
        reason = reason[:1].lower() + reason[1:]
        if tuple(raw_loc) == ("body",) and err.get("type") in ("model_attributes_type",
                                                               "dict_type", "missing"):
            reason = "must be a JSON object (sent as Content-Type: application/json)"
        ctx = err.get("ctx")
        if err.get("type") == "json_invalid" and isinstance(ctx, Mapping) and "error" in ctx:
            reason = f"not valid JSON ({clip(str(ctx['error']), 80)})"
        out.append({"loc": loc, "msg": without_echo(f"{field}: {reason}", quoted=False),
                    "type": str(err.get("type", "value_error"))})
    return out


def error_text(errors: Iterable[Mapping[str, Any]]) -> str:
    """All of :func:`format_errors`'s messages joined by ``"; "`` (for websocket replies)."""
    return clip("; ".join(item["msg"] for item in format_errors(errors)))


def check_speed(value: Any) -> float:
    """Validate a real-time speed factor.

    Raises
    ------
    ValueError
        ``"speed: <reason>"`` unless ``value`` is a finite number in [0.25, 10].
    """
    if isinstance(value, bool) or not isinstance(value, int | float):
        raise ValueError("speed: must be a number")
    if isinstance(value, float) and not math.isfinite(value):
        raise ValueError("speed: must be finite")
    # Compared as given: a huge integer literal must not be converted to float (OverflowError).
    if not SPEED_MIN <= value <= SPEED_MAX:
        raise ValueError(f"speed: must be between {SPEED_MIN:g} and {SPEED_MAX:g}")
    return float(value)


# --------------------------------------------------------------------------------------------
# models
# --------------------------------------------------------------------------------------------


class ErrorItem(BaseModel):
    """One refusal: where, why (``"<field>: <reason>"``) and a machine-readable type."""

    loc: list[str | int]
    msg: str
    type: str


class ErrorResponse(BaseModel):
    """The body of every 4xx and 503 answer: one or more ``"<field>: <reason>"`` items."""

    detail: list[ErrorItem]


class AccessResponse(BaseModel):
    """``GET /api/access`` and the ``access`` field of the websocket's ``hello``."""

    control: bool = Field(description="this client may change parameters and control the run")
    token_required: bool = Field(description="a lab token is configured")


class ParamSpecItem(BaseModel):
    """One parameter's declaration (``GET /api/spec``): what a control panel needs to show it."""

    model_config = ConfigDict(extra="allow")

    name: str


#: What every route may answer besides its own codes (documented in the OpenAPI).
_COMMON_ERRORS: dict[int, str] = {
    400: "malformed request (e.g. a bad Content-Length)",
    403: "Host not allowed (open mode), foreign Origin, or no lab token (a viewer)",
    408: "headers or body not received in time",
    413: "body larger than 64 KiB",
    415: "body is not application/json",
    422: "a field is unknown, of the wrong type, not finite or out of range; nothing changed",
    429: "too many downloads at once",
    503: "the simulation loop is not running or did not respond",
}


def error_responses(*codes: int) -> dict[int | str, dict[str, Any]]:
    """OpenAPI ``responses`` for ``codes``, each an :class:`ErrorResponse`."""
    return {code: {"model": ErrorResponse, "description": _COMMON_ERRORS[code]} for code in codes}


class Health(BaseModel):
    """``GET /api/health``."""

    status: Literal["ok", "error"]
    t_s: float
    running: bool
    clients: int
    # (deploy) the 3D view starts after the server answers: "starting" until it runs ("ready"),
    # "failed" if viser could not start, "off" without it (TETHERLAB_VISER=0).
    view: Literal["starting", "ready", "failed", "off"] = "off"


# -- the live lab's lessons, timeline and replay (owner: app/lab.py) --------------------------

LessonState = Literal["idle", "ready", "running", "paused", "done"]


class LessonBrief(BaseModel):
    """The ``lesson`` of the state: which lesson, its length and where it is."""

    name: str
    duration_s: float
    state: LessonState


class ReplayBrief(BaseModel):
    """The ``replay`` of the state: the file, its rows and time span, where the replay is."""

    name: str
    rows: int
    t0_s: float
    t1_s: float
    state: Literal["ready", "running", "paused", "done"]
    scenario: str | None = Field(None, description="the recorded run's preset, if the file "
                                 "names one")
    seed: int | None = Field(None, description="the recorded run's seed, if the file names it")


class ClaimInfo(BaseModel):
    """One claim of a lesson: its sentence and the comparison that checks it."""

    text: str
    metric: str
    args: dict[str, Any]
    op: str
    value: float
    unit: str


class LessonInfo(BaseModel):
    """One lesson (:func:`sim_core.lessons.lesson_info`)."""

    name: str
    title: str
    preset: str
    seed: int
    duration_s: float
    watch: list[str]
    claims: list[ClaimInfo]
    steps: list[str]
    questions: list[str]


class LessonsResponse(BaseModel):
    """``GET /api/lessons``."""

    lessons: list[LessonInfo]


class LessonCurrent(BaseModel):
    """``GET /api/lessons/current``: the lesson on the flight; its summary once ``done``."""

    model_config = ConfigDict(extra="allow")

    name: str | None
    title: str | None
    t_s: float = Field(description="simulated time of the next frame, s")
    duration_s: float | None
    state: LessonState
    changed: bool = Field(False, description="parameters were changed during the lesson")
    summary: dict[str, Any] | None = Field(
        None, description="once done: the summary.json numbers of `tetherlab run` for the "
                          "lesson's preset, seed and duration, and `claims` checked on the flight")
    report_url: str | None = None


class Mark(BaseModel):
    """One mark of the timeline."""

    t_s: float
    kind: Literal["param", "lesson", "preset", "reset"]
    text: str


class TimelineResponse(BaseModel):
    """``GET /api/timeline``: the buffered flight's time range and its marks."""

    t0_s: float
    t1_s: float
    marks: list[Mark]


class EmptyRequest(BaseModel):
    """A control action without options: the body may be empty or ``{}``."""

    model_config = ConfigDict(extra="forbid")


class TimelineRequest(BaseModel):
    """``POST /api/timeline``: show the buffered frame nearest ``t_s`` (only while paused)."""

    model_config = ConfigDict(extra="forbid")

    t_s: Any = Field(description="a time inside the buffered flight, s")


class TelemetryRows(BaseModel):
    """``GET /api/telemetry/rows``: the buffered flight, every ``stride``-th frame."""

    schema_id: int
    names: list[str]
    rows: list[list[float | None]]
    stride: int


class ReplayFile(BaseModel):
    """One recording under the data directory."""

    path: str = Field(description="relative to the data directory, with / separators")
    bytes: int
    modified_s: float = Field(description="modification time, seconds since the epoch")


class ReplayFiles(BaseModel):
    """``GET /api/replay/files``."""

    files: list[ReplayFile]


class ReplayPathRequest(BaseModel):
    """``POST /api/replay`` as JSON: a recording under the data directory."""

    model_config = ConfigDict(extra="forbid", strict=True)

    path: str = Field(max_length=1000, description="relative path of a .parquet file under "
                                                   "the data directory")


class State(BaseModel):
    """The run's state: ``GET /api/state``, control replies and websocket ``state`` messages."""

    running: bool = Field(description="the loop is stepping in real time")
    t_s: float = Field(description="simulated time of the next frame, s")
    speed: float = Field(description="real-time factor asked for (0.25..10)")
    rtf: float = Field(description="measured simulated seconds per wall second, last ~2 s")
    clients: int = Field(description="connected websocket clients")
    fault: int = Field(description="fault bits of the adaptive flight's latest frame")
    twin_fault: int = Field(description="fault bits of the fixed-gain twin's latest frame")
    preset: str = Field(description="preset the flight was last started from")
    seed: int
    epoch: int = Field(description="incremented on every reset or preset; frames carry it")
    error: str | None = Field(description="engine error that paused the run, if any")
    frames: int = Field(description="frames in the history buffer (telemetry.csv rows)")
    sample_time_s: float
    lateness_p99_ms: float = Field(description="99th percentile of tick lateness, last 500 ticks")
    skipped_ticks: int = Field(description="ticks skipped after overruns since start")
    dropped: int = Field(description="websocket messages dropped for slow clients since start")
    notices: list[str] = Field(default_factory=list,
                               description="physics notices, e.g. a climb limit of the motors")
    mode: Literal["live", "replay"] = Field(
        "live", description="stepping the simulation, or replaying a recorded file")
    lesson: LessonBrief | None = Field(None, description="the lesson on the flight (null: none)")
    replay: ReplayBrief | None = Field(None, description="the file being replayed (null: live)")
    cursor_t_s: float | None = Field(
        None, description="time of the frame the paused timeline shows (null: the live end)")


class SchemaField(BaseModel):
    """One telemetry signal."""

    name: str
    unit: str
    meaning: str


class SchemaResponse(BaseModel):
    """``GET /api/schema``: the frame's fields in column order."""

    fields: list[SchemaField]


class PresetInfo(BaseModel):
    """One named scenario."""

    name: str
    description: str
    watch: str = Field(default="", description="what to watch in this lesson preset")


class PresetsResponse(BaseModel):
    """``GET /api/presets``."""

    presets: list[PresetInfo]


class ControlRequest(BaseModel):
    """``POST /api/control`` and the websocket ``control`` message.

    ``start`` resumes real-time stepping; ``pause`` stops it; ``step`` pauses (if running) and
    advances exactly one frame; ``reset`` goes back to t = 0 with the current parameters, with
    ``seed`` replacing the random seed if given.
    """

    model_config = ConfigDict(extra="forbid", strict=True)

    action: Action
    seed: int | None = Field(default=None, ge=0, le=SEED_MAX,
                             description="new random seed (reset only; ignored otherwise)")


class PresetRequest(BaseModel):
    """``POST /api/preset`` and the websocket ``preset`` message: restart from a named scenario."""

    model_config = ConfigDict(extra="forbid", strict=True)

    name: PresetName = Field(description="one of " + ", ".join(scenarios.NAMES))
    seed: int | None = Field(default=None, ge=0, le=SEED_MAX,
                             description="random seed of the new flight (default: keep)")


def presets_info() -> list[dict[str, str]]:
    """Every preset's name, description and what to watch in it."""
    watch: Mapping[str, str] = getattr(scenarios, "WATCH", {})
    return [{"name": n, "description": scenarios.DESCRIPTIONS.get(n, ""), "watch": watch.get(n, "")}
            for n in scenarios.NAMES]


def spec_info() -> list[dict[str, Any]]:
    """The parameter declarations (:func:`sim_core.params.spec_dicts`; empty if absent), then
    those of the other ``/api/params`` names (:func:`app.models.api_spec_entries`)."""
    from sim_core import params as sim_params

    from .models import api_spec_entries

    spec_dicts = getattr(sim_params, "spec_dicts", None)
    return [*(spec_dicts() if spec_dicts is not None else []), *api_spec_entries()]
