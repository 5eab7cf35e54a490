"""The real server (uvicorn in a subprocess, ``live_server``) with real websocket clients."""

from __future__ import annotations

import asyncio
import base64
import contextlib
import csv
import io
import itertools
import json
import math
import os
import socket
import time
import urllib.error
import urllib.request
from collections.abc import Callable
from typing import Any
from urllib.parse import urlsplit

import pytest
from websockets.asyncio.client import ClientConnection, connect
from ws_helpers import named_rows

from sim_core.telemetry import schema_dicts

RATE_HZ = 50.0
RATE_TOLERANCE = 0.10
WINDOW_S = 3.0


def _ws_url(base_url: str) -> str:
    return base_url.replace("http://", "ws://", 1) + "/ws"


def _get(base_url: str, path: str) -> dict[str, Any]:
    with urllib.request.urlopen(base_url + path, timeout=10) as resp:
        return json.loads(resp.read())


def _patch(base_url: str, changes: dict[str, Any]) -> tuple[int, dict[str, Any]]:
    req = urllib.request.Request(base_url + "/api/params", data=json.dumps(changes).encode(),
                                 method="PATCH", headers={"Content-Type": "application/json"})
    try:
        with urllib.request.urlopen(req, timeout=10) as resp:
            return resp.status, json.loads(resp.read())
    except urllib.error.HTTPError as err:
        return err.code, json.loads(err.read())


async def _recv_json(ws: ClientConnection, texts: list[str] | None = None,
                     timeout: float = 5.0) -> dict[str, Any]:
    text = await asyncio.wait_for(ws.recv(), timeout)
    assert isinstance(text, str), "messages are JSON text frames"
    if texts is not None:
        texts.append(text)
    return json.loads(text)


async def _until(ws: ClientConnection, pred: Callable[[dict[str, Any]], bool],
                 texts: list[str] | None = None, timeout: float = 5.0) -> dict[str, Any]:
    """The first message satisfying ``pred`` within ``timeout`` seconds."""
    deadline = time.monotonic() + timeout
    while True:
        left = deadline - time.monotonic()
        if left <= 0:
            raise AssertionError("expected message did not arrive")
        msg = await _recv_json(ws, texts, left)
        if pred(msg):
            return msg


async def _count_frames(ws: ClientConnection, seconds: float,
                        texts: list[str] | None = None) -> tuple[int, int]:
    """Frames and ``frames`` messages received during ``seconds`` of wall-clock time."""
    await _until(ws, lambda m: m["type"] == "frames", texts)  # start on a message boundary
    frames = messages = 0
    end = time.monotonic() + seconds
    while (left := end - time.monotonic()) > 0:
        try:
            msg = await _recv_json(ws, texts, left)
        except TimeoutError:
            break
        if msg["type"] == "frames":
            frames += len(msg["rows"])
            messages += 1
    return frames, messages


def _assert_rate(frames: int, seconds: float) -> None:
    expected = RATE_HZ * seconds
    assert abs(frames - expected) <= RATE_TOLERANCE * expected, (
        f"{frames} frames in {seconds:g} s, expected {expected:g} +-{RATE_TOLERANCE:.0%}")


def _refuse_constant(token: str) -> Any:
    raise AssertionError(f"bare {token} token in a message")


def _assert_clean(texts: list[str]) -> None:
    """No message uses JSON's non-standard NaN/Infinity tokens (strict parse of every text).

    The words may appear inside strings (the schema explains the ``fault`` bits); as values they
    must be ``null``.
    """
    assert texts
    for text in texts:
        json.loads(text, parse_constant=_refuse_constant)


# --------------------------------------------------------------------------------------------


def test_hello_message(live_server: str, reset_live: Callable[[], Any]) -> None:
    async def scenario() -> None:
        texts: list[str] = []
        async with connect(_ws_url(live_server)) as ws:
            hello = await _recv_json(ws, texts)
            assert hello["type"] == "hello"
            assert hello["schema"] == schema_dicts(True)
            assert hello["params"] == _get(live_server, "/api/params")
            state = hello["state"]
            for key in ("running", "t_s", "speed", "rtf", "clients", "fault", "preset", "seed"):
                assert key in state
            assert state["running"] is True and state["preset"] == "paper"
            assert [p["name"] for p in hello["presets"]]
        _assert_clean(texts)

    asyncio.run(scenario())


def test_frames_arrive_at_50_per_second(live_server: str, reset_live: Callable[[], Any]) -> None:
    async def scenario() -> None:
        texts: list[str] = []
        async with connect(_ws_url(live_server)) as ws:
            frames, messages = await _count_frames(ws, WINDOW_S, texts)
        _assert_rate(frames, WINDOW_S)
        assert messages <= 25 * WINDOW_S + 2  # at most 25 messages per second
        _assert_clean(texts)

    asyncio.run(scenario())


