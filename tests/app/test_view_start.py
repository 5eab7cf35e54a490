"""The 3D view starts after the server answers: ``/api/health`` says so (``view``), and a
``/viser/`` request made meanwhile waits for the view instead of failing (503). On the real
server, with the view and without it, and :class:`app.main.ViewStartGate` on its own."""

from __future__ import annotations

import asyncio
import json
import urllib.request
from collections.abc import Callable
from contextlib import AbstractContextManager as ContextManager
from types import SimpleNamespace
from typing import Any

import pytest

from app.main import ViewStartGate


def _get(base: str, path: str) -> tuple[int, bytes]:
    with urllib.request.urlopen(base + path, timeout=60) as resp:
        return resp.status, resp.read()


def test_health_says_the_view_is_starting_and_the_page_waits_for_it(
        serve: Callable[..., ContextManager[str]]) -> None:
    with serve("view_start", {"TETHERLAB_VISER": "1", "TETHERLAB_AUTOSTART": "0"},
               startup_s=120.0) as base:
        first = json.loads(_get(base, "/api/health")[1])
        assert first["status"] == "ok" and first["view"] in ("starting", "ready")
        # Asked at once, the view's page is served (held until the view runs), never 503.
        status, page = _get(base, "/viser/")
        assert status == 200 and b"<html" in page.lower()
        assert json.loads(_get(base, "/api/health")[1])["view"] == "ready"


def test_without_the_view_health_says_off(serve: Callable[..., ContextManager[str]]) -> None:
    with serve("view_off", {"TETHERLAB_VISER": "0", "TETHERLAB_AUTOSTART": "0"},
               startup_s=120.0) as base:
        assert json.loads(_get(base, "/api/health")[1])["view"] == "off"


@pytest.mark.parametrize(("kind", "path", "held"), [
    ("http", "/viser/", True), ("websocket", "/viser/", True), ("http", "/viser", True),
    ("http", "/api/health", False), ("http", "/viserx", False), ("lifespan", "/viser/", False)])
def test_the_gate_holds_only_the_views_requests_until_it_started(
        kind: str, path: str, held: bool) -> None:
    calls: list[str] = []

    async def inner(scope: dict[str, Any], receive: Any, send: Any) -> None:
        calls.append(scope["path"])

    async def scenario() -> tuple[list[str], list[str]]:
        started = asyncio.Event()
        scope = {"type": kind, "path": path,
                 "app": SimpleNamespace(state=SimpleNamespace(view_started=started))}
        task = asyncio.create_task(ViewStartGate(inner)(scope, None, None))
        for _ in range(20):  # let the gate run as far as it goes without the view
            await asyncio.sleep(0)
        before = list(calls)
        started.set()
        await task
        return before, calls

    before, after = asyncio.run(scenario())
    assert before == ([] if held else [path])
    assert after == [path]
