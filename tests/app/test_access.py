"""Access control of an exposed lab, on the real server started with ``TETHERLAB_TOKEN``
(``secured_server``): viewers and controllers over REST, ``/ws`` and the viser GUI; the token as
``Authorization: Bearer``, ``X-Tetherlab-Token``, ``?token=`` once then the cookie; origin checks on
both websockets; and ``tetherlab serve --host 0.0.0.0`` generating and printing a token.
"""

from __future__ import annotations

import contextlib
import json
import re
import time
from collections.abc import Callable, Iterator
from typing import Any

import httpx
import pytest
from viser_client import SUBPROTOCOL, ViserTestClient, wait_gui
from websockets.exceptions import InvalidStatus
from websockets.sync.client import ClientConnection, connect
from ws_helpers import ws_until

from app.main import token_cookie_header
from app.server import free_port, spawn, stop, wait_healthy
from app.settings import Settings, is_loopback, with_token
from app.view3d import BUTTON_LABELS, CONTROL_LABELS

FORBIDDEN = {"detail": [{"loc": ["header", "authorization"],
                         "msg": "token: control needs the lab token", "type": "forbidden"}]}
REFUSED = "token: control needs the lab token"
DENSITY = CONTROL_LABELS["tether_density_kg_per_m"]


@pytest.fixture
def lab(secured_server: Any, reset_secured: Callable[[], Any]) -> Iterator[Any]:
    """The secured server, reset to the paper preset (x1, running) before and after the test."""
    yield secured_server
    reset_secured()


def params(lab: Any) -> dict[str, Any]:
    r = httpx.get(lab.base_url + "/api/params")
    assert r.status_code == 200
    return r.json()


@contextlib.contextmanager
def ws_connect(lab: Any, query: str = "", **kwargs: Any) -> Iterator[ClientConnection]:
    with connect(f"{lab.ws_url}/ws{query}", open_timeout=5, **kwargs) as ws:
        yield ws




@contextlib.contextmanager
def viser_client(lab: Any, **kwargs: Any) -> Iterator[ViserTestClient]:
    client = ViserTestClient(f"{lab.ws_url}/viser", **kwargs)
    try:
        client.send_camera()
        yield client
    finally:
        client.close()




# -- settings and helpers (no server) -------------------------------------------------------------
def test_loopback_and_token_rules() -> None:
    for host in ("127.0.0.1", "127.1.2.3", "localhost", "::1", "[::1]"):
        assert is_loopback(host), host
    for host in ("0.0.0.0", "::", "", "192.168.1.5", "lab.example"):
        assert not is_loopback(host), host
    local = Settings(host="127.0.0.1", token=None)
    assert with_token(local) == (local, False)  # loopback, no token: everyone controls
    explicit = Settings(host="127.0.0.1", token="t")
    assert with_token(explicit) == (explicit, False) and explicit.token_required
    exposed, generated = with_token(Settings(host="0.0.0.0", token=None))
    assert generated and exposed.token and len(exposed.token) >= 24
    assert Settings(host="0.0.0.0", token="given").token == "given"
    assert Settings(token="").token is None
    assert "t0k3n" not in repr(Settings(token="t0k3n"))
    assert Settings(allowed_origins="https://A.example/, http://b:81").allowed_origins == [
        "https://a.example", "http://b:81"]
    assert token_cookie_header("abc") == b"tetherlab_token=abc; HttpOnly; Path=/; SameSite=Strict"


# -- REST -----------------------------------------------------------------------------------------
def test_rest_viewer_is_refused_and_nothing_changes(lab: Any) -> None:
    before = params(lab)
    cases = [("PATCH", "/api/params", {"tether_density_kg_per_m": 0.3}),
             ("POST", "/api/control", {"action": "pause"}),
             ("POST", "/api/preset", {"name": "nonlinear-climb"})]
    for method, path, body in cases:
        for headers in ({}, {"Authorization": "Bearer wrong"}, {"X-Tetherlab-Token": "wrong"}):
            r = httpx.request(method, lab.base_url + path, json=body, headers=headers)
            assert r.status_code == 403, (method, path, headers, r.text)
            assert r.json() == FORBIDDEN
        r = httpx.request(method, lab.base_url + path + "?token=wrong", json=body)
        assert r.status_code == 403 and "set-cookie" not in r.headers
    assert params(lab) == before
    state = httpx.get(lab.base_url + "/api/state").json()
    assert state["running"] is True and state["preset"] == "paper"
    # Reading stays open to viewers.
    for path in ("/", "/api/health", "/api/schema", "/api/presets", "/viser/"):
        assert httpx.get(lab.base_url + path).status_code == 200, path
    assert httpx.get(lab.base_url + "/api/access").json() == {"control": False,
                                                              "token_required": True}


