"""Hardening helpers of app/settings.py at their edges: the rate-limited log against a fake
clock (the first of a kind, then one per interval with the count suppressed), the Host parser's
length and character limits, origins with a query, and allowlist entries that cannot be read."""

from __future__ import annotations

import logging
from typing import Any

import pytest

import app.settings as settings_module
from app.settings import RateLimitedLog, Settings, origin_parts, split_host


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


@pytest.fixture
def records(caplog: pytest.LogCaptureFixture) -> pytest.LogCaptureFixture:
    caplog.set_level(logging.DEBUG, logger="tests.ratelimit")
    return caplog


LOGGER = logging.getLogger("tests.ratelimit")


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


def test_host_length_limit_and_the_characters_a_name_may_hold() -> None:
    name_300 = "a" * 297 + ":80"
    assert split_host(name_300) == ("a" * 297, 80)
    assert split_host("a" + name_300) is None
    assert split_host("a~b:80") == ("a~b", 80)
    assert split_host("  Lab.Example:8080 ") == ("lab.example", 8080)
    for bad in ("a\x7fb", "caf\u00e9", "a@b", "a#b", "a?b", "a\\b", "a/b", "a b", ""):
        assert split_host(bad) is None, bad


@pytest.mark.parametrize("origin", ["http://lab:8000?x=1", "http://lab:8000#x",
                                    "http://lab:8000/x", "ftp://lab:8000"])
def test_origins_with_anything_but_scheme_host_and_port_are_refused(origin: str) -> None:
    assert origin_parts(origin) is None
    assert origin_parts("http://lab:8000") == ("http", "lab", 8000)


def _open(**kwargs: Any) -> Settings:
    return Settings(**{"host": "127.0.0.1", "token": None, "allowed_origins": [], "viser": False,
                       **kwargs})


def test_an_unreadable_allowlist_entry_does_not_hide_the_next_one() -> None:
    settings = _open(allowed_hosts="bad/entry, lab.example")
    assert settings.host_allowed("lab.example:8000", 8000) is True
    assert settings.host_allowed("bad:8000", 8000) is False


@pytest.mark.parametrize(("scheme", "port", "allowed"), [
    ("http", 80, True), ("ws", 80, True), ("https", 443, True), ("wss", 443, True),
    ("https", 80, False), ("http", 443, False), ("other", 80, True), ("other", 443, False),
])
def test_a_host_without_port_is_at_the_schemes_default(scheme: str, port: int,
                                                       allowed: bool) -> None:
    """A scheme without a known default port reads a bare host as port 80."""
    assert _open().host_allowed("localhost", port, scheme) is allowed
