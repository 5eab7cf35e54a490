"""The access layer's helpers on their own: the loop-not-running answer, requests that carry no
token at all (whatever the token is), origins of TLS websockets and requests without ``Host``,
an app without settings, and which bodies count as JSON."""

from __future__ import annotations

from typing import Any

import pytest
from fastapi import FastAPI
from fastapi.testclient import TestClient
from starlette.requests import Request

from app.main import create_app
from app.routes.deps import (
    UNAVAILABLE_DETAIL,
    access,
    is_json_content_type,
    lab_token,
    origin_ok,
    own_origin,
    presented_tokens,
    token_ok,
)
from app.settings import Settings


def _settings(**kwargs: Any) -> Settings:
    return Settings(**{"host": "127.0.0.1", "token": None, "allowed_origins": [], "viser": False,
                       **kwargs})


def _request(app: Any, headers: dict[str, str] | None = None, scheme: str = "http",
             query: bytes = b"") -> Request:
    raw = [(k.lower().encode("latin-1"), v.encode("latin-1")) for k, v in (headers or {}).items()]
    return Request({"type": "http", "scheme": scheme, "method": "GET", "path": "/",
                    "query_string": query, "headers": raw, "app": app,
                    "server": ("127.0.0.1", 8000)})


def test_before_start_and_after_stop_the_api_answers_503() -> None:
    app = create_app(_settings(), lab_options={"running": False})
    before = TestClient(app, base_url="http://127.0.0.1:8000")  # no lifespan: nothing started
    r = before.get("/api/params")
    assert r.status_code == 503 and r.json() == {"detail": UNAVAILABLE_DETAIL}
    with TestClient(app, base_url="http://127.0.0.1:8000") as c:
        assert c.get("/api/params").status_code == 200
    r = before.get("/api/params")  # stopped
    assert r.status_code == 503 and r.json() == {"detail": UNAVAILABLE_DETAIL}


@pytest.mark.parametrize("token", ["XXXX", "xxxx", "None", "null", "bearer"])
def test_a_request_carrying_nothing_never_controls_whatever_the_token(token: str) -> None:
    app = FastAPI()
    app.state.settings = _settings(token=token)
    bare = _request(app)
    assert presented_tokens(bare) == []
    assert token_ok(bare) is False
    assert access(bare) == {"control": False, "token_required": True}
    assert token_ok(_request(app, {"X-Tetherlab-Token": token})) is True


def test_an_app_without_settings_requires_no_token_and_accepts_no_foreign_origin() -> None:
    app = FastAPI()  # no app.state.settings at all
    req = _request(app, {"host": "127.0.0.1:8000"})
    assert lab_token(req) is None and token_ok(req) is True
    assert origin_ok(req) is True  # no Origin header: a script
    assert origin_ok(_request(app, {"host": "127.0.0.1:8000", "origin": "http://127.0.0.1:8000"}))
    assert not origin_ok(_request(app, {"host": "127.0.0.1:8000", "origin": "http://evil:8000"}))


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
    app = FastAPI()
    app.state.settings = _settings(token="t")
    wss = _request(app, {"host": "lab.example", "origin": "https://lab.example"}, scheme="wss")
    assert origin_ok(wss) is True
    plain = _request(app, {"host": "lab.example", "origin": "http://lab.example"}, scheme="wss")
    assert origin_ok(plain) is False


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
