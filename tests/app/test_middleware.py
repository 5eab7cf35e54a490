"""The guards in front of the routes (app/main.py), in process: the cookie that a page opened with
the exact ``?token=`` is handed, and the open lab's ``Host`` rule with the same-origin check
behind it (a missing port being the scheme's default)."""

from __future__ import annotations

from collections.abc import Iterator
from typing import Any
from urllib.parse import quote

import pytest
from fastapi.testclient import TestClient

from app.main import create_app
from app.settings import Settings

TOKEN = "Lab-Tok3n-42xy"

#: ``?token=`` values that are not the token: none of them is handed the cookie.
NEAR_MISSES = ("", " ", "   ", TOKEN.lower(), TOKEN.upper(), TOKEN.swapcase(), TOKEN[:-1],
               TOKEN[:1], TOKEN[1:], TOKEN + "x", "x" + TOKEN, TOKEN + TOKEN,
               TOKEN[:3] + "_" + TOKEN[4:], TOKEN[:4] + " " + TOKEN[4:])


def _settings(**kwargs: Any) -> Settings:
    return Settings(**{"host": "127.0.0.1", "token": None, "allowed_origins": [], "viser": False,
                       **kwargs})


@pytest.fixture(scope="module")
def lab() -> Iterator[TestClient]:
    """A paused in-process lab with ``TOKEN`` configured."""
    app = create_app(_settings(token=TOKEN), lab_options={"running": False})
    with TestClient(app) as c:
        yield c


@pytest.fixture
def browser(lab: TestClient) -> Iterator[TestClient]:
    """The lab's client with an empty cookie jar, emptied again afterwards."""
    lab.cookies.clear()
    yield lab
    lab.cookies.clear()


@pytest.mark.parametrize("path", ["/", "/api/access", "/api/health"])
def test_only_the_exact_query_token_hands_out_the_cookie(browser: TestClient, path: str) -> None:
    for miss in NEAR_MISSES:
        r = browser.get(f"{path}?token={quote(miss, safe='')}")
        assert r.status_code == 200
        assert "set-cookie" not in r.headers, (path, miss)
    assert "set-cookie" not in browser.get(path).headers
    assert "set-cookie" not in browser.get(f"{path}?tokenx={TOKEN}").headers
    r = browser.get(f"{path}?token={TOKEN}")
    assert r.status_code == 200
    assert r.headers["set-cookie"].startswith(f"tetherlab_token={TOKEN};")


def test_an_empty_query_token_gives_no_control_at_all(browser: TestClient) -> None:
    """``GET /?token=`` must neither set the control cookie nor let the next request control."""
    r = browser.get("/?token=")
    assert r.status_code == 200 and "set-cookie" not in r.headers
    assert not browser.cookies
    assert browser.get("/api/access").json()["control"] is False
    assert browser.patch("/api/params", json={"noise_deg": 0.7}).status_code == 403
    browser.get(f"/?token={TOKEN}")
    assert browser.cookies.get("tetherlab_token") == TOKEN
    assert browser.get("/api/access").json()["control"] is True


def test_the_open_lab_applies_the_host_rule_and_same_origin() -> None:
    app = create_app(_settings(port=8000), lab_options={"running": False})
    with TestClient(app, base_url="http://127.0.0.1:8000") as c:
        assert c.get("/api/access").status_code == 200
        r = c.get("/api/access", headers={"host": "evil.example:8000"})
        assert r.status_code == 403 and r.json()["detail"][0]["loc"] == ["header", "host"]
        ok = {"Origin": "http://127.0.0.1:8000"}
        assert c.patch("/api/params", json={"speed": 1}, headers=ok).status_code == 200
        for origin in ("http://127.0.0.1:8001", "https://127.0.0.1:8000", "http://127.0.0.1",
                       "http://localhost:8000", "http://127.0.0.1:8000/path", "ftp://127.0.0.1:8000"):
            r = c.patch("/api/params", json={"speed": 1}, headers={"Origin": origin})
            assert r.status_code == 403, origin
    with TestClient(app, base_url="http://127.0.0.1") as c:  # port 80: Host and Origin omit it
        assert c.patch("/api/params", json={"speed": 1},
                       headers={"Origin": "http://127.0.0.1"}).status_code == 200
        assert c.patch("/api/params", json={"speed": 1},
                       headers={"Origin": "http://127.0.0.1:80"}).status_code == 200
        assert c.patch("/api/params", json={"speed": 1},
                       headers={"Origin": "https://127.0.0.1"}).status_code == 403
