"""The validation vocabulary on its own (app/schemas.py): every refusal becomes
``"<field>: <reason>"`` with the field named, the reason in lower case and the input never
repeated, whatever pydantic, FastAPI or the JSON parser said; every documented refusal is an
``ErrorResponse``; and the JSON that goes out is valid whatever went in.

The errors fed to :func:`format_errors` are pydantic's own (``loc`` prefixed with ``"body"`` as the
routes and FastAPI do), or dicts of that shape for the cases the API's models cannot produce
(a query or header parameter, a path, a long or hostile key)."""

from __future__ import annotations

import json
import math
from typing import Any

import numpy as np
import pytest
from fastapi import FastAPI
from pydantic import BaseModel, ValidationError

from app.models import ParamsPatch, SetMessage
from app.schemas import (
    ID_INT_MAX,
    MAX_INT_DIGITS,
    MAX_MESSAGE_CHARS,
    SPEED_MAX,
    SPEED_MIN,
    ControlRequest,
    ErrorResponse,
    check_speed,
    clip,
    dumps,
    error_responses,
    error_text,
    field_of,
    format_errors,
    parse_json,
    presets_info,
    safe_id,
    safe_text,
    spec_info,
    without_echo,
)
from sim_core import params as sim_params
from sim_core import scenarios


def _errors(model: type[BaseModel], data: Any, *, body: bool = True) -> list[dict[str, Any]]:
    """Pydantic's errors for ``data``, with ``loc`` as a route sees it (``("body", ...)``)."""
    with pytest.raises(ValidationError) as info:
        model.model_validate(data)
    prefix = ("body",) if body else ()
    return [{**e, "loc": (*prefix, *e["loc"])} for e in info.value.errors()]


def _json_errors(model: type[BaseModel], text: str) -> list[dict[str, Any]]:
    with pytest.raises(ValidationError) as info:
        model.model_validate_json(text)
    return [{**e, "loc": ("body", *e["loc"])} for e in info.value.errors()]


# -- format_errors on pydantic's own errors -------------------------------------------------------
def test_a_wrong_choice_names_the_field_in_lower_case_and_keeps_the_quoted_choices() -> None:
    out = format_errors(_errors(ControlRequest, {"action": "fly"}))
    assert out == [{"loc": ["body", "action"],
                    "msg": "action: input should be 'start', 'pause', 'step' or 'reset'",
                    "type": "literal_error"}]


def test_a_bound_names_the_field_and_its_type() -> None:
    out = format_errors(_errors(ControlRequest, {"action": "reset", "seed": -1}))
    assert out == [{"loc": ["body", "seed"],
                    "msg": "seed: input should be greater than or equal to 0",
                    "type": "greater_than_equal"}]


def test_an_unknown_top_level_name_is_not_repeated() -> None:
    out = format_errors(_errors(ControlRequest, {"action": "start", "sneaky_name": 1}))
    assert out == [{"loc": ["body"], "msg": "body: unknown field (not one of the documented fields)",
                    "type": "extra_forbidden"}]
    assert "sneaky" not in json.dumps(out)


def test_an_unknown_nested_name_names_its_parent_only() -> None:
    out = format_errors(_errors(SetMessage, {"type": "set", "params": {"sneaky_name": 1}}))
    assert out == [{"loc": ["body", "params"],
                    "msg": "params: unknown field (not one of the documented fields)",
                    "type": "extra_forbidden"}]
    # Without the route's "body" prefix (a websocket message validated as is): the whole message.
    bare = format_errors(_errors(ControlRequest, {"action": "start", "sneaky_name": 1},
                                 body=False))
    assert bare == [{"loc": ["body"], "msg": "body: unknown field (not one of the documented "
                     "fields)", "type": "extra_forbidden"}]


def test_list_indices_stay_integers_and_fields_join_with_dots() -> None:
    out = format_errors(_errors(ErrorResponse, {"detail": [{"loc": [], "msg": 1, "type": "x"}]}))
    assert out == [{"loc": ["body", "detail", 0, "msg"],
                    "msg": "detail.msg: input should be a valid string", "type": "string_type"}]


