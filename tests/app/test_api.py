"""The REST API in-process (FastAPI TestClient, real lab loop): params, bad input, control,
presets, schema, CSV, docs, and the pieces of the fan-out that need no network."""

from __future__ import annotations

import asyncio
import csv
import io
import math
import time
from collections.abc import Iterator
from typing import Any

import numpy as np
import pytest
from fastapi.testclient import TestClient

from app.control import live_config
from app.hub import Client, encode
from app.main import create_app
from app.routes.pages import plotly_js_path
from app.settings import Settings
from sim_core import scenarios
from sim_core.params import flat_params
from sim_core.telemetry import field_names, schema_dicts

JSON = {"content-type": "application/json"}
#: In-process requests address the lab by a loopback name (an open lab refuses other Hosts).
BASE = "http://127.0.0.1:8000"
WS = "ws://127.0.0.1:8000/ws"
FORBIDDEN = {"detail": [{"loc": ["header", "authorization"],
                         "msg": "token: control needs the lab token", "type": "forbidden"}]}


def _settings(**kwargs: Any) -> Settings:
    """In-process apps: loopback, no 3D view, no token unless given (whatever the environment)."""
    return Settings(**{"host": "127.0.0.1", "token": None, "allowed_origins": [], "viser": False,
                       **kwargs})


@pytest.fixture(scope="module")
def client() -> Iterator[TestClient]:
    """One app for the module, its loop starting paused so frame counts are deterministic."""
    app = create_app(_settings(), lab_options={"running": False})
    with TestClient(app, base_url=BASE) as c:
        yield c


@pytest.fixture(autouse=True)
def _fresh(client: TestClient) -> None:
    """Every test starts from the paper preset, paused, x1."""
    assert client.patch("/api/params", json={"speed": 1}).status_code == 200
    assert client.post("/api/preset", json={"name": "paper", "seed": 0}).status_code == 200
    assert client.post("/api/control", json={"action": "pause"}).status_code == 200


def _params(client: TestClient) -> dict[str, Any]:
    r = client.get("/api/params")
    assert r.status_code == 200
    return r.json()


def _csv_rows(client: TestClient) -> tuple[list[str], list[list[str]]]:
    r = client.get("/api/telemetry.csv")
    assert r.status_code == 200
    assert r.headers["content-type"].startswith("text/csv")
    table = list(csv.reader(io.StringIO(r.text)))
    return table[0], table[1:]


# --------------------------------------------------------------------------------------------
# params
# --------------------------------------------------------------------------------------------


def test_get_params_is_flat_params_plus_speed(client: TestClient) -> None:
    params = _params(client)
    expected = flat_params(live_config("paper"))
    assert set(params) == {*expected, "speed"}
    assert params["speed"] == 1.0
    assert params["twin"] is True
    for name, value in expected.items():
        assert params[name] == pytest.approx(value), name


def test_patch_params_partial_update(client: TestClient) -> None:
    changes = {
        "tether_density_kg_per_m": 0.35, "wind_speed_mps": 3.0, "wind_dir_deg": 90.0,
        "turbulence": "light", "noise_deg": 1.0, "forgetting": 0.99, "adaptive": False,
        "plant": "nonlinear", "roll_amp_rad": 0.1, "speed": 2.5,
    }
    r = client.patch("/api/params", json=changes)
    assert r.status_code == 200, r.text
    body = r.json()
    after = _params(client)
    assert body == after
    for name, value in changes.items():
        assert after[name] == pytest.approx(value), name
    assert after["wind_dir_rad"] == pytest.approx(math.pi / 2)
    assert after["Kp"] == flat_params(live_config("paper"))["Kp"]  # untouched
    assert client.get("/api/state").json()["speed"] == 2.5


def test_patch_empty_object_changes_nothing(client: TestClient) -> None:
    before = _params(client)
    r = client.patch("/api/params", json={})
    assert r.status_code == 200
    assert r.json() == before