def test_rest_token_as_header_bearer_query_and_cookie(lab: Any) -> None:
    url = lab.base_url + "/api/params"
    r = httpx.patch(url, json={"noise_deg": 0.6}, headers={"Authorization": f"Bearer {lab.token}"})
    assert r.status_code == 200 and r.json()["noise_deg"] == 0.6
    r = httpx.patch(url, json={"noise_deg": 0.7}, headers={"X-Tetherlab-Token": lab.token})
    assert r.status_code == 200 and r.json()["noise_deg"] == 0.7
    r = httpx.patch(url + f"?token={lab.token}", json={"noise_deg": 0.8})
    assert r.status_code == 200 and r.json()["noise_deg"] == 0.8

    # ?token= once on a page: an HttpOnly, SameSite=Strict cookie; then the cookie alone controls.
    page = httpx.get(f"{lab.base_url}/?token={lab.token}")
    assert page.status_code == 200
    cookie = page.headers["set-cookie"]
    assert cookie.startswith(f"tetherlab_token={lab.token};")
    assert "HttpOnly" in cookie and "SameSite=Strict" in cookie and "Path=/" in cookie
    viser_page = httpx.get(f"{lab.base_url}/viser/?token={lab.token}")
    assert viser_page.status_code == 200 and "tetherlab_token=" in viser_page.headers["set-cookie"]
    assert "set-cookie" not in httpx.get(f"{lab.base_url}/?token=wrong").headers
    with httpx.Client(base_url=lab.base_url) as browser:
        browser.get(f"/?token={lab.token}")
        assert browser.cookies.get("tetherlab_token") == lab.token
        assert browser.get("/api/access").json() == {"control": True, "token_required": True}
        r = browser.patch("/api/params", json={"noise_deg": 0.9})
        assert r.status_code == 200 and r.json()["noise_deg"] == 0.9
        r = browser.post("/api/control", json={"action": "start"})
        assert r.status_code == 200
    assert params(lab)["noise_deg"] == 0.9


def test_rest_change_from_a_foreign_origin_is_refused(lab: Any) -> None:
    before = params(lab)
    r = httpx.patch(lab.base_url + "/api/params", json={"noise_deg": 1.5},
                    headers={**lab.auth, "Origin": "http://evil.example"})
    assert r.status_code == 403 and r.json()["detail"][0]["loc"] == ["header", "origin"]
    assert params(lab) == before
    for origin in (lab.base_url, lab.allowed_origin):
        r = httpx.patch(lab.base_url + "/api/params", json={"noise_deg": before["noise_deg"]},
                        headers={**lab.auth, "Origin": origin})
        assert r.status_code == 200, origin


# -- /ws ------------------------------------------------------------------------------------------
def test_ws_viewer_streams_but_cannot_control(lab: Any) -> None:
    before = params(lab)
    with ws_connect(lab) as ws:
        hello = json.loads(ws.recv(timeout=5))
        assert hello["type"] == "hello"
        assert hello["access"] == {"control": False, "token_required": True}
        assert hello["params"] == before
        ws_until(ws, lambda m: m["type"] == "frames" and len(m["rows"]) > 0)
        for i, msg in enumerate([{"type": "set", "params": {"tether_density_kg_per_m": 0.3}},
                                 {"type": "control", "action": "pause"},
                                 {"type": "preset", "name": "windy-climb"}]):
            ws.send(json.dumps({**msg, "id": f"r{i}"}))
            err = ws_until(ws, lambda m: m["type"] == "error")
            assert err == {"type": "error", "error": REFUSED, "id": f"r{i}"}
        # Still open and streaming; nothing changed.
        ws_until(ws, lambda m: m["type"] == "frames")
        ws.send("not json")
        assert ws_until(ws, lambda m: m["type"] == "error")["error"].startswith("message:")
    assert params(lab) == before
    assert httpx.get(lab.base_url + "/api/state").json()["running"] is True


@pytest.mark.parametrize("how", ["query", "cookie", "bearer", "x-tetherlab-token"])
def test_ws_controller(lab: Any, how: str) -> None:
    query, headers = "", {}
    if how == "query":
        query = f"?token={lab.token}"
    elif how == "cookie":
        headers = {"Cookie": f"tetherlab_token={lab.token}"}
    elif how == "bearer":
        headers = {"Authorization": f"Bearer {lab.token}"}
    else:
        headers = {"X-Tetherlab-Token": lab.token}
    with ws_connect(lab, query, additional_headers=headers) as ws:
        hello = json.loads(ws.recv(timeout=5))
        assert hello["access"] == {"control": True, "token_required": True}
        ws.send(json.dumps({"type": "set", "params": {"tether_density_kg_per_m": 0.35}}))
        ws_until(ws, lambda m: m["type"] == "params"
                 and m["params"]["tether_density_kg_per_m"] == 0.35)
    assert params(lab)["tether_density_kg_per_m"] == 0.35