def test_a_validator_message_loses_its_value_error_prefix() -> None:
    out = format_errors(_errors(ParamsPatch, {"twin": False}))
    assert out == [{"loc": ["body", "twin"],
                    "msg": "twin: the live server always flies the fixed-gain twin",
                    "type": "value_error"}]


def test_a_missing_field_is_named_and_a_missing_body_asks_for_a_json_object() -> None:
    assert format_errors(_errors(ControlRequest, {})) == [
        {"loc": ["body", "action"], "msg": "action: field required", "type": "missing"}]
    for kind in ("missing", "dict_type", "model_attributes_type"):
        out = format_errors([{"type": kind, "loc": ("body",), "msg": "Field required"}])
        assert out == [{"loc": ["body"], "type": kind, "msg":
                        "body: must be a JSON object (sent as Content-Type: application/json)"}]
    # Only the whole body gets that advice, and only for those three types.
    assert format_errors([{"type": "missing", "loc": ("query",), "msg": "Field required"}]) == [
        {"loc": ["query"], "msg": "query: field required", "type": "missing"}]
    assert format_errors([{"type": "model_type", "loc": ("body",), "msg": "Input should be an "
                           "object"}])[0]["msg"] == "body: input should be an object"


def test_malformed_json_says_where_and_cuts_the_parser_message() -> None:
    out = format_errors(_json_errors(ControlRequest, '{"action"'))
    assert out == [{"loc": ["body"], "type": "json_invalid",
                    "msg": "body: not valid JSON (EOF while parsing an object at line 1 column 9)"}]
    long_reason = "x" * 200
    out = format_errors([{"type": "json_invalid", "loc": ("body",), "msg": "Invalid JSON",
                          "ctx": {"error": long_reason}}])
    assert out[0]["msg"] == f"body: not valid JSON ({'x' * 79}…)"
    # A json_invalid without the parser's reason keeps pydantic's message.
    out = format_errors([{"type": "json_invalid", "loc": ("body",), "msg": "Invalid JSON",
                          "ctx": {"other": 1}}])
    assert out[0]["msg"] == "body: invalid JSON"


# -- format_errors on the shapes only FastAPI's own parameters produce ---------------------------
@pytest.mark.parametrize("where", ["query", "path", "header", "body"])
def test_the_place_of_a_parameter_is_not_part_of_its_name(where: str) -> None:
    out = format_errors([{"type": "int_parsing", "loc": (where, "limit"),
                          "msg": "Input should be a valid integer"}])
    assert out == [{"loc": [where, "limit"], "msg": "limit: input should be a valid integer",
                    "type": "int_parsing"}]
    # A place alone names itself.
    assert format_errors([{"type": "missing", "loc": (where,), "msg": "x"}])[0]["msg"] == (
        f"{where}: must be a JSON object (sent as Content-Type: application/json)"
        if where == "body" else f"{where}: x")


def test_defaults_when_pydantic_leaves_keys_out() -> None:
    assert format_errors([{}]) == [{"loc": [], "msg": "body: invalid value",
                                    "type": "value_error"}]
    assert format_errors([{"loc": None, "msg": "Bad thing", "type": "x"}]) == [
        {"loc": [], "msg": "body: bad thing", "type": "x"}]


def test_hostile_keys_are_cleaned_and_cut() -> None:
    key = "k\x00" + "y" * 150
    out = format_errors([{"type": "missing", "loc": ("body", key), "msg": "Field required"}])
    part = out[0]["loc"][1]
    assert len(part) == 100 and part.startswith("k\ufffdy") and part.endswith("…")
    assert "\x00" not in json.dumps(out)


def test_error_text_joins_every_message() -> None:
    errors = (_errors(ControlRequest, {"action": "fly", "seed": -1}))
    assert error_text(errors) == ("action: input should be 'start', 'pause', 'step' or 'reset'; "
                                  "seed: input should be greater than or equal to 0")
    many = [{"type": "x", "loc": ("body", f"f{i}"), "msg": "bad"} for i in range(100)]
    assert len(error_text(many)) == MAX_MESSAGE_CHARS


