"""Who may control, and from where (app/routes/deps.py), in process: the lab token on every
channel it can arrive by, the websocket handshake, the origin check, which bodies count as JSON,
and the loop-not-running answer.

A configured token grants control only when presented exactly: never empty, never whitespace, never
in another case, never a prefix, a suffix or an extension of itself. That holds for
``Authorization: Bearer``, ``X-Tetherlab-Token``, ``?token=``, the ``tetherlab_token`` cookie and
the ``/ws`` handshake. With no token configured (or an empty / blank ``TETHERLAB_TOKEN``) on
loopback, everyone controls. A browser ``Origin`` must be the server's own (same scheme, host and
port) or one of the allowed origins.
"""

from __future__ import annotations

from collections.abc import Iterator
from typing import Any
from urllib.parse import quote

import pytest
from fastapi import FastAPI
from fastapi.testclient import TestClient
from starlette.requests import Request
from starlette.websockets import WebSocketDisconnect

from app.main import create_app
from app.routes.deps import (
    UNAVAILABLE_DETAIL,
    access,
    is_json_content_type,
    lab_token,
    origin_ok,
    own_origin,
    presented_tokens,
    token_matches,
    token_ok,
)
from app.settings import Settings, with_token

TOKEN = "Lab-Tok3n-42xy"
ALLOWED_ORIGIN = "http://lab.example:8443"
REFUSED = "token: control needs the lab token"

#: Presented values that are not the token: each must leave the client a viewer.
NEAR_MISSES: dict[str, str] = {
    "empty": "",
    "space": " ",
    "blank": "   ",
    "lower": TOKEN.lower(),
    "upper": TOKEN.upper(),
    "swapcase": TOKEN.swapcase(),
    "prefix": TOKEN[:-1],
    "first_char": TOKEN[:1],
    "suffix": TOKEN[1:],
    "extended": TOKEN + "x",
    "prepended": "x" + TOKEN,
    "doubled": TOKEN + TOKEN,
    "one_char_changed": TOKEN[:3] + ("_" if TOKEN[3] != "_" else "-") + TOKEN[4:],
    "inner_space": TOKEN[:4] + " " + TOKEN[4:],
}


def _settings(**kwargs: Any) -> Settings:
    return Settings(**{"host": "127.0.0.1", "token": None, "allowed_origins": [], "viser": False,
                       **kwargs})


def _request(app: Any, headers: dict[str, str] | None = None, scheme: str = "http",
             query: bytes = b"") -> Request:
    raw = [(k.lower().encode("latin-1"), v.encode("latin-1")) for k, v in (headers or {}).items()]
    return Request({"type": "http", "scheme": scheme, "method": "GET", "path": "/",
                    "query_string": query, "headers": raw, "app": app,
                    "server": ("127.0.0.1", 8000)})


def _bare_app(**settings: Any) -> FastAPI:
    app = FastAPI()
    app.state.settings = _settings(**settings)
    return app


@pytest.fixture(scope="module")
def lab() -> Iterator[TestClient]:
    """A paused in-process lab with ``TOKEN`` configured and one extra allowed origin."""
    app = create_app(_settings(token=TOKEN, allowed_origins=[ALLOWED_ORIGIN]),
                     lab_options={"running": False})
    with TestClient(app) as c:
        yield c


@pytest.fixture(autouse=True)
def _no_cookies(request: pytest.FixtureRequest) -> Iterator[None]:
    """No test inherits a cookie another one was handed."""
    if "lab" not in request.fixturenames:
        yield
        return
    client: TestClient = request.getfixturevalue("lab")
    client.cookies.clear()
    yield
    client.cookies.clear()


def _controls(lab: TestClient, *, query: str = "", headers: dict[str, str] | None = None) -> bool:
    r = lab.get("/api/access" + query, headers=headers or {})
    assert r.status_code == 200
    assert r.json()["token_required"] is True
    return bool(r.json()["control"])


def _channels(value: str) -> dict[str, dict[str, Any]]:
    """The ways a client can present ``value``: keyword arguments of :func:`_controls`."""
    return {
        "bearer": {"headers": {"Authorization": f"Bearer {value}"}},
        "x-header": {"headers": {"X-Tetherlab-Token": value}},
        "query": {"query": f"?token={quote(value, safe='')}"},
        "cookie": {"headers": {"Cookie": f"tetherlab_token={quote(value, safe='')}"}},
    }