def test_frames_carry_rows_in_schema_order(live_server: str,
                                          reset_live: Callable[[], Any]) -> None:
    async def scenario() -> None:
        names = [f["name"] for f in schema_dicts(True)]
        async with connect(_ws_url(live_server)) as ws:
            hello = await _recv_json(ws)
            assert [f["name"] for f in hello["schema"]] == names
            times: list[float] = []
            for _ in range(10):
                msg = await _until(ws, lambda m: m["type"] == "frames")
                assert set(msg) == {"type", "epoch", "schema_id", "rows", "sent_wall_s"}
                assert msg["schema_id"] == hello["schema_id"]
                assert isinstance(msg["sent_wall_s"], float)
                assert 1 <= len(msg["rows"]) <= 2  # x1: two frames per message (one at most
                for row in msg["rows"]:            # after a pause/step boundary)
                    assert len(row) == len(names)
                    times.append(row[0])
        steps = [round((b - a) / 0.02) for a, b in itertools.pairwise(times)]
        assert all(s >= 1 for s in steps)  # strictly increasing simulated time

    asyncio.run(scenario())


def _csv_value(text: str) -> float | None:
    """A CSV cell as the websocket sends it: non-finite values are JSON ``null``."""
    value = float(text)
    return value if math.isfinite(value) else None


def test_frames_hold_no_names_and_rows_map_to_the_csv(live_server: str,
                                                      reset_live: Callable[[], Any]) -> None:
    async def scenario() -> tuple[dict[str, Any], list[str]]:
        texts: list[str] = []
        async with connect(_ws_url(live_server)) as ws:
            hello = await _recv_json(ws)
            for _ in range(5):
                await _until(ws, lambda m: m["type"] == "frames", texts)
        return hello, [t for t in texts if json.loads(t)["type"] == "frames"]

    hello, texts = asyncio.run(scenario())
    names = [f["name"] for f in hello["schema"]]
    assert len(texts) == 5
    for text in texts:  # not one field name in the text, not even as a substring of a key
        assert not [n for n in names if f'"{n}"' in text]
    received = [row for t in texts for row in named_rows(json.loads(t), hello)]
    with urllib.request.urlopen(live_server + "/api/telemetry.csv", timeout=10) as resp:
        table = list(csv.reader(io.StringIO(resp.read().decode())))
    assert table[0] == names
    by_t = {float(r[0]): r for r in table[1:]}
    assert names[0] == "t_s" and len(received) >= 5
    for row in received:
        csv_row = by_t[row["t_s"]]  # the history holds every frame the stream sent
        assert row == {n: _csv_value(v) for n, v in zip(names, csv_row, strict=True)}


def test_patch_shows_in_frames_and_params_broadcast(live_server: str,
                                                    reset_live: Callable[[], Any]) -> None:
    async def scenario() -> None:
        names = [f["name"] for f in schema_dicts(True)]
        idx = names.index("tether_density_kg_per_m")
        twin_idx = names.index("twin_tether_density_kg_per_m")
        async with connect(_ws_url(live_server)) as a, connect(_ws_url(live_server)) as b:
            await _recv_json(a)
            await _recv_json(b)
            status, body = await asyncio.to_thread(
                _patch, live_server, {"tether_density_kg_per_m": 0.35})
            assert status == 200 and body["tether_density_kg_per_m"] == 0.35
            msg = await _until(b, lambda m: m["type"] == "params"
                               and m["params"]["tether_density_kg_per_m"] == 0.35)
            assert msg["params"] == body
            frame = await _until(a, lambda m: m["type"] == "frames"
                                 and m["rows"][-1][idx] == 0.35)
            assert frame["rows"][-1][twin_idx] == 0.35
            later = await _until(a, lambda m: m["type"] == "frames")
            assert all(row[idx] == 0.35 for row in later["rows"])

    asyncio.run(scenario())


def test_ws_set_bad_params_keeps_connection(live_server: str,
                                            reset_live: Callable[[], Any]) -> None:
    async def scenario() -> None:
        texts: list[str] = []
        before = _get(live_server, "/api/params")
        async with connect(_ws_url(live_server)) as ws:
            await _recv_json(ws, texts)
            await ws.send(json.dumps({"type": "set", "params": {"noise_deg": 99}, "id": "r1"}))
            err = await _until(ws, lambda m: m["type"] == "error", texts)
            assert err["error"] == "noise_deg: must be between 0 and 10"
            assert err["id"] == "r1"
            await ws.send('{"type": "set", "params": {"wind_speed_mps": Infinity}}')
            err = await _until(ws, lambda m: m["type"] == "error", texts)
            assert err["error"] == "wind_speed_mps: must be finite"
            assert _get(live_server, "/api/params") == before
            await ws.send(json.dumps({"type": "set", "params": {"noise_deg": 2.0}}))
            msg = await _until(ws, lambda m: m["type"] == "params"
                               and m["params"]["noise_deg"] == 2.0, texts)
            assert msg["params"]["wind_speed_mps"] == before["wind_speed_mps"]
        _assert_clean(texts)

    asyncio.run(scenario())