BAD_BODIES: list[tuple[str, bytes, str, str]] = [
    ("out of range", b'{"noise_deg": 99}', "noise_deg", "must be between 0 and 10"),
    ("NaN literal", b'{"noise_deg": NaN}', "noise_deg", "must be finite"),
    ("Infinity literal", b'{"tether_density_kg_per_m": Infinity}', "tether_density_kg_per_m",
     "must be finite"),
    ("-Infinity literal", b'{"wind_speed_mps": -Infinity}', "wind_speed_mps", "must be finite"),
    ("overflowing number", b'{"noise_deg": 1e999}', "noise_deg", "must be finite"),
    ("string for a number", b'{"noise_deg": "abc"}', "noise_deg", "must be a number"),
    ("bool for a number", b'{"noise_deg": true}', "noise_deg", "must be a number"),
    ("null for a number", b'{"forgetting": null}', "forgetting", "must be a number"),
    ("unknown name", b'{"warp_factor": 9}', "params", "unknown parameter name"),
    ("string for a bool", b'{"adaptive": "false"}', "adaptive", "must be a boolean"),
    ("number for a bool", b'{"adaptive": 0}', "adaptive", "must be a boolean"),
    ("number for a choice", b'{"plant": 1}', "plant", "must be one of linear, nonlinear"),
    ("bad choice", b'{"turbulence": "hurricane"}', "turbulence", "must be one of"),
    ("degrees out of range", b'{"wind_dir_deg": 720}', "wind_dir_deg", "between -180 and 180"),
    ("speed too high", b'{"speed": 11}', "speed", "must be between 0.25 and 10"),
    ("speed NaN", b'{"speed": NaN}', "speed", "must be finite"),
    ("speed bool", b'{"speed": true}', "speed", "must be a number"),
    ("twin off", b'{"twin": false}', "twin", "always flies the fixed-gain twin"),
    ("huge integer", b'{"noise_deg": 1' + b"0" * 5000 + b"}", "noise_deg", "out of range"),
    ("one bad among good", b'{"noise_deg": 1.0, "wind_speed_mps": 99}', "wind_speed_mps",
     "must be between 0 and 30"),
]


@pytest.mark.parametrize(("case", "raw", "field", "reason"), BAD_BODIES,
                         ids=[c[0] for c in BAD_BODIES])
def test_bad_params_give_422_naming_field_and_change_nothing(
    client: TestClient, case: str, raw: bytes, field: str, reason: str
) -> None:
    before = _params(client)
    r = client.patch("/api/params", content=raw, headers=JSON)
    assert r.status_code == 422, (case, r.text)
    assert "NaN" not in r.text and "Infinity" not in r.text
    detail = r.json()["detail"]
    assert len(detail) == 1
    item = detail[0]
    assert item["loc"] == ["body", field]
    assert item["msg"].startswith(f"{field}: ")
    assert reason in item["msg"]
    assert item["type"] == "value_error"
    assert "input" not in item and "ctx" not in item
    assert _params(client) == before


@pytest.mark.parametrize("path", ["/api/control", "/api/preset"])
def test_an_action_body_must_be_an_object_and_the_error_says_so(client: TestClient,
                                                                 path: str) -> None:
    before = client.get("/api/state").json()
    r = client.post(path, content=b"[1, 2]", headers=JSON)
    assert r.status_code == 422
    assert r.json()["detail"] == [{"loc": ["body"], "msg": "body: must be a JSON object",
                                   "type": "value_error"}]
    assert client.get("/api/state").json()["t_s"] == before["t_s"]


@pytest.mark.parametrize("raw", [b"[1, 2]", b'"noise_deg"', b"3", b"null"])
def test_patch_body_must_be_an_object(client: TestClient, raw: bytes) -> None:
    before = _params(client)
    r = client.patch("/api/params", content=raw, headers=JSON)
    assert r.status_code == 422
    assert r.json()["detail"][0]["loc"] == ["body"]
    assert r.json()["detail"][0]["msg"].startswith("body: must be a JSON object")
    assert _params(client) == before


@pytest.mark.parametrize("raw", [b'{"noise_deg": ', b"{'noise_deg': 1}", b"[" * 50_000,
                                 b"\xff\xfe\xfa"])
def test_patch_malformed_json_is_422(client: TestClient, raw: bytes) -> None:
    before = _params(client)
    r = client.patch("/api/params", content=raw, headers=JSON)
    assert r.status_code == 422
    assert r.json()["detail"][0]["msg"].startswith("body: not valid JSON")
    assert _params(client) == before
    assert client.get("/api/health").json()["status"] == "ok"


def test_patch_long_bad_value_is_not_echoed_in_full(client: TestClient) -> None:
    r = client.patch("/api/params", json={"plant": "x" * 20_000})
    assert r.status_code == 422
    assert len(r.json()["detail"][0]["msg"]) <= 300


