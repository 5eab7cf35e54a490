"""The deployment settings (app/settings.py) on their own: which hosts are loopback, the lab token
setting, the origin and ``Host`` parsers, the open lab's ``Host`` allowlist, and the rate-limited
log.

An open lab (loopback, no token) answers only requests addressed to a loopback name at its own
port, or to a listed ``TETHERLAB_ALLOWED_HOSTS`` entry (a bare name at any port, ``name:port`` at
that port), so that a DNS-rebinding page cannot drive it; every name and port is matched exactly,
never as a prefix, a suffix or a part. A token lab answers any ``Host``.
"""

from __future__ import annotations

import base64
import logging
from typing import Any

import pytest

import app.settings as settings_module
from app.settings import (
    RateLimitedLog,
    Settings,
    is_loopback,
    normalize_origin,
    origin_parts,
    split_host,
    with_token,
)


def _settings(**kwargs: Any) -> Settings:
    return Settings(**{"host": "127.0.0.1", "token": None, "allowed_origins": [], "viser": False,
                       **kwargs})


OPEN = _settings(allowed_hosts="Lab.Example, box:8443 ,,")


# -- loopback or exposed --------------------------------------------------------------------------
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


# -- the lab token ----------------------------------------------------------------------------------
@pytest.mark.parametrize("token", [None, "", "  "])
def test_an_exposed_host_without_a_token_gets_24_random_bytes(token: str | None) -> None:
    settings, generated = with_token(_settings(host="0.0.0.0", token=token))
    assert generated is True
    assert settings.token_required and settings.exposed
    assert settings.token is not None and settings.token.strip() == settings.token
    assert len(settings.token) == 32
    assert len(base64.urlsafe_b64decode(settings.token + "=" * (-len(settings.token) % 4))) == 24
    other, _ = with_token(_settings(host="0.0.0.0", token=token))
    assert other.token != settings.token  # random, not a constant


# -- origins ----------------------------------------------------------------------------------------
def test_allowed_origins_are_normalised_from_a_list_or_a_comma_string() -> None:
    expected = ["https://a.example", "http://b:81"]
    assert _settings(allowed_origins=" https://A.example/ ,, http://b:81 ,").allowed_origins == expected
    assert _settings(allowed_origins=["https://A.example/", " ", "http://B:81"]).allowed_origins == (
        expected)
    assert _settings(allowed_origins=("https://a.example",)).allowed_origins == expected[:1]
    assert _settings(allowed_origins="").allowed_origins == []
    assert normalize_origin("  HTTP://X.Example:9/ ") == "http://x.example:9"
    assert normalize_origin("http://BOX") == "http://box"


@pytest.mark.parametrize("origin", ["http://lab:8000?x=1", "http://lab:8000#x",
                                    "http://lab:8000/x", "ftp://lab:8000"])
def test_origins_with_anything_but_scheme_host_and_port_are_refused(origin: str) -> None:
    assert origin_parts(origin) is None
    assert origin_parts("http://lab:8000") == ("http", "lab", 8000)


# -- the Host header --------------------------------------------------------------------------------
@pytest.mark.parametrize(("value", "default_port", "parsed"), [
    ("LocalHost:8000", None, ("localhost", 8000)),
    ("[::1]:8000", None, ("[::1]", 8000)),
    ("127.0.0.1", 80, ("127.0.0.1", 80)),
    ("127.0.0.1", None, ("127.0.0.1", None)),
    ("a~b:80", None, ("a~b", 80)),
    ("  Lab.Example:8080 ", None, ("lab.example", 8080)),
    ("a" * 297 + ":80", None, ("a" * 297, 80)),  # 300 characters: the longest accepted
])
def test_a_host_header_is_read_as_lower_case_name_and_port(
        value: str, default_port: int | None, parsed: tuple[str, int | None]) -> None:
    assert split_host(value, default_port) == parsed


@pytest.mark.parametrize("bad", [
    "", " ", "a b", "x/y", "x?y", "x#y", "u@x", "a@b", "x\\y", "a\x7fb", "caf\u00e9", "[::1",
    "x:99999", ":80", "x" * 301, "a" * 298 + ":80"])
def test_a_malformed_host_header_is_none(bad: str) -> None:
    assert split_host(bad) is None


# -- the open lab's Host allowlist ------------------------------------------------------------------
@pytest.mark.parametrize(("host", "port"), [
    ("127.0.0.1:8000", 8000), ("localhost:8000", 8000), ("LOCALHOST:8000", 8000),
    ("[::1]:8000", 8000), ("127.0.0.1:1234", None), ("lab.example", 8000),
    ("lab.example:9999", 8000), ("LAB.example:1", None), ("box:8443", 8000),
])
def test_open_lab_answers_loopback_and_listed_hosts(host: str, port: int | None) -> None:
    assert OPEN.host_allowed(host, port) is True


@pytest.mark.parametrize(("host", "port"), [
    (None, 8000), ("", 8000), ("127.0.0.1:8001", 8000), ("127.0.0.1:7999", 8000),
    ("localhost", 8000), ("evil.example:8000", 8000), ("box", 8000), ("box:8444", 8000),
    ("box:8442", 8000), ("lab.example.evil", 8000), ("127.0.0.2:8000", 8000), ("a b:8000", 8000),
    ("lab.example/x", 8000), ("[::1:8000", 8000), ("user@127.0.0.1:8000", 8000),
    # a part of a listed or loopback name is not that name
    ("example", 8000), ("lab", 8000), ("b.example", 8000), ("ab.example:8000", 8000),
    ("lab.exampl", 8000), ("xlab.example", 8000), ("bo:8443", 8000), ("xbox:8443", 8000),
    ("127.0.0.1.evil:8000", 8000), ("127.0.0.10:8000", 8000), ("localhos:8000", 8000),
    ("127.0.0:8000", 8000),
])
def test_open_lab_refuses_other_hosts(host: str | None, port: int | None) -> None:
    assert OPEN.host_allowed(host, port) is False