def test_ws_origin_check(lab: Any) -> None:
    for origin in ("http://evil.example", "null", f"http://127.0.0.1:{free_port()}"):
        with pytest.raises(InvalidStatus) as info, ws_connect(lab, origin=origin):
            pass
        assert info.value.response.status_code == 403, origin
    for origin in (lab.base_url, lab.allowed_origin):  # same origin, and the allowlist
        with ws_connect(lab, origin=origin) as ws:
            assert json.loads(ws.recv(timeout=5))["type"] == "hello"


# -- the viser GUI ---------------------------------------------------------------------------------
def test_viser_viewer_is_read_only(lab: Any) -> None:
    before = params(lab)
    with viser_client(lab) as viewer:
        slider = wait_gui(viewer, DENSITY)
        assert slider.props["disabled"] is True
        start = wait_gui(viewer, BUTTON_LABELS["pause"])
        assert start.props["disabled"] is True
        assert viewer.wait_for(lambda c: "/quad" in c.nodes
                               and len(c.nodes["/quad"].positions) >= 3)  # the scene is live
        viewer.set_gui_value(slider.uuid, 0.3)
        viewer.set_gui_value(start.uuid, True)
        time.sleep(0.7)
        assert viewer.closed is None
    assert params(lab) == before
    assert httpx.get(lab.base_url + "/api/state").json()["running"] is True


def test_viser_controller_with_the_cookie(lab: Any) -> None:
    with viser_client(lab, additional_headers={"Cookie": f"tetherlab_token={lab.token}"}) as c:
        slider = wait_gui(c, DENSITY)
        assert slider.props["disabled"] is False
        c.set_gui_value(slider.uuid, 0.4)
        deadline = time.monotonic() + 5
        while params(lab)["tether_density_kg_per_m"] != 0.4 and time.monotonic() < deadline:
            time.sleep(0.05)
        assert params(lab)["tether_density_kg_per_m"] == 0.4


def test_viser_origin_check(lab: Any) -> None:
    with pytest.raises(InvalidStatus) as info:
        ViserTestClient(f"{lab.ws_url}/viser", additional_headers={"Origin": "http://evil.example"})
    assert info.value.response.status_code == 403
    for origin in (lab.base_url, lab.allowed_origin):
        with viser_client(lab, additional_headers={"Origin": origin}) as client:
            assert client.subprotocol == SUBPROTOCOL
            assert wait_gui(client, DENSITY).props["disabled"] is True  # a viewer still


# -- an exposed host without TETHERLAB_TOKEN -------------------------------------------------------
def test_exposed_host_generates_and_prints_a_token(tmp_path: Any) -> None:
    log_path = tmp_path / "exposed.log"
    port = free_port("0.0.0.0")
    with log_path.open("wb") as log_file:
        proc = spawn(port, host="0.0.0.0", log_file=log_file,
                     env={"TETHERLAB_TOKEN": "", "TETHERLAB_VISER": "0"})
        try:
            base = f"http://127.0.0.1:{port}"
            wait_healthy(base, proc, timeout_s=30.0)
            text = log_path.read_text()
            match = re.search(r"^control token: (\S+)$", text, re.M)
            assert match, text
            token = match.group(1)
            assert f"?token={token}" in text
            r = httpx.patch(base + "/api/params", json={"speed": 1})
            assert r.status_code == 403 and r.json() == FORBIDDEN
            r = httpx.patch(base + "/api/params", json={"speed": 1},
                            headers={"Authorization": f"Bearer {token}"})
            assert r.status_code == 200
            with connect(base.replace("http", "ws", 1) + "/ws") as ws:
                hello = json.loads(ws.recv(timeout=5))
                assert hello["access"] == {"control": False, "token_required": True}
            with connect(base.replace("http", "ws", 1) + f"/ws?token={token}") as ws:
                hello = json.loads(ws.recv(timeout=5))
                assert hello["access"] == {"control": True, "token_required": True}
            assert httpx.get(base + "/viser/").status_code == 404  # TETHERLAB_VISER=0
            assert httpx.get(f"{base}/?token={token}").status_code == 200
            # The server's logs never show a ?token= value.
            deadline = time.monotonic() + 5
            while "/?token=***" not in log_path.read_text() and time.monotonic() < deadline:
                time.sleep(0.05)
            logged = log_path.read_text()
            assert "/?token=***" in logged and "/ws?token=***" in logged, logged
            assert f"token={token}" not in logged.replace(f"?token={token} once", "")
        finally:
            stop(proc)