def test_body_over_64_kib_is_413(client: TestClient) -> None:
    before = _params(client)
    raw = b'{"noise_deg": 1.0, "pad": "' + b"x" * (70 * 1024) + b'"}'
    r = client.patch("/api/params", content=raw, headers=JSON)
    assert r.status_code == 413
    assert r.json()["detail"][0]["msg"].startswith("body: larger than 65536 bytes")
    assert _params(client) == before


def test_streamed_body_over_64_kib_is_413(client: TestClient) -> None:
    """A chunked body (no Content-Length) is counted while it is read."""
    before = _params(client)

    def chunks() -> Iterator[bytes]:
        yield b'{"noise_deg": 1.0, "pad": "'
        for _ in range(70):
            yield b"x" * 1024
        yield b'"}'

    r = client.patch("/api/params", content=chunks(), headers=JSON)
    assert r.status_code == 413
    assert _params(client) == before


def test_patch_needs_json_content_type(client: TestClient) -> None:
    before = _params(client)
    r = client.patch("/api/params", content=b'{"noise_deg": 1.0}',
                     headers={"content-type": "text/plain"})
    assert r.status_code == 415
    assert r.json()["detail"][0]["msg"].startswith("content-type:")
    assert _params(client) == before


# --------------------------------------------------------------------------------------------
# control, presets, state
# --------------------------------------------------------------------------------------------


def test_state_fields(client: TestClient) -> None:
    state = client.get("/api/state").json()
    for key in ("running", "t_s", "speed", "rtf", "clients", "fault", "preset", "seed",
                "lateness_p99_ms", "epoch"):
        assert key in state
    assert state["running"] is False
    assert state["preset"] == "paper"


def test_control_step_pause_reset_start(client: TestClient) -> None:
    s0 = client.post("/api/control", json={"action": "reset"}).json()
    assert s0["t_s"] == 0.0 and s0["frames"] == 0
    s1 = client.post("/api/control", json={"action": "step"}).json()
    assert s1["running"] is False
    assert s1["t_s"] == pytest.approx(0.02)
    assert s1["frames"] == 1
    s2 = client.post("/api/control", json={"action": "reset", "seed": 7}).json()
    assert s2["t_s"] == 0.0 and s2["seed"] == 7 and s2["frames"] == 0
    assert s2["epoch"] == s1["epoch"] + 1
    s3 = client.post("/api/control", json={"action": "start"}).json()
    assert s3["running"] is True
    # The loop steps on its own now (polled; no timing assertion).
    for _ in range(200):
        if client.get("/api/state").json()["t_s"] > 0.1:
            break
        time.sleep(0.02)
    assert client.get("/api/state").json()["t_s"] > 0.1
    s4 = client.post("/api/control", json={"action": "pause"}).json()
    assert s4["running"] is False
    t_paused = s4["t_s"]
    s5 = client.post("/api/control", json={"action": "step"}).json()
    assert s5["t_s"] == pytest.approx(t_paused + 0.02)


@pytest.mark.parametrize(("body", "field"), [
    ({"action": "warp"}, "action"),
    ({}, "action"),
    ({"action": "reset", "seed": "7"}, "seed"),
    ({"action": "reset", "seed": -1}, "seed"),
    ({"action": "reset", "seed": True}, "seed"),
    ({"action": "reset", "seed": 1.5}, "seed"),
    ({"action": "start", "extra": 1}, "body"),  # an unknown key is never repeated
])
def test_bad_control_is_422_naming_field(client: TestClient, body: dict[str, Any],
                                         field: str) -> None:
    before = client.get("/api/state").json()
    r = client.post("/api/control", json=body)
    assert r.status_code == 422
    items = r.json()["detail"]
    assert any(item["loc"][-1] == field and item["msg"].startswith(f"{field}: ")
               for item in items), items
    assert all("input" not in item and "ctx" not in item for item in items)
    after = client.get("/api/state").json()
    assert (after["running"], after["seed"], after["epoch"]) == (
        before["running"], before["seed"], before["epoch"])


def test_control_nan_seed_is_422_not_500(client: TestClient) -> None:
    r = client.post("/api/control", content=b'{"action": "reset", "seed": NaN}', headers=JSON)
    assert r.status_code == 422
    assert r.json()["detail"][0]["loc"] == ["body", "seed"]
    assert "NaN" not in r.text


