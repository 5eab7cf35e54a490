"""Fuzzing: schemathesis against the real server's ``/openapi.json``, hypothesis against the
websocket message handler.

* **schemathesis** (4.x) generates about 50 requests per operation (schema-valid ones and, for
  operations with a body, schema-violating ones) against the real uvicorn server, in open mode
  (``live_server``) and in token mode without the token (``secured_server``). Every answer must be
  no server error, carry a documented status code and content type, and match its documented
  schema; in token mode nothing may change.
* **hypothesis** feeds :func:`app.routes.ws.handle_message` any JSON value, any JSON object with a
  known ``type``, and any bytes, on a real lab: the answer is None (a valid effect) or one
  JSON-encodable ``error`` reply in the ``"<field>: <reason>"`` form; it never raises, so the
  socket is never dropped.

Bounded: a fixed number of examples per operation (no time limits, no timing assertions).
"""

from __future__ import annotations

import asyncio
import json
import re
import threading
from collections.abc import Callable, Iterator
from concurrent.futures import Future
from typing import Any

import httpx
import pytest
import schemathesis
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from schemathesis import GenerationMode
from schemathesis.checks import not_a_server_error
from schemathesis.specs.openapi.checks import (
    content_type_conformance,
    response_schema_conformance,
    status_code_conformance,
)

from app.hub import encode
from app.lab import Lab
from app.routes.ws import MESSAGE_TYPES, handle_message

#: Examples per operation and generation mode.
EXAMPLES = 50
CHECKS = [not_a_server_error, status_code_conformance, content_type_conformance,
          response_schema_conformance]
#: The form of every refusal text (or a coalesced count of them).
ERROR_FORM = re.compile(r"^(\d+ messages refused: )?[A-Za-z_][A-Za-z0-9_.]*: \S")

FUZZ_SETTINGS = settings(max_examples=EXAMPLES, deadline=None, database=None, derandomize=True,
                         suppress_health_check=list(HealthCheck), print_blob=True)


def _operations(base_url: str) -> list[Any]:
    schema = schemathesis.openapi.from_url(base_url + "/openapi.json")
    ops = [result.ok() for result in schema.get_all_operations()]
    assert len(ops) >= 10, [op.label for op in ops]
    return ops


def _fuzz(base_url: str, headers: dict[str, str] | None = None) -> dict[str, int]:
    """Run every operation's strategy; return how many cases each status code answered."""
    seen: dict[str, int] = {}
    for op in _operations(base_url):
        modes = [GenerationMode.POSITIVE]
        # Negative cases need something to break: an operation without a body or parameters
        # (e.g. POST /api/sweeps/cancel) has none, and hypothesis would find it unsatisfiable.
        if op.method.upper() in ("PATCH", "POST") and (len(op.body) or any(op.iter_parameters())):
            modes.append(GenerationMode.NEGATIVE)
        label = f"{op.method.upper()} {op.path}"
        for mode in modes:
            _fuzz_one(op, mode, label, base_url, headers, seen)
    return seen


def _fuzz_one(op: Any, mode: Any, label: str, base_url: str, headers: dict[str, str] | None,
              seen: dict[str, int]) -> None:
    """One operation in one generation mode (a function, so the test binds its own label)."""

    @FUZZ_SETTINGS
    @given(case=op.as_strategy(generation_mode=mode))
    def run(case: Any) -> None:
        response = case.call_and_validate(base_url=base_url, headers=headers,
                                          checks=CHECKS, timeout=15)
        key = f"{label} {response.status_code}"
        seen[key] = seen.get(key, 0) + 1

    run()


def _observable(base_url: str) -> tuple[dict[str, Any], tuple[Any, ...]]:
    params = httpx.get(base_url + "/api/params").json()
    state = httpx.get(base_url + "/api/state").json()
    return params, (state["preset"], state["seed"], state["epoch"], state["speed"])


def test_schemathesis_open_mode(live_server: str, reset_live: Callable[[], Any]) -> None:
    try:
        seen = _fuzz(live_server)
    finally:
        # A generated sweep request may have started a sweep: stop it before the next test.
        httpx.post(live_server + "/api/sweeps/cancel", timeout=15)
        reset_live()
    assert not any(key.endswith(" 500") for key in seen), seen
    assert httpx.get(live_server + "/api/health").json()["status"] == "ok"
    # The fuzzer did reach the changing routes' success paths, not only their refusals.
    assert any(key.startswith("PATCH /api/params 200") for key in seen), seen


