"""The open lab's Host allowlist and the same-origin rule, in process (no server, no network).

An open lab (loopback, no token) answers only requests addressed to a loopback name at its own
port, or to a listed ``TETHERLAB_ALLOWED_HOSTS`` entry (a bare name at any port, ``name:port`` at
that port): a DNS-rebinding page cannot drive it. A token lab answers any ``Host``. Same origin
means equal scheme, host and port, a missing port being the scheme's default.
"""

from __future__ import annotations

from typing import Any

import pytest
from fastapi.testclient import TestClient

from app.main import create_app
from app.settings import RateLimitedLog, Settings, split_host


def _settings(**kwargs: Any) -> Settings:
    return Settings(**{"host": "127.0.0.1", "token": None, "allowed_origins": [], "viser": False,
                       **kwargs})


OPEN = _settings(allowed_hosts="Lab.Example, box:8443 ,,")


@pytest.mark.parametrize(("host", "port"), [
    ("127.0.0.1:8000", 8000), ("localhost:8000", 8000), ("LOCALHOST:8000", 8000),
    ("[::1]:8000", 8000), ("127.0.0.1:1234", None), ("lab.example", 8000),
    ("lab.example:9999", 8000), ("LAB.example:1", None), ("box:8443", 8000),
])
def test_open_lab_answers_loopback_and_listed_hosts(host: str, port: int | None) -> None:
    assert OPEN.host_allowed(host, port) is True


@pytest.mark.parametrize(("host", "port"), [
    (None, 8000), ("", 8000), ("127.0.0.1:8001", 8000), ("localhost", 8000),
    ("evil.example:8000", 8000), ("box", 8000), ("box:8444", 8000), ("lab.example.evil", 8000),
    ("127.0.0.2:8000", 8000), ("a b:8000", 8000), ("lab.example/x", 8000), ("[::1:8000", 8000),
    ("user@127.0.0.1:8000", 8000),
])
def test_open_lab_refuses_other_hosts(host: str | None, port: int | None) -> None:
    assert OPEN.host_allowed(host, port) is False


def test_default_ports_count_for_the_host_header() -> None:
    assert OPEN.host_allowed("127.0.0.1", 80) is True  # http omits :80
    assert OPEN.host_allowed("127.0.0.1", 443, "https") is True
    assert OPEN.host_allowed("127.0.0.1", 443) is False
    assert OPEN.host_allowed("127.0.0.1", 80, "https") is False


def test_a_token_lab_answers_any_host() -> None:
    lab = _settings(token="t0k")
    for host in (None, "", "evil.example:1", "127.0.0.1:9"):
        assert lab.host_allowed(host, 8000) is True


def test_allowed_hosts_are_normalised() -> None:
    assert OPEN.allowed_hosts == ["lab.example", "box:8443"]
    assert _settings(allowed_hosts=[" A ", "", "b:1"]).allowed_hosts == ["a", "b:1"]


def test_split_host() -> None:
    assert split_host("LocalHost:8000") == ("localhost", 8000)
    assert split_host("[::1]:8000") == ("[::1]", 8000)
    assert split_host("127.0.0.1", 80) == ("127.0.0.1", 80)
    assert split_host("127.0.0.1") == ("127.0.0.1", None)
    for bad in ("", " ", "a b", "x/y", "x?y", "x#y", "u@x", "x\\y", "caf\u00e9", "[::1", "x:99999",
                ":80", "x" * 301):
        assert split_host(bad) is None, bad


def test_the_app_applies_the_host_rule_and_same_origin() -> None:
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


class _Recorder:
    def __init__(self) -> None:
        self.records: list[tuple[int, str]] = []

    def log(self, level: int, fmt: str, *args: object) -> None:
        self.records.append((level, fmt % args))


def test_rate_limited_log_logs_the_first_then_counts() -> None:
    rec = _Recorder()
    log = RateLimitedLog(rec, interval_s=3600.0)  # type: ignore[arg-type]
    for i in range(5):
        log.warn("k", "event %d", i)
    log.warn("other", "another")
    assert rec.records == [(30, "event 0"), (30, "another")]
    assert log.total == {"k": 5, "other": 1}
    zero = RateLimitedLog(rec, interval_s=0.0)  # type: ignore[arg-type]
    rec.records.clear()
    zero.warn("k", "a")
    zero.warn("k", "b", level=20)
    assert rec.records == [(30, "a"), (20, "b")]
