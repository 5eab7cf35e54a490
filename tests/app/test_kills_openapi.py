"""What the OpenAPI promises about bodies and refusals is what the API does: the documented body
of ``PATCH /api/params`` is required, JSON, carries its example outside the schema, and that
example is a change the live flight accepts; every documented error answer is an
``ErrorResponse`` with the shared description."""

from __future__ import annotations

from fastapi import FastAPI

from app.control import Control
from app.models import ParamsPatch, params_patch_openapi
from app.schemas import ErrorResponse, error_responses


def test_the_patch_body_is_required_json_with_its_example_beside_the_schema() -> None:
    doc = params_patch_openapi()
    body = doc["requestBody"]
    assert body["required"] is True
    assert list(body["content"]) == ["application/json"]
    content = body["content"]["application/json"]
    schema = ParamsPatch.model_json_schema()
    example = schema.pop("example")
    assert content == {"schema": schema, "example": example}
    assert "example" not in content["schema"]
    # The documented example is a change the live flight takes.
    control = Control()
    control.apply(content["example"])
    assert {k: control.params()[k] for k in example} == example


def test_every_documented_refusal_is_an_error_response_with_the_shared_description() -> None:
    app = FastAPI()

    @app.get("/probe", responses=error_responses(403, 422, 503))
    def probe() -> dict[str, str]:
        return {}

    responses = app.openapi()["paths"]["/probe"]["get"]["responses"]
    for code, words in (("403", "Origin"), ("422", "nothing changed"), ("503", "not running")):
        answer = responses[code]
        assert words in answer["description"]
        assert answer["content"]["application/json"]["schema"] == {
            "$ref": "#/components/schemas/ErrorResponse"}
    assert error_responses() == {}
    assert error_responses(413) == {413: {"model": ErrorResponse,
                                          "description": "body larger than 64 KiB"}}