# -- without_echo, field_of, clip, safe_text, safe_id -------------------------------------------
@pytest.mark.parametrize(("message", "expected"), [
    ("speed: must be between 0.25 and 10, got 99", "speed: must be between 0.25 and 10"),
    ("speed: must be one of 'a', \"b\"", "speed: must be one of (value), (value)"),
    ("no colon here, got 5", "body: no colon here"),
    ("two words: reason: more", "body: reason: more"),
    ("name: 'secret'", "name: (value)"),
    ("name:   ", "name: invalid value"),
    ("name: got x", "name: got x"),
    ("wind.speed_mps: bad", "wind.speed_mps: bad"),
    ("Wind: x", "Wind: x"),
    ("9lives: x", "body: x"),
])
def test_without_echo_keeps_the_field_and_drops_the_value(message: str, expected: str) -> None:
    assert without_echo(message) == expected


def test_without_echo_keeps_pydantics_quotes_when_told() -> None:
    assert without_echo("action: input should be 'start'", quoted=False) == (
        "action: input should be 'start'")
    assert without_echo("a: b: 'c'") == "a: b: (value)"


@pytest.mark.parametrize(("message", "expected"), [
    ("speed: out of range", "speed"), ("a: b: c", "a"), ("two words: x", "body"),
    ("nothing", "body"), (": x", "body"), ("f" * 150 + ": x", "f" * 99 + "…"),
])
def test_field_of_reads_the_leading_name(message: str, expected: str) -> None:
    assert field_of(message) == expected


def test_clip_cuts_at_the_limit_with_one_ellipsis() -> None:
    assert clip("abc", 3) == "abc"
    assert clip("abcd", 3) == "ab…"
    assert clip("x" * MAX_MESSAGE_CHARS) == "x" * MAX_MESSAGE_CHARS
    assert clip("x" * (MAX_MESSAGE_CHARS + 1)) == "x" * (MAX_MESSAGE_CHARS - 1) + "…"


def test_safe_text_replaces_controls_surrogates_and_bidi_and_cuts() -> None:
    assert safe_text("a\x00b\x1bc\u202ed\ud800e") == "a\ufffdb\ufffdc\ufffdd\ufffde"
    assert safe_text("x" * 500) == "x" * (MAX_MESSAGE_CHARS - 1) + "…"
    assert safe_text("x" * 500, limit=None) == "x" * 500
    assert safe_text("x" * 20, limit=10) == "x" * 9 + "…"


@pytest.mark.parametrize(("value", "expected"), [
    (ID_INT_MAX, ID_INT_MAX), (-ID_INT_MAX, -ID_INT_MAX), (ID_INT_MAX + 1, None),
    (-ID_INT_MAX - 1, None), (True, None), ("req-1.a:b_c", "req-1.a:b_c"), ("a b", None),
    ("x" * 64, "x" * 64), ("x" * 65, None), (1.5, None), (None, None),
])
def test_safe_id_echoes_short_tokens_and_json_safe_integers_only(value: Any,
                                                                 expected: Any) -> None:
    assert safe_id(value) == expected


def test_a_speed_is_between_its_limits_inclusive() -> None:
    assert check_speed(SPEED_MIN) == SPEED_MIN and check_speed(SPEED_MAX) == SPEED_MAX
    for bad in (math.nextafter(SPEED_MIN, 0.0), math.nextafter(SPEED_MAX, 99.0)):
        with pytest.raises(ValueError, match=r"^speed: must be between 0\.25 and 10$"):
            check_speed(bad)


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


# -- JSON in ---------------------------------------------------------------------------------------
def test_non_finite_literals_become_floats_for_the_field_to_refuse() -> None:
    value = parse_json('{"a": NaN, "b": Infinity, "c": -Infinity}')
    assert math.isnan(value["a"]) and value["b"] == math.inf and value["c"] == -math.inf


@pytest.mark.parametrize(("digits", "expected"), [
    (MAX_INT_DIGITS, None), (MAX_INT_DIGITS + 1, 10**MAX_INT_DIGITS)])