@pytest.mark.parametrize("name", scenarios.NAMES)
def test_presets(client: TestClient, name: str) -> None:
    client.patch("/api/params", json={"tether_density_kg_per_m": 0.5})
    r = client.post("/api/preset", json={"name": name})
    assert r.status_code == 200
    state = r.json()
    assert state["preset"] == name and state["t_s"] == 0.0 and state["frames"] == 0
    params = _params(client)
    expected = flat_params(live_config(name))
    assert params["plant"] == scenarios.get(name).plant
    assert params["tether_density_kg_per_m"] == expected["tether_density_kg_per_m"]
    assert params["twin"] is True


def test_unknown_preset_is_422(client: TestClient) -> None:
    before = client.get("/api/state").json()
    r = client.post("/api/preset", json={"name": "moon-landing"})
    assert r.status_code == 422
    assert r.json()["detail"][0]["loc"] == ["body", "name"]
    assert r.json()["detail"][0]["msg"].startswith("name: ")
    assert client.get("/api/state").json()["preset"] == before["preset"]


def test_presets_list(client: TestClient) -> None:
    names = [p["name"] for p in client.get("/api/presets").json()["presets"]]
    assert names == list(scenarios.NAMES)


# --------------------------------------------------------------------------------------------
# schema, CSV, health, docs, static
# --------------------------------------------------------------------------------------------


def test_schema_matches_telemetry(client: TestClient) -> None:
    r = client.get("/api/schema")
    assert r.status_code == 200
    assert r.json() == {"fields": schema_dicts(True)}


def test_csv_header_and_rows_grow(client: TestClient) -> None:
    client.post("/api/control", json={"action": "reset"})
    header, rows = _csv_rows(client)
    assert header == list(field_names(True))
    assert rows == []
    for _ in range(3):
        client.post("/api/control", json={"action": "step"})
    header, rows = _csv_rows(client)
    assert header == list(field_names(True))
    assert len(rows) == 3
    assert all(len(row) == len(header) for row in rows)
    assert [float(row[0]) for row in rows] == pytest.approx([0.0, 0.02, 0.04])
    for row in rows:
        for value in row:
            float(value)  # every cell is a number ("nan" included)
    client.post("/api/control", json={"action": "step"})
    assert len(_csv_rows(client)[1]) == 4
    client.post("/api/preset", json={"name": "paper"})
    assert _csv_rows(client)[1] == []


def test_health(client: TestClient) -> None:
    body = client.get("/api/health").json()
    assert body["status"] == "ok"
    assert set(body) == {"status", "t_s", "running", "clients", "view"}
    assert body["clients"] == 0 and body["view"] == "off"  # (deploy) these apps have no 3D view


def test_openapi_and_docs(client: TestClient) -> None:
    r = client.get("/docs")
    assert r.status_code == 200 and "swagger" in r.text.lower()
    # Offline labs: every asset of the docs page comes from this server.
    assert "http" not in r.text.replace("http-equiv", "")
    for asset in ("/vendor/swagger/swagger-ui-bundle.js", "/vendor/swagger/swagger-ui.css"):
        assert asset in r.text
        assert client.get(asset).status_code == 200
    spec = client.get("/openapi.json").json()
    paths = spec["paths"]
    for path in ("/api/health", "/api/params", "/api/control", "/api/preset", "/api/schema",
                 "/api/state", "/api/telemetry.csv"):
        assert path in paths, path
    patch = paths["/api/params"]["patch"]
    props = patch["requestBody"]["content"]["application/json"]["schema"]["properties"]
    assert {"tether_density_kg_per_m", "wind_dir_deg", "speed", "plant"} <= set(props)


def test_plotly_is_served_from_the_installed_package(client: TestClient) -> None:
    path = plotly_js_path()
    assert path is not None
    r = client.get("/vendor/plotly.min.js")
    assert r.status_code == 200
    assert "javascript" in r.headers["content-type"]
    assert r.content == path.read_bytes()