# -- the comparison itself ------------------------------------------------------------------------
@pytest.mark.parametrize("given", [*NEAR_MISSES.values(), None])
def test_token_matches_only_the_exact_token(given: str | None) -> None:
    assert token_matches(TOKEN, TOKEN) is True
    assert token_matches(given, TOKEN) is False


@pytest.mark.parametrize("text", ["a", "é", "\u2603 snow", "\ud800", "x\udfffy"])
def test_token_matches_any_text_without_raising(text: str) -> None:
    # Lone surrogates (possible in a decoded query or websocket text) compare, they do not raise.
    assert token_matches(text, text) is True
    assert token_matches(text + "!", text) is False
    assert token_matches(text, text + "!") is False


def test_an_empty_expected_token_matches_nothing_presented_empty() -> None:
    assert token_matches("", "") is False


@pytest.mark.parametrize("token", ["XXXX", "xxxx", "None", "null", "bearer"])
def test_a_request_carrying_nothing_never_controls_whatever_the_token(token: str) -> None:
    app = _bare_app(token=token)
    bare = _request(app)
    assert presented_tokens(bare) == []
    assert token_ok(bare) is False
    assert access(bare) == {"control": False, "token_required": True}
    assert token_ok(_request(app, {"X-Tetherlab-Token": token})) is True


def test_surrounding_whitespace_of_a_header_token_is_not_part_of_it() -> None:
    """RFC 9110: optional whitespace around a field value is not part of it."""
    app = _bare_app(token=TOKEN)
    for headers in ({"X-Tetherlab-Token": f"  {TOKEN} "}, {"Authorization": f"Bearer {TOKEN}  "}):
        assert presented_tokens(_request(app, headers)) == [TOKEN]
        assert token_ok(_request(app, headers)) is True


# -- REST: every channel ----------------------------------------------------------------------------
def test_without_any_token_a_client_is_a_viewer(lab: TestClient) -> None:
    assert _controls(lab) is False
    r = lab.patch("/api/params", json={"noise_deg": 0.6})
    assert r.status_code == 403 and r.json()["detail"][0]["msg"] == REFUSED


@pytest.mark.parametrize("channel", ["bearer", "x-header", "query", "cookie"])
def test_the_exact_token_controls_on_every_channel(lab: TestClient, channel: str) -> None:
    kwargs = _channels(TOKEN)[channel]
    assert _controls(lab, **kwargs) is True
    query = kwargs.get("query", "")
    r = lab.patch("/api/params" + query, json={"noise_deg": 0.6}, headers=kwargs.get("headers", {}))
    assert r.status_code == 200 and r.json()["noise_deg"] == 0.6


@pytest.mark.parametrize("channel", ["bearer", "x-header", "query", "cookie"])
@pytest.mark.parametrize("miss", sorted(NEAR_MISSES))
def test_near_misses_never_control(lab: TestClient, channel: str, miss: str) -> None:
    kwargs = _channels(NEAR_MISSES[miss])[channel]
    assert _controls(lab, **kwargs) is False, (channel, miss)


def test_near_misses_change_nothing(lab: TestClient) -> None:
    before = lab.get("/api/params").json()
    for miss in NEAR_MISSES.values():
        for channel, kwargs in _channels(miss).items():
            r = lab.patch("/api/params" + kwargs.get("query", ""), json={"noise_deg": 3.0},
                          headers=kwargs.get("headers", {}))
            assert r.status_code == 403, (channel, miss)
    assert lab.get("/api/params").json() == before


@pytest.mark.parametrize("header", [f"bearer {TOKEN}", f"BEARER {TOKEN}", f"Bearer  {TOKEN}"])
def test_bearer_scheme_is_case_insensitive_and_allows_several_spaces(lab: TestClient,
                                                                     header: str) -> None:
    # RFC 9110: the auth-scheme is case-insensitive and followed by one or more spaces.
    assert _controls(lab, headers={"Authorization": header}) is True


@pytest.mark.parametrize("header", [f"Basic {TOKEN}", f"Bearer{TOKEN}", TOKEN, "Bearer",
                                    "Bearer ", f"Token {TOKEN}", f"{TOKEN} Bearer"])
def test_other_authorization_schemes_do_not_control(lab: TestClient, header: str) -> None:
    assert _controls(lab, headers={"Authorization": header}) is False