@pytest.mark.parametrize(("scheme", "port", "allowed"), [
    ("http", 80, True), ("ws", 80, True), ("https", 443, True), ("wss", 443, True),
    ("https", 80, False), ("http", 443, False), ("other", 80, True), ("other", 443, False),
])
def test_a_host_without_port_is_at_the_schemes_default(scheme: str, port: int,
                                                       allowed: bool) -> None:
    """A scheme without a known default port reads a bare host as port 80."""
    assert _settings().host_allowed("localhost", port, scheme) is allowed
    assert _settings().host_allowed("127.0.0.1", port, scheme) is allowed


def test_a_token_lab_answers_any_host() -> None:
    lab = _settings(token="t0k")
    for host in (None, "", "evil.example:1", "127.0.0.1:9"):
        assert lab.host_allowed(host, 8000) is True


def test_allowed_hosts_are_normalised() -> None:
    assert OPEN.allowed_hosts == ["lab.example", "box:8443"]
    assert _settings(allowed_hosts=[" A ", "", "b:1"]).allowed_hosts == ["a", "b:1"]


def test_an_unreadable_allowlist_entry_does_not_hide_the_next_one() -> None:
    settings = _settings(allowed_hosts="bad/entry, lab.example")
    assert settings.host_allowed("lab.example:8000", 8000) is True
    assert settings.host_allowed("bad:8000", 8000) is False


# -- the rate-limited log ---------------------------------------------------------------------------
class _Clock:
    """Stands in for ``time.monotonic``: the test says what time it is."""

    def __init__(self) -> None:
        self.now_s = 1000.0

    def __call__(self) -> float:
        return self.now_s


@pytest.fixture
def clock(monkeypatch: pytest.MonkeyPatch) -> _Clock:
    fake = _Clock()
    monkeypatch.setattr(settings_module.time, "monotonic", fake)
    return fake


LOGGER = logging.getLogger("tests.ratelimit")


@pytest.fixture
def records(caplog: pytest.LogCaptureFixture) -> pytest.LogCaptureFixture:
    caplog.set_level(logging.DEBUG, logger=LOGGER.name)
    return caplog


def _messages(records: pytest.LogCaptureFixture) -> list[str]:
    return [r.getMessage() for r in records.records if r.name == LOGGER.name]


def test_one_record_per_interval_with_the_number_suppressed(
        clock: _Clock, records: pytest.LogCaptureFixture) -> None:
    log = RateLimitedLog(LOGGER, interval_s=2.5)
    log.warn("k", "event %s", 1)
    for i in range(3):
        clock.now_s += 0.5
        log.warn("k", "event %s", i + 2)
    assert _messages(records) == ["event 1"]
    clock.now_s = 1000.0 + 2.5  # exactly one interval after the first record
    log.warn("k", "event %s", 5)
    assert _messages(records) == ["event 1", "event 5 (3 more like this in the last 2.5 s)"]
    clock.now_s += 2.5
    log.warn("k", "event %s", 6)  # nothing suppressed since: no count
    assert _messages(records)[-1] == "event 6"
    assert log.total == {"k": 6}


def test_the_default_interval_is_ten_seconds_and_keys_are_apart(
        clock: _Clock, records: pytest.LogCaptureFixture) -> None:
    log = RateLimitedLog(LOGGER)
    log.warn("a", "a")
    log.warn("b", "b", level=logging.ERROR)
    clock.now_s += 9.999
    log.warn("a", "a")
    clock.now_s = 1010.0
    log.warn("a", "a")
    assert _messages(records) == ["a", "b", "a (1 more like this in the last 10 s)"]
    assert [r.levelno for r in records.records if r.name == LOGGER.name] == [
        logging.WARNING, logging.ERROR, logging.WARNING]
    assert log.total == {"a": 3, "b": 1}


def test_without_an_interval_every_event_is_logged_at_its_level(
        clock: _Clock, records: pytest.LogCaptureFixture) -> None:
    log = RateLimitedLog(LOGGER, interval_s=0.0)
    log.warn("k", "a")
    log.warn("k", "b", level=logging.INFO)
    assert _messages(records) == ["a", "b"]
    assert [r.levelno for r in records.records if r.name == LOGGER.name] == [
        logging.WARNING, logging.INFO]


@pytest.mark.parametrize(("keys", "forgotten"), [(999, False), (1000, True)])
def test_the_memory_of_keys_is_bounded(clock: _Clock, records: pytest.LogCaptureFixture,
                                       keys: int, forgotten: bool) -> None:
    """With more than 1000 keys remembered, the next new key clears the memory: an old key then
    logs again at once; up to 1000 nothing is forgotten."""
    log = RateLimitedLog(LOGGER, interval_s=60.0)
    for i in range(keys + 1):
        log.warn(f"k{i}", "first")
    log.warn("new", "first")
    before = len(_messages(records))
    log.warn("k0", "again")
    assert (len(_messages(records)) == before + 1) is forgotten