def test_schemathesis_token_mode_without_token(secured_server: Any,
                                               reset_secured: Callable[[], Any]) -> None:
    base = secured_server.base_url
    before = _observable(base)
    seen = _fuzz(base)
    assert _observable(base) == before, "a client without the token changed the flight"
    for key in seen:
        if key.startswith(("PATCH", "POST")):
            assert key.endswith((" 403", " 413")), seen
    assert httpx.get(base + "/api/health").json()["status"] == "ok"


# -- the websocket message handler ------------------------------------------------------------
class LoopThread:
    """An asyncio loop in a thread running one :class:`Lab` (paused, so effects are small)."""

    def __init__(self) -> None:
        self.loop = asyncio.new_event_loop()
        self.thread = threading.Thread(target=self.loop.run_forever, daemon=True)
        self.thread.start()
        self.lab = Lab(running=False)
        self.call(self.lab.start())

    def call(self, coro: Any, timeout: float = 30.0) -> Any:
        fut: Future[Any] = asyncio.run_coroutine_threadsafe(coro, self.loop)
        return fut.result(timeout)

    def close(self) -> None:
        self.call(self.lab.stop())
        self.loop.call_soon_threadsafe(self.loop.stop)
        self.thread.join(5)
        self.loop.close()


@pytest.fixture(scope="module")
def loop_lab() -> Iterator[LoopThread]:
    lt = LoopThread()
    try:
        yield lt
    finally:
        lt.close()


def _check_reply(lt: LoopThread, data: str | bytes, can_control: bool = True) -> None:
    reply = lt.call(handle_message(lt.lab, data, can_control=can_control))
    assert lt.lab.alive
    if reply is None:
        return
    assert reply["type"] == "error"
    assert set(reply) <= {"type", "error", "id"}
    assert isinstance(reply["error"], str) and ERROR_FORM.match(reply["error"]), reply
    assert len(reply["error"]) <= 300
    text = encode(reply)  # always encodable: no lone surrogates, no huge integers
    json.loads(text)
    if "id" in reply:
        assert isinstance(reply["id"], str | int)


_scalars = (st.none() | st.booleans() | st.integers() | st.integers(min_value=-10**400,
                                                                    max_value=10**400)
            | st.floats(allow_nan=True, allow_infinity=True) | st.text())
_json = st.recursive(_scalars, lambda inner: st.lists(inner, max_size=4)
                     | st.dictionaries(st.text(max_size=8), inner, max_size=4), max_leaves=12)
_names = st.sampled_from(["speed", "noise_deg", "adaptive", "plant", "seed", "twin",
                          "tether_density_kg_per_m", "wind_dir_deg", "\ud800", "x\x00"]) | st.text()
_messages = st.fixed_dictionaries(
    {"type": st.sampled_from([*MESSAGE_TYPES, "x", ""]) | _json},
    optional={"params": st.dictionaries(_names, _json, max_size=3) | _json,
              "action": st.sampled_from(["start", "pause", "step", "reset"]) | _json,
              "name": st.sampled_from(["paper", "windy-climb"]) | _json,
              "seed": st.integers(min_value=-1, max_value=2**64) | _json,
              "id": _json})


def _dump(value: Any) -> str:
    """JSON text of ``value``, lone surrogates escaped (as a browser's JSON.stringify does)."""
    return json.dumps(value, ensure_ascii=True, allow_nan=True)


@settings(max_examples=150, deadline=None, database=None, derandomize=True,
          suppress_health_check=list(HealthCheck))
@given(value=_json)
def test_any_json_value_gets_an_error_or_an_effect(loop_lab: LoopThread, value: Any) -> None:
    _check_reply(loop_lab, _dump(value))


@settings(max_examples=200, deadline=None, database=None, derandomize=True,
          suppress_health_check=list(HealthCheck))
@given(message=_messages, can_control=st.booleans())
def test_any_message_object_gets_an_error_or_an_effect(loop_lab: LoopThread,
                                                       message: dict[str, Any],
                                                       can_control: bool) -> None:
    _check_reply(loop_lab, _dump(message), can_control)


@settings(max_examples=150, deadline=None, database=None, derandomize=True,
          suppress_health_check=list(HealthCheck))
@given(data=st.binary(max_size=200) | st.text().map(lambda t: t.encode("utf-8", "surrogatepass")))
def test_any_bytes_get_an_error_or_an_effect(loop_lab: LoopThread, data: bytes) -> None:
    _check_reply(loop_lab, data)