@pytest.mark.parametrize(("raw", "starts"), [
    ("this is not json", "message: not valid JSON"),
    ('{"type": "teleport"}', "type: must be one of set, control, preset"),
    ('{"params": {}}', "type: must be one of"),
    ("[1, 2, 3]", "message: must be a JSON object"),
    ('{"type": "set", "params": [1]}', "params: must be a JSON object"),
    ('{"type": "control", "action": "warp"}', "action: "),
    ('{"type": "control", "action": "reset", "seed": -4}', "seed: "),
    ('{"type": "preset", "name": "moon"}', "name: "),
    ("x" * (70 * 1024), "message: too large"),
])
def test_ws_bad_messages_get_error_and_stay_open(live_server: str,
                                                 reset_live: Callable[[], Any],
                                                 raw: str, starts: str) -> None:
    async def scenario() -> None:
        async with connect(_ws_url(live_server)) as ws:
            await _recv_json(ws)
            await ws.send(raw)
            err = await _until(ws, lambda m: m["type"] == "error")
            assert err["error"].startswith(starts), err
            # still open and obeying: a control message takes effect
            await ws.send(json.dumps({"type": "control", "action": "pause"}))
            state = await _until(ws, lambda m: m["type"] == "state"
                                 and m["state"]["running"] is False)
            assert state["state"]["running"] is False
        assert _get(live_server, "/api/health")["status"] == "ok"

    asyncio.run(scenario())


def test_ws_control_and_preset_broadcast_state(live_server: str,
                                               reset_live: Callable[[], Any]) -> None:
    async def scenario() -> None:
        async with connect(_ws_url(live_server)) as a, connect(_ws_url(live_server)) as b:
            await _recv_json(a)
            await _recv_json(b)
            await a.send(json.dumps({"type": "preset", "name": "nonlinear-climb", "seed": 3}))
            seen: dict[str, dict[str, Any]] = {}

            def both(m: dict[str, Any]) -> bool:
                if m["type"] == "state" and m["state"]["preset"] == "nonlinear-climb":
                    seen["state"] = m["state"]
                if m["type"] == "params" and m["params"]["plant"] == "nonlinear":
                    seen["params"] = m["params"]
                return len(seen) == 2

            await _until(b, both)
            assert seen["state"]["seed"] == 3
            await a.send(json.dumps({"type": "control", "action": "reset", "seed": 11}))
            msg = await _until(b, lambda m: m["type"] == "state" and m["state"]["seed"] == 11)
            assert msg["state"]["t_s"] < 1.0

    asyncio.run(scenario())


def _open_stalled_websocket(base_url: str) -> socket.socket:
    """A websocket handshake on a raw socket that is then never read from."""
    host, port = urlsplit(base_url).hostname, urlsplit(base_url).port
    assert host is not None and port is not None
    sock = socket.socket(socket.AF_INET, socket.SOCK_STREAM)
    sock.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 4096)
    sock.connect((host, port))
    key = base64.b64encode(os.urandom(16)).decode()
    sock.sendall((f"GET /ws HTTP/1.1\r\nHost: {host}:{port}\r\nUpgrade: websocket\r\n"
                  f"Connection: Upgrade\r\nSec-WebSocket-Key: {key}\r\n"
                  "Sec-WebSocket-Version: 13\r\n\r\n").encode())
    return sock


def test_stalled_client_does_not_slow_others(live_server: str,
                                             reset_live: Callable[[], Any]) -> None:
    stalled = _open_stalled_websocket(live_server)
    try:
        async def scenario() -> None:
            texts: list[str] = []
            # give the stalled connection time to fill its buffers
            await asyncio.sleep(0.5)
            async with connect(_ws_url(live_server)) as ws:
                hello = await _recv_json(ws, texts)
                assert hello["state"]["clients"] >= 2  # the stalled one counts
                frames, _ = await _count_frames(ws, WINDOW_S, texts)
            _assert_rate(frames, WINDOW_S)
            _assert_clean(texts)

        asyncio.run(scenario())
        health = _get(live_server, "/api/health")
        assert health["status"] == "ok" and health["running"] is True
    finally:
        with contextlib.suppress(OSError):
            stalled.close()