def test_one_valid_channel_is_enough_whatever_the_others_carry(lab: TestClient) -> None:
    wrong = NEAR_MISSES["lower"]
    channels = _channels(TOKEN)
    for good in channels:
        for bad, bad_kwargs in _channels(wrong).items():
            if bad == good:
                continue
            headers = {**bad_kwargs.get("headers", {}), **channels[good].get("headers", {})}
            query = channels[good].get("query", "") or bad_kwargs.get("query", "")
            assert _controls(lab, query=query, headers=headers) is True, (good, bad)


# -- /ws: the handshake decides -----------------------------------------------------------------
def _ws_hello(lab: TestClient, url: str = "/ws", headers: dict[str, str] | None = None
              ) -> dict[str, Any]:
    with lab.websocket_connect(url, headers=headers or {}) as ws:
        hello = ws.receive_json()
        assert hello["type"] == "hello"
        if not hello["access"]["control"]:
            ws.send_json({"type": "control", "action": "step", "id": "c"})
            msg = ws.receive_json()
            while msg["type"] != "error":
                msg = ws.receive_json()
            assert msg == {"type": "error", "error": REFUSED, "id": "c"}
        return hello["access"]


def _ws_channels(value: str) -> dict[str, tuple[str, dict[str, str]]]:
    return {
        "query": (f"/ws?token={quote(value, safe='')}", {}),
        "cookie": ("/ws", {"cookie": f"tetherlab_token={quote(value, safe='')}"}),
        "bearer": ("/ws", {"authorization": f"Bearer {value}"}),
        "x-header": ("/ws", {"x-tetherlab-token": value}),
    }


@pytest.mark.parametrize("channel", ["query", "cookie", "bearer", "x-header"])
def test_ws_controls_only_with_the_exact_token(lab: TestClient, channel: str) -> None:
    url, headers = _ws_channels(TOKEN)[channel]
    assert _ws_hello(lab, url, headers) == {"control": True, "token_required": True}
    for miss in ("empty", "blank", "lower", "prefix", "extended", "suffix"):
        url, headers = _ws_channels(NEAR_MISSES[miss])[channel]
        assert _ws_hello(lab, url, headers) == {"control": False, "token_required": True}, miss
    assert _ws_hello(lab) == {"control": False, "token_required": True}


# -- no token configured ----------------------------------------------------------------------------
@pytest.mark.parametrize("token", [None, "", " ", "\t\n "])
def test_no_or_blank_token_on_loopback_lets_everyone_control(token: str | None) -> None:
    settings = _settings(token=token)
    assert settings.token is None and not settings.token_required
    assert with_token(settings) == (settings, False)
    app = create_app(settings, lab_options={"running": False})
    # An open lab answers loopback host names only (DNS rebinding), so the client is 127.0.0.1.
    with TestClient(app, base_url="http://127.0.0.1:8000") as c:
        assert c.get("/api/access").json() == {"control": True, "token_required": False}
        assert c.get("/api/access?token=").json()["control"] is True
        assert "set-cookie" not in c.get("/?token=").headers
        assert c.patch("/api/params", json={"speed": 1}).status_code == 200


def test_an_app_without_settings_requires_no_token_and_accepts_no_foreign_origin() -> None:
    app = FastAPI()  # no app.state.settings at all
    req = _request(app, {"host": "127.0.0.1:8000"})
    assert lab_token(req) is None and token_ok(req) is True
    assert origin_ok(req) is True  # no Origin header: a script
    assert origin_ok(_request(app, {"host": "127.0.0.1:8000", "origin": "http://127.0.0.1:8000"}))
    assert not origin_ok(_request(app, {"host": "127.0.0.1:8000", "origin": "http://evil:8000"}))


# -- origins ----------------------------------------------------------------------------------------
@pytest.mark.parametrize("origin", ["http://testserver", "http://TestServer/",
                                    ALLOWED_ORIGIN, ALLOWED_ORIGIN.upper(), ALLOWED_ORIGIN + "/"])
def test_own_and_allowed_origins_may_change(lab: TestClient, origin: str) -> None:
    r = lab.patch("/api/params", json={"speed": 1},
                  headers={"Authorization": f"Bearer {TOKEN}", "Origin": origin})
    assert r.status_code == 200, origin
    with lab.websocket_connect("/ws", headers={"origin": origin}) as ws:
        assert ws.receive_json()["type"] == "hello"


@pytest.mark.parametrize("origin", ["http://evil.example", "null", "", "testserver", "https://testserver",
                                    "http://testserver.evil", "http://testserver:81",
                                    "https://lab.example:8443", "http://lab.example",
                                    "http://lab.example:8442", "http://lab.example:8444",
                                    "http://[::1", "http://lab.example:8443.evil"])
