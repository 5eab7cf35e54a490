"""The API models are generated from sim_core's declarations and agree with the one validator."""

from __future__ import annotations

import math
from typing import Any

import pytest
from fastapi.testclient import TestClient
from pydantic import ValidationError

from app.control import Control, live_config
from app.main import create_app
from app.models import Params, ParamsPatch, SetMessage, params_patch_openapi
from app.schemas import SPEED_MAX, SPEED_MIN
from app.settings import Settings
from sim_core.params import DEGREE_ALIASES, SPEC, apply_changes, flat_params


def _props() -> dict[str, Any]:
    schema = params_patch_openapi()["requestBody"]["content"]["application/json"]["schema"]
    assert schema["additionalProperties"] is False
    return schema["properties"]


def test_patch_schema_has_every_declared_parameter_with_its_range_or_choices() -> None:
    props = _props()
    assert set(props) == {*SPEC, *DEGREE_ALIASES, "speed"}
    for name, spec in SPEC.items():
        p = props[name]
        if spec.kind == "choice":
            assert p["enum"] == list(spec.choices or ())
        elif spec.kind == "boolean":
            assert p["type"] == "boolean"
        else:
            assert p["type"] == ("integer" if spec.kind == "integer" else "number")
            assert (p["minimum"], p["maximum"]) == (spec.lo, spec.hi), name
    assert (props["speed"]["minimum"], props["speed"]["maximum"]) == (SPEED_MIN, SPEED_MAX)
    assert props["twin"]["const"] is True
    assert (props["wind_dir_deg"]["minimum"], props["wind_dir_deg"]["maximum"]) == (-180, 180)


def test_the_served_openapi_is_the_generated_schema() -> None:
    settings = Settings(host="127.0.0.1", token=None, allowed_origins=[], viser=False)
    with TestClient(create_app(settings, lab_options={"running": False}),
                    base_url="http://127.0.0.1:8000") as client:
        spec = client.get("/openapi.json").json()
        body = spec["paths"]["/api/params"]["patch"]["requestBody"]
        served = body["content"]["application/json"]["schema"]["properties"]
        # Exactly the generated schema (app.main.exact_openapi: integers exact, nothing dropped).
        assert served == _props()
        ok = spec["paths"]["/api/params"]["get"]["responses"]["200"]
        assert ok["content"]["application/json"]["schema"]["$ref"].endswith("/Params")
        # Answers are checked against their models.
        Params.model_validate(client.get("/api/params").json())


def _samples(name: str) -> list[Any]:
    spec = SPEC[name]
    common: list[Any] = [None, "x", [1], {"a": 1}]
    if spec.kind == "choice":
        return [*(spec.choices or ()), "nope", 1, True, *common]
    if spec.kind == "boolean":
        return [True, False, 0, 1, "true", *common]
    lo, hi = spec.lo, spec.hi
    assert lo is not None and hi is not None
    values: list[Any] = [True, math.nan, math.inf, -math.inf, 10**400, *common]
    if spec.kind == "integer":  # JSON integers (2.0 is an integer to JSON Schema, not to pydantic)
        return [int(lo), int(hi), int(lo) - 1, int(hi) + 1, (int(lo) + int(hi)) // 2, *values]
    return [lo, hi, lo - 1.0, hi + 1.0, (lo + hi) / 2, int(hi) if hi == int(hi) else hi, *values]


def _accepted_by_model(changes: dict[str, Any]) -> bool:
    try:
        ParamsPatch.model_validate(changes)
    except ValidationError:
        return False
    return True


def _accepted_by_validator(changes: dict[str, Any]) -> bool:
    try:
        apply_changes(live_config("paper"), changes)
    except ValueError:
        return False
    return True


@pytest.mark.parametrize("name", sorted(SPEC))
def test_the_generated_model_agrees_with_apply_changes(name: str) -> None:
    for value in _samples(name):
        changes = {name: value}
        if name == "twin" and value is False:
            assert not _accepted_by_model(changes)  # the live server's own rule (const true)
            continue
        assert _accepted_by_model(changes) == _accepted_by_validator(changes), (name, value)


def test_unknown_names_are_refused_by_both() -> None:
    assert not _accepted_by_model({"warp_factor": 9})
    assert not _accepted_by_validator({"warp_factor": 9})


def test_the_response_model_matches_what_the_engine_reports() -> None:
    values = {**flat_params(live_config("paper")), "speed": 1.0}
    assert Params.model_validate(values).model_dump() == values
    with pytest.raises(ValidationError):
        Params.model_validate({**values, "extra": 1})
    with pytest.raises(ValidationError):
        Params.model_validate({**values, "noise_deg": math.nan})


def test_set_message_model() -> None:
    msg = SetMessage.model_validate({"type": "set", "params": {"noise_deg": 1.0}, "id": 3})
    assert msg.params.noise_deg == 1.0  # type: ignore[attr-defined]
    with pytest.raises(ValidationError):
        SetMessage.model_validate({"type": "set", "params": {"noise_deg": math.inf}})


def test_the_patch_body_is_required_json_with_its_example_beside_the_schema() -> None:
    """The documented body of ``PATCH /api/params`` is required, JSON, carries its example
    outside the schema, and that example is a change the live flight accepts."""
    body = params_patch_openapi()["requestBody"]
    assert body["required"] is True
    assert list(body["content"]) == ["application/json"]
    content = body["content"]["application/json"]
    schema = ParamsPatch.model_json_schema()
    example = schema.pop("example")
    assert content == {"schema": schema, "example": example}
    assert "example" not in content["schema"]
    control = Control()
    control.apply(content["example"])
    assert {k: control.params()[k] for k in example} == example
