"""Websocket helpers shared by the live-server tests."""

from __future__ import annotations

import json
import time
from collections.abc import Callable, Mapping
from typing import Any

from websockets.sync.client import ClientConnection


def ws_until(ws: ClientConnection, pred: Callable[[dict[str, Any]], bool],
             timeout: float = 5.0) -> dict[str, Any]:
    """The first message (parsed JSON) for which ``pred`` holds; AssertionError on timeout."""
    deadline = time.monotonic() + timeout
    while (left := deadline - time.monotonic()) > 0:
        msg = json.loads(ws.recv(timeout=left))
        if pred(msg):
            return msg
    raise AssertionError("expected message did not arrive")


def named_rows(frames: Mapping[str, Any], layout: Mapping[str, Any]) -> list[dict[str, Any]]:
    """The rows of a ``frames`` message as ``name -> value``, named by ``layout`` (the ``hello``
    or ``schema`` message of the same ``schema_id``, as a client maps them)."""
    assert frames["schema_id"] == layout["schema_id"], "rows of another layout"
    names = [f["name"] for f in layout["schema"]]
    return [dict(zip(names, row, strict=True)) for row in frames["rows"]]