def test_foreign_or_malformed_origins_are_refused(lab: TestClient, origin: str) -> None:
    r = lab.patch("/api/params", json={"speed": 1},
                  headers={"Authorization": f"Bearer {TOKEN}", "Origin": origin})
    assert r.status_code == 403, origin
    assert r.json()["detail"][0]["loc"] == ["header", "origin"]
    with pytest.raises(WebSocketDisconnect), lab.websocket_connect(
            "/ws", headers={"origin": origin}) as ws:
        ws.receive_json()


def test_origin_is_checked_before_the_token(lab: TestClient) -> None:
    r = lab.patch("/api/params", json={"speed": 1}, headers={"Origin": "http://evil.example"})
    assert r.status_code == 403 and r.json()["detail"][0]["loc"] == ["header", "origin"]
    r = lab.patch("/api/params", json={"speed": 1}, headers={"Origin": "http://testserver"})
    assert r.status_code == 403 and r.json()["detail"][0]["loc"] == ["header", "authorization"]


def test_each_allowed_origin_is_accepted_and_only_those() -> None:
    listed = ["https://a.example", "http://b.example:81", "http://c.example:8080"]
    app = _bare_app(token="t", allowed_origins=listed)
    for origin in listed:
        assert origin_ok(_request(app, {"host": "lab:8000", "origin": origin})), origin
    for origin in ("https://a.example:444", "http://a.example", "http://b.example:80",
                   "http://b.example:811", "http://c.example", "https://c.example:8080",
                   "http://x.c.example:8080"):
        assert not origin_ok(_request(app, {"host": "lab:8000", "origin": origin})), origin


def test_own_origin_without_a_host_header_is_none() -> None:
    app = FastAPI()
    assert own_origin(_request(app)) is None
    assert own_origin(_request(app, {"host": ""})) is None
    assert not origin_ok(_request(app, {"origin": "http://127.0.0.1:8000"}))


@pytest.mark.parametrize(("scheme", "host", "want"), [
    ("http", "Lab.Example", ("http", "lab.example", 80)),
    ("ws", "lab.example:8000", ("http", "lab.example", 8000)),
    ("https", "lab.example", ("https", "lab.example", 443)),
    ("wss", "lab.example", ("https", "lab.example", 443)),
    ("wss", "lab.example:8443", ("https", "lab.example", 8443)),
])
def test_own_origin_maps_websocket_schemes_to_http(scheme: str, host: str, want: tuple) -> None:
    assert own_origin(_request(FastAPI(), {"host": host}, scheme=scheme)) == want


def test_tls_websocket_from_its_own_https_page_is_same_origin() -> None:
    app = _bare_app(token="t")
    wss = _request(app, {"host": "lab.example", "origin": "https://lab.example"}, scheme="wss")
    assert origin_ok(wss) is True
    plain = _request(app, {"host": "lab.example", "origin": "http://lab.example"}, scheme="wss")
    assert origin_ok(plain) is False


# -- bodies and availability ------------------------------------------------------------------------
@pytest.mark.parametrize("value", ["application/json", "Application/JSON",
                                   "application/json; charset=utf-8",
                                   "application/json;charset=utf-8; q=1",
                                   " application/json ", "application/problem+json",
                                   "application/vnd.api+json; charset=utf-8"])
def test_json_content_types(value: str) -> None:
    assert is_json_content_type(value) is True


@pytest.mark.parametrize("value", [None, "", "text/plain", "text/json", "text/x+json",
                                   "application/jsonx", "application/x-www-form-urlencoded",
                                   "json", "+json", "application/json charset=utf-8",
                                   "multipart/form-data; boundary=+json"])
def test_non_json_content_types(value: str | None) -> None:
    assert is_json_content_type(value) is False


def test_before_start_and_after_stop_the_api_answers_503() -> None:
    app = create_app(_settings(), lab_options={"running": False})
    before = TestClient(app, base_url="http://127.0.0.1:8000")  # no lifespan: nothing started
    r = before.get("/api/params")
    assert r.status_code == 503 and r.json() == {"detail": UNAVAILABLE_DETAIL}
    with TestClient(app, base_url="http://127.0.0.1:8000") as c:
        assert c.get("/api/params").status_code == 200
    r = before.get("/api/params")  # stopped
    assert r.status_code == 503 and r.json() == {"detail": UNAVAILABLE_DETAIL}
