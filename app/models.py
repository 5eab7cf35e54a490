"""Pydantic models generated from :data:`sim_core.params.SPEC`, never written by hand.

* :data:`ParamsPatch`: the body of ``PATCH /api/params`` (and the ``params`` of the websocket's
  ``set``): every flat parameter optional, typed by its declared kind (number, integer, boolean,
  choice), numbers bounded by the declared range, finite (``allow_inf_nan=False``), no other
  names; plus ``wind_dir_deg`` (the degree alias), ``twin`` (only ``true``: the live server always
  flies the twin) and ``speed``.
* :data:`Params`: the answer of ``GET``/``PATCH /api/params``: every one of them, required.
* :class:`SetMessage`: the websocket's ``{"type": "set", "params": {...}, "id": ...}``.
* :func:`api_spec_entries`: the declarations (``GET /api/spec``) of the names ``/api/params``
  has beyond :data:`~sim_core.params.SPEC`: the degree alias and ``speed``.

Their JSON schemas are the OpenAPI of those routes. The values are still validated once, by
:func:`sim_core.params.apply_changes`, whose ``"<field>: <reason>"`` messages the API returns; a
test checks that the generated model and that validator agree.
"""

from __future__ import annotations

from typing import Annotated, Any, Literal

from pydantic import (
    AfterValidator,
    BaseModel,
    ConfigDict,
    Field,
    StrictBool,
    StrictInt,
    create_model,
)

from sim_core.params import DEGREE_ALIASES, SPEC, ParamSpec

from .schemas import SPEED_MAX, SPEED_MIN

#: The loop's real-time factor at start (the pacer's).
SPEED_DEFAULT: float = 1.0


def _annotation(spec: ParamSpec) -> Any:
    if spec.kind == "choice":
        return Literal[tuple(spec.choices or ())]  # type: ignore[misc]
    if spec.kind == "boolean":
        return StrictBool
    if spec.kind == "integer":
        return StrictInt
    return float


def _description(spec: ParamSpec) -> str:
    unit = f" [{spec.unit}]" if spec.unit else ""
    return f"{spec.label}{unit}. {spec.help}".strip()


def _field(spec: ParamSpec, *, required: bool) -> tuple[Any, Any]:
    bounds = {} if spec.kind not in ("number", "integer") else {"ge": spec.lo, "le": spec.hi}
    default = ... if required else None
    return _annotation(spec), Field(default, description=_description(spec), **bounds)


def _alias_field(alias: str, *, required: bool) -> tuple[Any, Any]:
    target = SPEC[DEGREE_ALIASES[alias]]
    lo, hi = (v * target.display_scale for v in (target.lo, target.hi))  # type: ignore[operator]
    return float, Field(... if required else None, ge=round(lo, 9), le=round(hi, 9),
                        description=f"{target.name} in {target.display_unit}")


def _speed_field(*, required: bool) -> tuple[Any, Any]:
    return float, Field(... if required else None, ge=SPEED_MIN, le=SPEED_MAX,
                        description="real-time factor of the loop (not a physical parameter)")


def _fields(*, required: bool) -> dict[str, Any]:
    out: dict[str, Any] = {name: _field(spec, required=required) for name, spec in SPEC.items()}
    for alias in DEGREE_ALIASES:
        out[alias] = _alias_field(alias, required=required)
    out["speed"] = _speed_field(required=required)
    return out


def _twin_stays_on(value: bool) -> bool:
    if value is not True:
        raise ValueError("the live server always flies the fixed-gain twin")
    return value


_patch_fields = _fields(required=False)
_patch_fields["twin"] = (Annotated[StrictBool, AfterValidator(_twin_stays_on)], Field(
    None, description="the live server always flies the fixed-gain twin",
    json_schema_extra={"const": True}))

#: ``PATCH /api/params``: any subset of the flat parameters, ``wind_dir_deg`` and ``speed``.
ParamsPatch: type[BaseModel] = create_model(
    "ParamsPatch",
    __config__=ConfigDict(extra="forbid", allow_inf_nan=False, strict=True,
                          json_schema_extra={"example": {"tether_density_kg_per_m": 0.3,
                                                         "wind_speed_mps": 3.0}}),
    __doc__="Any subset of the flat parameters (and speed); all or nothing.",
    **_patch_fields,
)

#: ``GET`` / ``PATCH /api/params`` answer: every flat parameter, ``wind_dir_deg`` and ``speed``.
Params: type[BaseModel] = create_model(
    "Params",
    __config__=ConfigDict(extra="forbid", allow_inf_nan=False),
    __doc__="Every flat parameter of the live flight, plus speed.",
    **_fields(required=True),
)


class SetMessage(BaseModel):
    """The websocket's ``set`` message: the same change as ``PATCH /api/params``."""

    model_config = ConfigDict(extra="forbid", allow_inf_nan=False, strict=True)

    type: Literal["set"]
    params: ParamsPatch  # type: ignore[valid-type]
    id: str | int | None = Field(default=None, description="echoed in an error reply")


def params_patch_openapi() -> dict[str, Any]:
    """``openapi_extra`` of ``PATCH /api/params``: the body is read after the token check, so the
    generated :data:`ParamsPatch` schema is attached to the operation here."""
    schema = ParamsPatch.model_json_schema()
    example = schema.pop("example", None)
    content: dict[str, Any] = {"schema": schema}
    if example is not None:
        content["example"] = example
    return {"requestBody": {"required": True, "content": {"application/json": content}}}


def api_spec_entries() -> list[dict[str, Any]]:
    """Declarations of the ``/api/params`` names that are not flight parameters of SPEC.

    Shaped like :meth:`sim_core.params.ParamSpec.as_dict`, never shown as controls (``ui``
    false): each degree alias (``alias_of`` names the parameter it sets, in its display unit),
    and ``speed``, the loop's real-time factor (``flight`` false: runs and sweeps have none).
    """
    out: list[dict[str, Any]] = []
    for alias, target_name in DEGREE_ALIASES.items():
        target = SPEC[target_name]
        scale = target.display_scale
        lo, hi = (round(v * scale, 9) for v in (target.lo, target.hi))  # type: ignore[operator]
        step = round(target.step * scale, 9) if target.step is not None else None
        out.append({**target.as_dict(), "name": alias, "unit": target.display_unit,
                    "default": round(target.default * scale, 9), "min": lo, "max": hi,
                    "label": f"{target.label} ({target.display_unit})",
                    "help": f"{target.name} in {target.display_unit}; setting either sets both",
                    "display_unit": target.display_unit, "display_scale": 1.0, "step": step,
                    "ui": False, "alias_of": target.name})
    out.append({"name": "speed", "kind": "number", "default": SPEED_DEFAULT, "unit": "",
                "min": SPEED_MIN, "max": SPEED_MAX, "choices": None, "label": "Speed",
                "group": "Playback", "help": "real-time factor of the live loop (not a flight "
                "parameter: runs and sweeps have none)", "display_unit": "", "display_scale": 1.0,
                "step": None, "live": True, "ui": False, "flight": False})
    return out