def test_integer_literals_longer_than_the_limit_become_the_limit(digits: int,
                                                                 expected: int | None) -> None:
    text = "9" * digits
    assert parse_json(text) == (int(text) if expected is None else expected)
    assert parse_json("-" + text) == (-int(text) if expected is None else -expected)


def test_a_minus_sign_is_not_a_digit() -> None:
    text = "-" + "1" * MAX_INT_DIGITS  # 401 characters, 400 digits: converted as it is
    assert parse_json(text) == int(text)


def test_bad_json_is_refused_naming_the_body() -> None:
    with pytest.raises(ValueError, match=r"^body: not valid JSON \(Expecting value at position 0\)$"):
        parse_json("")
    with pytest.raises(ValueError, match=r"^body: not valid JSON \(text is not valid UTF-8\)$"):
        parse_json(b"\xff\xfe\xfa")
    with pytest.raises(ValueError, match=r"^body: not valid JSON \(nested too deeply\)$"):
        parse_json("[" * 100_000)


# -- JSON out --------------------------------------------------------------------------------------
def test_dumps_writes_numpy_and_turns_non_finite_numbers_into_null() -> None:
    out = json.loads(dumps({"a": np.array([1.0, np.nan]), "b": np.float64(2.5), "c": math.inf}))
    assert out == {"a": [1.0, None], "b": 2.5, "c": None}


def test_dumps_leaves_ordinary_text_beside_numpy_as_it_is() -> None:
    """Only a payload orjson refuses takes the cleaning path: a tab next to an array stays."""
    out = json.loads(dumps({"a": np.array([1.0]), "s": "tab\there\x00"}))
    assert out == {"a": [1.0], "s": "tab\there\x00"}


def test_dumps_never_fails_on_surrogates_or_huge_integers() -> None:
    data = {"text\ud800": ["ok\ud800", 2**64, -(2**63), 2**64 - 1, -(2**63) - 1, True, None, 1.5],
            "nested": ({"x": 2**70},), "n": np.int64(3)}
    out = json.loads(dumps(data))
    assert out == {"text\ufffd": ["ok\ufffd", None, -(2**63), 2**64 - 1, None, True, None, 1.5],
                   "nested": [{"x": None}], "n": 3}
    deep: Any = 2**70
    for _ in range(80):
        deep = [deep]
    decoded = json.loads(dumps(["\ud800", deep]))
    depth = 0
    node = decoded[1]
    while isinstance(node, list):
        node, depth = node[0], depth + 1
    assert node is None and depth == 64


def test_dumps_keeps_long_text_whole_and_cuts_deep_objects_at_64() -> None:
    long_text = "\ud800" + "x" * 500
    out = json.loads(dumps({long_text: long_text, "n": 2**70}))
    assert out == {"\ufffd" + "x" * 500: "\ufffd" + "x" * 500, "n": None}
    deep: Any = {"leaf": 2**70}
    for _ in range(80):
        deep = {"k": deep}
    node = json.loads(dumps({"s": "\ud800", "deep": deep}))["deep"]
    depth = 1
    while isinstance(node, dict):
        node, depth = node.get("k", node.get("leaf")), depth + 1
    assert node is None and depth == 65


# -- what the API serves about presets and parameters -------------------------------------------
def test_presets_info_gives_every_lesson_its_description_and_what_to_watch() -> None:
    info = presets_info()
    assert [p["name"] for p in info] == list(scenarios.NAMES)
    for p in info:
        assert p == {"name": p["name"], "description": scenarios.DESCRIPTIONS[p["name"]],
                     "watch": scenarios.WATCH[p["name"]]}
        assert p["description"] and p["watch"]


def test_spec_info_is_every_declared_parameter() -> None:
    info = spec_info()
    n = len(sim_params.SPEC)
    assert info[:n] == sim_params.spec_dicts() and n > 10
    # The other /api/params names follow, described but never shown as controls.
    extra = info[n:]
    assert {entry["name"] for entry in extra} == {"speed", *sim_params.DEGREE_ALIASES}
    assert all(entry["ui"] is False for entry in extra)
