"""The lab token's edge cases, in process, on every channel a token can arrive by.

A configured token grants control only when presented exactly: never empty, never whitespace, never
in another case, never a prefix, a suffix or an extension of itself. That holds for
``Authorization: Bearer``, ``X-Tetherlab-Token``, ``?token=``, the ``tetherlab_token`` cookie, the
``/ws`` handshake, and for the cookie that a page opened with ``?token=`` hands out. With no token
configured (or an empty / blank ``TETHERLAB_TOKEN``) on loopback, everyone controls.
"""

from __future__ import annotations

from collections.abc import Iterator
from typing import Any
from urllib.parse import quote

import pytest
from fastapi.testclient import TestClient
from starlette.websockets import WebSocketDisconnect

from app.main import create_app
from app.routes.deps import token_matches
from app.settings import Settings, is_loopback, normalize_origin, with_token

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


@pytest.fixture(scope="module")
def lab() -> Iterator[TestClient]:
    """A paused in-process lab with ``TOKEN`` configured and one extra allowed origin."""
    app = create_app(_settings(token=TOKEN, allowed_origins=[ALLOWED_ORIGIN]),
                     lab_options={"running": False})
    with TestClient(app) as c:
        yield c


@pytest.fixture(autouse=True)
def _no_cookies(lab: TestClient) -> Iterator[None]:
    """No test inherits a cookie another one was handed."""
    lab.cookies.clear()
    yield
    lab.cookies.clear()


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


# -- the cookie a ?token= page hands out ----------------------------------------------------------
@pytest.mark.parametrize("path", ["/", "/api/access", "/api/health"])
def test_only_the_exact_query_token_hands_out_the_cookie(lab: TestClient, path: str) -> None:
    for miss in NEAR_MISSES.values():
        r = lab.get(f"{path}?token={quote(miss, safe='')}")
        assert r.status_code == 200
        assert "set-cookie" not in r.headers, (path, miss)
    assert "set-cookie" not in lab.get(path).headers
    assert "set-cookie" not in lab.get(f"{path}?tokenx={TOKEN}").headers
    r = lab.get(f"{path}?token={TOKEN}")
    assert r.status_code == 200
    assert r.headers["set-cookie"].startswith(f"tetherlab_token={TOKEN};")


def test_an_empty_query_token_gives_no_control_at_all(lab: TestClient) -> None:
    """``GET /?token=`` must neither set the control cookie nor let the next request control."""
    browser = lab  # a browser: its cookie jar keeps what it is handed (empty at the start)
    r = browser.get("/?token=")
    assert r.status_code == 200 and "set-cookie" not in r.headers
    assert not browser.cookies
    assert browser.get("/api/access").json()["control"] is False
    assert browser.patch("/api/params", json={"noise_deg": 0.7}).status_code == 403
    browser.get(f"/?token={TOKEN}")
    assert browser.cookies.get("tetherlab_token") == TOKEN
    assert browser.get("/api/access").json()["control"] is True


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


@pytest.mark.parametrize("token", [None, "", "  "])
def test_blank_token_on_an_exposed_host_is_replaced_by_a_generated_one(token: str | None) -> None:
    settings, generated = with_token(_settings(host="0.0.0.0", token=token))
    assert generated is True
    assert settings.token and settings.token.strip() == settings.token and len(settings.token) >= 24
    assert settings.token_required and settings.exposed
    other, _ = with_token(_settings(host="0.0.0.0", token=token))
    assert other.token != settings.token  # random, not a constant


@pytest.mark.parametrize("host", ["127.0.0.1", "127.255.0.9", "localhost", "LocalHost", " ::1 ",
                                  "[::1]", "0:0:0:0:0:0:0:1"])
def test_loopback_hosts(host: str) -> None:
    assert is_loopback(host)
    assert not _settings(host=host).exposed


@pytest.mark.parametrize("host", ["0.0.0.0", "::", "", "128.0.0.1", "10.0.0.1", "localhost.evil",
                                  "Xlocalhost", "localhostX", "X::1",
                                  "[::2]", "lab.example", "not an address"])
def test_exposed_hosts(host: str) -> None:
    assert not is_loopback(host)
    assert _settings(host=host).exposed


def test_allowed_origins_are_normalised_from_a_list_or_a_comma_string() -> None:
    expected = ["https://a.example", "http://b:81"]
    assert _settings(allowed_origins=" https://A.example/ ,, http://b:81 ,").allowed_origins == expected
    assert _settings(allowed_origins=["https://A.example/", " ", "http://B:81"]).allowed_origins == (
        expected)
    assert _settings(allowed_origins=("https://a.example",)).allowed_origins == expected[:1]
    assert _settings(allowed_origins="").allowed_origins == []
    assert normalize_origin("  HTTP://X.Example:9/ ") == "http://x.example:9"
    assert normalize_origin("http://BOX") == "http://box"


def test_a_generated_token_carries_24_random_bytes() -> None:
    import base64

    settings, _ = with_token(_settings(host="0.0.0.0"))
    assert settings.token is not None and len(settings.token) == 32
    assert len(base64.urlsafe_b64decode(settings.token + "=" * (-len(settings.token) % 4))) == 24