def test_token_guards_changes_when_configured() -> None:
    app = create_app(_settings(token="s3cret"), lab_options={"running": False})
    with TestClient(app, base_url=BASE) as c:
        assert c.get("/api/params").status_code == 200
        refused = c.patch("/api/params", json={"noise_deg": 1.0})
        assert refused.status_code == 403 and refused.json() == FORBIDDEN
        assert c.post("/api/control", json={"action": "step"}).json() == FORBIDDEN
        assert c.post("/api/preset", json={"name": "paper"}).status_code == 403
        assert c.get("/api/access").json() == {"control": False, "token_required": True}
        ok = c.patch("/api/params", json={"noise_deg": 1.0},
                     headers={"Authorization": "Bearer s3cret"})
        assert ok.status_code == 200 and ok.json()["noise_deg"] == 1.0


def test_websocket_viewer_in_process() -> None:
    app = create_app(_settings(token="s3cret"), lab_options={"running": False})
    with TestClient(app, base_url=BASE) as c, c.websocket_connect(WS) as ws:
        hello = ws.receive_json()
        assert hello["access"] == {"control": False, "token_required": True}
        ws.send_json({"type": "set", "params": {"noise_deg": 2.0}, "id": 7})
        msg = ws.receive_json()
        while msg["type"] != "error":
            msg = ws.receive_json()
        assert msg == {"type": "error", "error": "token: control needs the lab token", "id": 7}
        assert c.get("/api/params").json()["noise_deg"] != 2.0


def test_exposed_host_without_token_generates_one() -> None:
    app = create_app(_settings(host="0.0.0.0"), lab_options={"running": False})
    token = app.state.settings.token
    assert token and len(token) >= 24
    with TestClient(app, base_url=BASE) as c:
        assert c.patch("/api/params", json={"speed": 1}).status_code == 403
        assert c.patch("/api/params", json={"speed": 1},
                       headers={"X-Tetherlab-Token": token}).status_code == 200


# --------------------------------------------------------------------------------------------
# websocket in-process (the live tests cover it over the network)
# --------------------------------------------------------------------------------------------


def test_websocket_hello_and_errors_in_process(client: TestClient) -> None:
    with client.websocket_connect(WS) as ws:
        hello = ws.receive_json()
        assert hello["type"] == "hello"
        assert hello["access"] == {"control": True, "token_required": False}
        assert hello["schema"] == schema_dicts(True)
        assert hello["params"] == _params(client)
        ws.send_text('{"type": "set", "params": {"noise_deg": NaN}}')
        msg = ws.receive_json()
        while msg["type"] != "error":
            msg = ws.receive_json()
        assert msg["error"] == "noise_deg: must be finite"
        ws.send_json({"type": "set", "params": {"noise_deg": 2.0}})
        msg = ws.receive_json()
        while msg["type"] != "params" or msg["params"]["noise_deg"] != 2.0:
            msg = ws.receive_json()
        assert msg["params"]["noise_deg"] == 2.0


def test_websocket_from_a_foreign_origin_is_refused(client: TestClient) -> None:
    from starlette.websockets import WebSocketDisconnect

    with pytest.raises(WebSocketDisconnect), client.websocket_connect(
            WS, headers={"origin": "http://evil.example"}) as ws:
        ws.receive_json()


# --------------------------------------------------------------------------------------------
# encoding and per-client queues
# --------------------------------------------------------------------------------------------


def test_encoding_turns_nan_and_infinity_into_null() -> None:
    text = encode({"rows": [[math.nan, math.inf, -math.inf, 1.5]],
                   "arr": np.array([np.nan, 2.0]), "x": np.float64("nan")})
    assert text == '{"rows":[[null,null,null,1.5]],"arr":[null,2.0],"x":null}'


def test_client_queue_drops_oldest_frames_first() -> None:
    sent: list[str] = []

    async def send(text: str) -> None:
        sent.append(text)

    async def scenario() -> Client:
        c = Client(send, maxsize=5)
        c.offer("state", "s0")
        for i in range(10):
            c.offer("frames", f"f{i}")
        return c

    c = asyncio.run(scenario())
    assert len(c) == 5
    assert c.dropped == 6
    assert c.queued() == ["s0", "f6", "f7", "f8", "f9"]


def test_client_queue_is_bounded_in_bytes() -> None:
    async def send(text: str) -> None:
        pass

    async def scenario() -> Client:
        c = Client(send, maxsize=1000, maxbytes=10_000)
        for _ in range(100):
            c.offer("frames", "x" * 1000)
        return c

    c = asyncio.run(scenario())
    assert c.queued_bytes <= 10_000
    assert len(c) == 10 and c.dropped == 90
