"""Request and response models of the REST and websocket API, and the one validation vocabulary.

Every refusal, whichever way it arrives (REST body, websocket message), is reported as the text
``"<field>: <reason>"``; over REST it is wrapped as FastAPI's usual 422 body::

    {"detail": [{"loc": ["body", "noise_deg"],
                 "msg": "noise_deg: must be between 0 and 10, got 99",
                 "type": "value_error"}]}

The client's input is never echoed back in a separate field (FastAPI's default ``input`` and
``ctx`` keys are dropped), and messages are cut to :data:`MAX_MESSAGE_CHARS` so a long bad value
cannot be reflected in full.
"""

from __future__ import annotations

import json
import math
from collections.abc import Iterable, Mapping
from typing import Any, Literal

import orjson
from pydantic import BaseModel, ConfigDict, Field
from starlette.responses import JSONResponse

from sim_core import scenarios
from sim_core.params import BOOLEANS, CHOICES, INTEGERS, RANGES, SimConfig, flat_params

#: Largest request body (REST) or websocket message accepted, bytes.
MAX_BODY_BYTES: int = 64 * 1024
#: Error messages longer than this are cut (with an ellipsis).
MAX_MESSAGE_CHARS: int = 300
#: Real-time speed factors accepted by ``PATCH /api/params {"speed": ...}``.
SPEED_MIN: float = 0.25
SPEED_MAX: float = 10.0
#: Largest seed accepted (the CLI's bound).
SEED_MAX: int = 2**63 - 1

Action = Literal["start", "pause", "step", "reset"]
ACTIONS: tuple[str, ...] = ("start", "pause", "step", "reset")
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
    return orjson.dumps(obj, option=orjson.OPT_SERIALIZE_NUMPY)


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
        return json.loads(data, parse_constant=float)
    except json.JSONDecodeError as exc:
        raise ValueError(f"body: not valid JSON ({exc.msg} at position {exc.pos})") from None
    except UnicodeDecodeError:
        raise ValueError("body: not valid JSON (text is not valid UTF-8)") from None
    except RecursionError:
        raise ValueError("body: not valid JSON (nested too deeply)") from None
    except ValueError as exc:  # e.g. an integer literal beyond the int conversion limit
        raise ValueError(f"body: not valid JSON ({str(exc)[:80]})") from None


# --------------------------------------------------------------------------------------------
# errors
# --------------------------------------------------------------------------------------------


def clip(text: str, limit: int = MAX_MESSAGE_CHARS) -> str:
    """``text`` cut to ``limit`` characters (an ellipsis marks a cut)."""
    return text if len(text) <= limit else text[: limit - 1] + "…"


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
    field = field_of(message)
    loc = [where] if field == where else [where, field]
    return [{"loc": loc, "msg": clip(message), "type": "value_error"}]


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
        raw_loc = err.get("loc", ()) or ()
        loc: list[str | int] = [p if isinstance(p, int) else clip(str(p), 100) for p in raw_loc]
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
        out.append({"loc": loc, "msg": clip(f"{field}: {reason}"),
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
        raise ValueError(f"speed: must be a number, got {type(value).__name__}")
    if not math.isfinite(value):
        raise ValueError("speed: must be finite")
    if not SPEED_MIN <= value <= SPEED_MAX:
        raise ValueError(f"speed: must be between {SPEED_MIN:g} and {SPEED_MAX:g}, got {value:g}")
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
    """The body of every 4xx answer produced by validation (422, 413, 415)."""

    detail: list[ErrorItem]


class Health(BaseModel):
    """``GET /api/health``."""

    status: Literal["ok", "error"]
    t_s: float
    running: bool
    clients: int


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
    """Every preset's name and description."""
    return [{"name": n, "description": scenarios.DESCRIPTIONS.get(n, "")} for n in scenarios.NAMES]


def params_patch_openapi(config: SimConfig | None = None) -> dict[str, Any]:
    """The OpenAPI ``requestBody`` of ``PATCH /api/params`` (the body is parsed by hand).

    Parameters
    ----------
    config : SimConfig, optional
        Supplies each parameter's type (from its current value); defaults to the paper preset.

    Returns
    -------
    dict
        For ``openapi_extra``.
    """
    values = flat_params(config if config is not None else scenarios.get("paper"))
    props: dict[str, Any] = {}
    for name, value in values.items():
        if name in CHOICES:
            props[name] = {"type": "string", "enum": list(CHOICES[name])}
        elif name in BOOLEANS or isinstance(value, bool):
            props[name] = {"type": "boolean"}
        else:
            lo, hi = RANGES.get(name, (-360.0, 360.0))
            props[name] = {"type": "integer" if name in INTEGERS else "number",
                           "minimum": lo, "maximum": hi}
    props["twin"] = {"type": "boolean", "enum": [True],
                     "description": "the live server always flies the fixed-gain twin"}
    props["speed"] = {"type": "number", "minimum": SPEED_MIN, "maximum": SPEED_MAX,
                      "description": "real-time factor of the loop (not a physical parameter)"}
    return {
        "requestBody": {
            "required": True,
            "content": {"application/json": {
                "schema": {"type": "object", "properties": props, "additionalProperties": False},
                "example": {"tether_density_kg_per_m": 0.3, "wind_speed_mps": 3.0},
            }},
        },
    }
