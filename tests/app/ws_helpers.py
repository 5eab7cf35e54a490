"""Websocket helpers shared by the live-server tests."""

from __future__ import annotations

import json
import time
from collections.abc import Callable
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
