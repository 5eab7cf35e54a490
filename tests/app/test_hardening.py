"""Hardening for a classroom network (issue 10), each finding of the probe as a test, on the real
uvicorn server with real sockets and websocket clients.

1. DNS rebinding: an open lab serves only its own loopback names; Origin compares scheme, host and
   port; pages carry CSP, ``frame-ancestors 'self'``, ``nosniff`` and a Referrer-Policy.
2. Odd input: huge numbers, lone surrogates, control characters, HTML, non-UTF-8 bodies and
   ``/viser/%00`` get a 4xx in the ``"<field>: <reason>"`` form without echoing the input; the token
   is checked before the body is read; the websocket stays open and answers every bad message.
3. Timeouts: stalled uploads and trickled headers are closed; disconnects are not errors; the log
   stays short.
4. Fair limits: viewers have their own cap, the token holder always finds a slot; viser's page
   comes from memory, so 100 page loads cost the viser server one request.
5. Second round (issue 19): a flood of valid ``set`` messages is coalesced and rate-limited while
   an observer's stream goes on; a slow body without the token is closed like one with it; a
   viewer's malformed viser messages leave no traceback; the OpenAPI publishes the seed's maximum
   exactly and a 405 lists every method; every name of ``/api/params`` is described by
   ``/api/spec``.

``live_server`` (open) and ``secured_server`` (token) are the session's servers; ``classroom`` is
started here with a token, small caps (20 viewers, 2 controllers) and a log file to read.
"""

from __future__ import annotations

import asyncio
import base64
import contextlib
import json
import os
import re
import socket
import time
from collections.abc import Callable, Iterator
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass
from pathlib import Path
from typing import Any
from urllib.parse import urlsplit

import httpx
import pytest
from viser_client import SUBPROTOCOL
from websockets.asyncio.client import connect as aconnect
from websockets.exceptions import ConnectionClosed
from websockets.sync.client import connect
from ws_helpers import ws_until

from app.routes.ws import MESSAGE_BURST, RATE_REFUSED, SetCoalescer, TokenBucket
from app.schemas import SEED_MAX
from app.server import free_port, spawn, stop, wait_healthy
from app.settings import Settings

JSON = {"Content-Type": "application/json"}
HUGE = "1" + "0" * 400
CLASSROOM_TOKEN = "classroom-token-0123456789"
VIEWER_CAP = 20
CONTROLLER_CAP = 2


def _port(base_url: str) -> int:
    return int(urlsplit(base_url).port or 80)


def _ws(base_url: str, path: str = "/ws") -> str:
    return base_url.replace("http://", "ws://", 1) + path


def raw_request(base_url: str, raw: bytes, timeout: float = 10.0) -> bytes:
    """Send ``raw`` bytes on a new connection and read the answer until the server closes."""
    with socket.create_connection(("127.0.0.1", _port(base_url)), timeout=timeout) as sock:
        sock.sendall(raw)
        chunks = []
        with contextlib.suppress(TimeoutError, ConnectionResetError):
            while chunk := sock.recv(65536):
                chunks.append(chunk)
    return b"".join(chunks)


def status_of(answer: bytes) -> int:
    return int(answer.split(b" ", 2)[1])


def ws_handshake(base_url: str, host: str, path: str = "/ws", origin: str | None = None,
                 extra: str = "") -> int:
    """The HTTP status of a websocket handshake sent with the given ``Host`` (and ``Origin``)."""
    key = base64.b64encode(os.urandom(16)).decode()
    lines = [f"GET {path} HTTP/1.1", f"Host: {host}", "Upgrade: websocket", "Connection: Upgrade",
             f"Sec-WebSocket-Key: {key}", "Sec-WebSocket-Version: 13"]
    if origin is not None:
        lines.append(f"Origin: {origin}")
    if extra:
        lines.append(extra)
    with socket.create_connection(("127.0.0.1", _port(base_url)), timeout=10) as sock:
        sock.sendall(("\r\n".join(lines) + "\r\n\r\n").encode())
        head = b""
        while b"\r\n" not in head:
            chunk = sock.recv(4096)
            if not chunk:
                break
            head += chunk
    return status_of(head)


def params(base_url: str) -> dict[str, Any]:
    return httpx.get(base_url + "/api/params").json()


@dataclass(frozen=True)
class Classroom:
    base_url: str
    token: str
    log_path: Path

    @property
    def auth(self) -> dict[str, str]:
        return {"Authorization": f"Bearer {self.token}"}

    def log(self) -> str:
        return self.log_path.read_text(errors="replace")


@pytest.fixture(scope="module")
def classroom(tmp_path_factory: pytest.TempPathFactory) -> Iterator[Classroom]:
    """A token-mode server with small per-role caps, its log readable."""
    log_path = tmp_path_factory.mktemp("classroom") / "classroom.log"
    env = {"TETHERLAB_TOKEN": CLASSROOM_TOKEN, "TETHERLAB_ALLOWED_ORIGINS": "",
           "TETHERLAB_VISER": "1", "TETHERLAB_MAX_VIEWERS": str(VIEWER_CAP),
           "TETHERLAB_MAX_CONTROLLERS": str(CONTROLLER_CAP)}
    with log_path.open("wb") as log_file:
        port = free_port()
        proc = spawn(port, log_file=log_file, env=env)
        base_url = f"http://127.0.0.1:{port}"
        try:
            wait_healthy(base_url, proc)
            yield Classroom(base_url, CLASSROOM_TOKEN, log_path)
        finally:
            stop(proc)


@pytest.fixture
def lab(live_server: str, reset_live: Callable[[], Any]) -> Iterator[str]:
    """The open lab, reset before and after."""
    yield live_server
    reset_live()


# -- 1. DNS rebinding ----------------------------------------------------------------------------
def test_rebinding_host_cannot_control_the_open_lab(lab: str) -> None:
    port = _port(lab)
    evil = {"Host": f"evil.example:{port}", "Origin": f"http://evil.example:{port}"}
    before = params(lab)
    r = httpx.patch(lab + "/api/params", json={"speed": 2}, headers=evil)
    assert r.status_code == 403
    assert r.json()["detail"][0]["msg"] == "host: not allowed"
    assert params(lab) == before
    for path in ("/", "/api/params", "/api/state", "/viser/", "/static/main.js", "/docs"):
        assert httpx.get(lab + path, headers={"Host": f"evil.example:{port}"}).status_code == 403
    assert ws_handshake(lab, f"evil.example:{port}", origin=f"http://evil.example:{port}") == 403
    assert ws_handshake(lab, f"evil.example:{port}", path="/viser") == 403


@pytest.mark.parametrize("name", ["127.0.0.1", "localhost", "LocalHost", "[::1]"])
def test_loopback_names_at_the_bound_port_are_served(lab: str, name: str) -> None:
    port = _port(lab)
    assert httpx.get(lab + "/api/params", headers={"Host": f"{name}:{port}"}).status_code == 200
    assert ws_handshake(lab, f"{name}:{port}") == 101


@pytest.mark.parametrize("host", ["127.0.0.1:{other}", "127.0.0.1", "localhost.evil.example:{p}",
                                  "", "127.0.0.1:{p}@evil", "evil.example"])
def test_other_hosts_and_ports_are_refused(lab: str, host: str) -> None:
    port = _port(lab)
    value = host.format(p=port, other=port + 1)
    answer = raw_request(lab, f"GET /api/params HTTP/1.1\r\nHost: {value}\r\n"
                              "Connection: close\r\n\r\n".encode())
    assert status_of(answer) in (400, 403), answer[:200]


def test_allowed_hosts_setting() -> None:
    s = Settings(allowed_hosts="lab.local:8000, Teacher-PC", token=None)
    assert s.host_allowed("lab.local:8000", 8000)
    assert not s.host_allowed("lab.local:8001", 8000)
    assert s.host_allowed("teacher-pc:8000", 8000) and s.host_allowed("TEACHER-PC", 8000)
    assert not s.host_allowed("evil.example:8000", 8000)
    assert Settings(token="t").host_allowed("evil.example:1", 8000)  # token mode: as before


def test_token_mode_serves_any_host_and_still_guards_control(secured_server: Any) -> None:
    base = secured_server.base_url
    port = _port(base)
    host = {"Host": f"lab-pc.example:{port}"}
    assert httpx.get(base + "/api/params", headers=host).status_code == 200
    r = httpx.patch(base + "/api/params", json={"speed": 2}, headers=host)
    assert r.status_code == 403 and r.json()["detail"][0]["msg"].startswith("token:")


@pytest.mark.parametrize("origin", ["https://127.0.0.1:{p}", "http://127.0.0.1:{q}",
                                    "http://localhost:{p}", "http://127.0.0.1", "null"])
def test_origin_compares_scheme_host_and_port(lab: str, origin: str) -> None:
    port = _port(lab)
    value = origin.format(p=port, q=port + 1)
    before = params(lab)
    r = httpx.patch(lab + "/api/params", json={"speed": 2}, headers={"Origin": value})
    assert r.status_code == 403 and r.json()["detail"][0]["msg"] == "origin: not allowed"
    assert params(lab) == before
    assert ws_handshake(lab, f"127.0.0.1:{port}", origin=value) == 403


def test_same_origin_still_controls(lab: str) -> None:
    port = _port(lab)
    r = httpx.patch(lab + "/api/params", json={"speed": 2},
                    headers={"Origin": f"http://127.0.0.1:{port}"})
    assert r.status_code == 200 and r.json()["speed"] == 2
    assert ws_handshake(lab, f"localhost:{port}", origin=f"http://localhost:{port}") == 101


@pytest.mark.parametrize("path", ["/", "/viser/", "/docs", "/api/params"])
def test_pages_carry_csp_and_security_headers(live_server: str, path: str) -> None:
    r = httpx.get(live_server + path)
    assert r.status_code == 200
    csp = r.headers["content-security-policy"]
    assert "frame-ancestors 'self'" in csp and "default-src 'self'" in csp
    assert "*" not in csp and "http:" not in csp and "https:" not in csp
    assert r.headers["x-content-type-options"] == "nosniff"
    assert r.headers["referrer-policy"] == "same-origin"
    assert r.headers["x-frame-options"] == "SAMEORIGIN"


def test_viser_page_is_served_from_memory(live_server: str, reset_live: Callable[[], Any]
                                         ) -> None:
    """100 page loads (4 at a time) during the run: every one is answered from memory (the
    viser server is asked at most once), the loop keeps running, and a repeated load with its
    ETag is a 304. (The loop's rate under such loads: ``scripts/load_bench.py --viser-pages``.)"""
    first = httpx.get(live_server + "/viser/")
    assert first.status_code == 200 and len(first.content) > 100_000
    assert first.headers["x-cache"] in ("hit", "miss")
    etag = first.headers["etag"]
    assert httpx.get(live_server + "/viser/", headers={"If-None-Match": etag}).status_code == 304
    before = httpx.get(live_server + "/api/state").json()

    request = (f"GET /viser/ HTTP/1.1\r\nHost: 127.0.0.1:{_port(live_server)}\r\n"
               "Accept-Encoding: gzip\r\nConnection: close\r\n\r\n").encode()

    def load(_: int) -> bytes:  # a light client: the machine's two cores are shared
        return raw_request(live_server, request)

    with ThreadPoolExecutor(4) as pool:
        answers = list(pool.map(load, range(100)))
    after = httpx.get(live_server + "/api/state").json()
    assert [status_of(a) for a in answers] == [200] * 100
    heads = [a.split(b"\r\n\r\n", 1)[0].lower() + b"\r\n" for a in answers]
    assert all(b"\r\nx-cache: hit\r\n" in head for head in heads)  # the gzip page, as httpx asked
    assert len({a.split(b"\r\n\r\n", 1)[1] for a in answers}) == 1
    assert after["running"] and after["epoch"] == before["epoch"]
    assert after["t_s"] > before["t_s"]


# -- 2. odd input --------------------------------------------------------------------------------
def _patch_raw(base_url: str, raw: bytes, headers: dict[str, str] | None = None) -> httpx.Response:
    return httpx.patch(base_url + "/api/params", content=raw, headers={**JSON, **(headers or {})})


def _assert_refusal(r: httpx.Response, status: int, field: str | None = None) -> str:
    assert r.status_code == status, r.text[:300]
    detail = r.json()["detail"]
    assert isinstance(detail, list) and detail
    msg = detail[0]["msg"]
    assert re.match(r"^[A-Za-z_][A-Za-z0-9_.]*: \S", msg), msg
    if field is not None:
        assert msg.startswith(f"{field}: "), msg
    return msg


def test_overflowing_speed_names_its_field(lab: str) -> None:
    before = params(lab)
    r = _patch_raw(lab, b'{"speed": ' + HUGE.encode() + b"}")
    _assert_refusal(r, 422, "speed")
    assert HUGE[:20] not in r.text
    assert params(lab) == before


@pytest.mark.parametrize("field", ["noise_deg", "tether_density_kg_per_m", "forgetting",
                                   "wind_dir_deg"])
@pytest.mark.parametrize("number", [HUGE, "-" + HUGE, "1" + "0" * 5000])
def test_overflowing_numbers_name_their_field(lab: str, field: str, number: str) -> None:
    r = _patch_raw(lab, f'{{"{field}": {number}}}'.encode())
    msg = _assert_refusal(r, 422, field)
    assert "OverflowError" not in msg and "cannot be applied" not in msg


@pytest.mark.parametrize("raw", [b'{"\\ud800": 1}', b'{"\\udfff\\u0000": 1}',
                                 b'{"noise_deg\\u0000": 1}', b'{"<script>x</script>": 1}',
                                 b'{"speed": 1, "\\ud83d": 2}'])
def test_unknown_names_are_refused_without_echo(lab: str, raw: bytes) -> None:
    before = params(lab)
    r = _patch_raw(lab, raw)
    msg = _assert_refusal(r, 422, "params")
    assert msg == "params: unknown parameter name"
    assert "script" not in r.text and "\\u0000" not in r.text and "\\ud" not in r.text
    assert params(lab) == before


@pytest.mark.parametrize(("body", "field"), [
    ({"adaptive": "<b>x</b>"}, "adaptive"), ({"plant": "<img src=x onerror=alert(1)>"}, "plant"),
    ({"turbulence": "light\u0000\u001b[31m"}, "turbulence"), ({"noise_deg": "<b>x</b>"}, "noise_deg"),
])
def test_bad_values_are_not_echoed(lab: str, body: dict[str, Any], field: str) -> None:
    r = httpx.patch(lab + "/api/params", json=body)
    _assert_refusal(r, 422, field)
    assert "<b>" not in r.text and "<img" not in r.text and "\\u001b" not in r.text


@pytest.mark.parametrize("path", ["/api/control", "/api/preset", "/api/params"])
@pytest.mark.parametrize("raw", [b"\xff\xfe\xfa", b'{"action": "\xff"}', b"\x00"])
def test_non_utf8_bodies_get_the_documented_422(lab: str, path: str, raw: bytes) -> None:
    method = "PATCH" if path.endswith("params") else "POST"
    r = httpx.request(method, lab + path, content=raw, headers=JSON)
    msg = _assert_refusal(r, 422, "body")
    assert msg.startswith("body: not valid JSON")


def test_the_token_is_checked_before_the_body_is_read(secured_server: Any) -> None:
    base = secured_server.base_url
    for path, method in (("/api/params", "PATCH"), ("/api/control", "POST"),
                         ("/api/preset", "POST")):
        for raw, headers in ((b"\xff\xfe", JSON), (b"{not json", JSON), (b"x=1", {}),
                             (b"[]", JSON)):
            r = httpx.request(method, base + path, content=raw, headers=headers)
            assert r.status_code == 403, (path, raw, r.text)
            assert r.json()["detail"][0]["msg"] == "token: control needs the lab token"


@pytest.mark.parametrize("path", ["/viser/%00", "/viser/%7f", "/viser/%7F", "/viser/a%0d%0ab",
                                  "/viser/%ff", "/viser/..%5c..%5cetc", "/viser/%e2%80%ae"])
def test_odd_viser_paths_are_404_not_500(live_server: str, path: str) -> None:
    answer = raw_request(live_server, f"GET {path} HTTP/1.1\r\nHost: 127.0.0.1:"
                                      f"{_port(live_server)}\r\nConnection: close\r\n\r\n".encode())
    assert status_of(answer) == 404, answer[:200]


WS_BAD = [
    json.dumps({"type": "set", "params": {"speed": int(HUGE)}}),
    '{"type":"set","params":{"\\ud800":1}}',
    '{"type":"x","id":"\\ud800"}',
    json.dumps({"type": "set", "params": {"noise_deg": int(HUGE)}, "id": 10**30}),
    '{"type":"control","action":"reset","seed":' + HUGE + "}",
    '{"type":"preset","name":"\\ud800\\u0000"}',
    '{"type":"set","params":{"adaptive":"<b>x</b>"}}',
    '{"type":"set","params":{"speed":1e999}}',
    '{"type":["set"]}', "[]", '"\\ud800"', "{" * 10_000,
]


def test_ws_answers_every_bad_message_and_stays_open(lab: str) -> None:
    before = params(lab)
    with connect(_ws(lab), open_timeout=5, max_size=None) as ws:
        ws_until(ws, lambda m: m["type"] == "hello")
        for i, text in enumerate(WS_BAD):
            ws.send(text)
            err = ws_until(ws, lambda m: m["type"] == "error")
            assert re.match(r"^[A-Za-z_][A-Za-z0-9_.]*: \S", err["error"]), (i, err)
            assert "<b>" not in err["error"] and "\ufffd" not in json.dumps(err), err
            assert "id" not in err  # neither a lone surrogate nor a 10**30 is echoed
        ws.send(json.dumps({"type": "set", "params": {"noise_deg": 0.7}, "id": "ok"}))
        ws_until(ws, lambda m: m["type"] == "params" and m["params"]["noise_deg"] == 0.7)
        ws.send(b"\xff\xfe binary garbage")
        assert ws_until(ws, lambda m: m["type"] == "error")["error"].startswith("message:")
    after = params(lab)
    assert after == {**before, "noise_deg": 0.7}


def test_ws_overflow_names_the_field(lab: str) -> None:
    with connect(_ws(lab), open_timeout=5) as ws:
        ws_until(ws, lambda m: m["type"] == "hello")
        ws.send(json.dumps({"type": "set", "params": {"speed": int(HUGE)}, "id": "s"}))
        err = ws_until(ws, lambda m: m["type"] == "error")
        assert err["error"].startswith("speed: ") and err["id"] == "s", err
        ws.send(json.dumps({"type": "set", "params": {"noise_deg": int(HUGE)}}))
        assert ws_until(ws, lambda m: m["type"] == "error")["error"].startswith("noise_deg: ")


def test_a_flood_of_bad_messages_is_answered_in_full(lab: str) -> None:
    """1000 bad messages in a burst: every refusal is accounted for (coalesced, never lost)."""
    async def scenario() -> tuple[int, int]:
        async with aconnect(_ws(lab), open_timeout=5, max_queue=None) as ws:
            while json.loads(await ws.recv())["type"] != "hello":
                pass
            for i in range(1000):
                await ws.send(json.dumps({"type": "set", "params": {"warp": i}}))
            refused = replies = 0
            deadline = time.monotonic() + 20
            while refused < 1000 and time.monotonic() < deadline:
                msg = json.loads(await asyncio.wait_for(ws.recv(), 10))
                if msg["type"] != "error":
                    continue
                replies += 1
                m = re.match(r"^(\d+) messages refused: (.*)$", msg["error"])
                refused += int(m.group(1)) if m else 1
                # Beyond the burst the rate limit refuses them unread.
                assert (m.group(2) if m else msg["error"]) in ("params: unknown parameter name",
                                                               RATE_REFUSED)
            return refused, replies

    refused, replies = asyncio.run(scenario())
    assert refused == 1000
    assert replies <= 1000


# -- 3. timeouts and quiet logs ------------------------------------------------------------------
def _open_stalled_upload(base_url: str, token: str = "") -> socket.socket:
    """A PATCH that announces ``Content-Length: 100`` and sends one byte of it."""
    sock = socket.create_connection(("127.0.0.1", _port(base_url)), timeout=15)
    auth = f"Authorization: Bearer {token}\r\n" if token else ""
    sock.sendall(f"PATCH /api/params HTTP/1.1\r\nHost: 127.0.0.1:{_port(base_url)}\r\n{auth}"
                 "Content-Type: application/json\r\nContent-Length: 100\r\n\r\n{".encode())
    return sock


def _open_trickled_headers(base_url: str) -> socket.socket:
    sock = socket.create_connection(("127.0.0.1", _port(base_url)), timeout=15)
    sock.sendall(b"GET /api/params HTTP/1.1\r\nHost: 127.0.0.1\r\nX-Slow: a")
    return sock


def _closed_within(sock: socket.socket, seconds: float) -> tuple[bool, bytes]:
    """(closed by the server within ``seconds``, what it sent first)."""
    sock.settimeout(seconds)
    got = b""
    try:
        while chunk := sock.recv(4096):
            got += chunk
        return True, got
    except TimeoutError:
        return False, got
    except ConnectionResetError:
        return True, got
    finally:
        sock.close()


def test_stalled_uploads_and_trickled_headers_are_closed(classroom: Classroom) -> None:
    """An upload of ``Content-Length: 100`` with one byte sent, and headers that never end, are
    closed within 10 s (408), many at once; neither leaves a traceback in the log."""
    base = classroom.base_url
    socks = [_open_stalled_upload(base, classroom.token) for _ in range(40)]
    socks += [_open_trickled_headers(base) for _ in range(40)]
    with ThreadPoolExecutor(16) as pool:
        results = list(pool.map(lambda s: _closed_within(s, 10.0), socks))
    assert all(closed for closed, _ in results)
    uploads = [got for _, got in results[:40]]
    assert all(got.startswith(b"HTTP/1.1 408") for got in uploads), uploads[0][:200]
    assert httpx.get(base + "/api/health").json()["status"] == "ok"
    log = classroom.log()
    assert "Traceback" not in log and "unhandled error" not in log
    # Rate-limited: one warning for 40 trickled headers, not 40.
    assert log.count("request headers did not arrive") <= 2


def test_stalled_upload_to_the_open_lab_is_closed(lab: str) -> None:
    closed, got = _closed_within(_open_stalled_upload(lab), 10.0)
    assert closed and got.startswith(b"HTTP/1.1 408"), got[:200]
    assert b"body: not received within" in got


def test_client_disconnects_are_not_errors(classroom: Classroom) -> None:
    base = classroom.base_url
    for _ in range(50):
        _open_stalled_upload(base).close()  # headers, one byte of the body, then gone
    for _ in range(20):  # a controller that goes away mid-body
        sock = socket.create_connection(("127.0.0.1", _port(base)), timeout=5)
        sock.sendall(f"PATCH /api/params HTTP/1.1\r\nHost: x\r\nAuthorization: Bearer "
                     f"{classroom.token}\r\nContent-Type: application/json\r\n"
                     "Content-Length: 100\r\n\r\n{\"spe".encode())
        time.sleep(0.01)
        sock.close()
    time.sleep(0.5)
    assert httpx.get(base + "/api/health").json()["status"] == "ok"
    log = classroom.log()
    assert "ClientDisconnect" not in log and "Traceback" not in log
    assert "unhandled error" not in log and "Exception in ASGI" not in log


# -- 4. fair limits ------------------------------------------------------------------------------
def test_viewers_have_their_own_cap_and_the_controller_a_free_slot(classroom: Classroom) -> None:
    base = classroom.base_url

    async def scenario() -> None:
        async with contextlib.AsyncExitStack() as stack:
            for _ in range(VIEWER_CAP):
                ws = await stack.enter_async_context(aconnect(_ws(base), open_timeout=5))
                assert json.loads(await ws.recv())["type"] == "hello"
            extra = await aconnect(_ws(base), open_timeout=5)
            with pytest.raises(ConnectionClosed) as closed:
                await asyncio.wait_for(extra.recv(), 5)
            assert closed.value.rcvd is not None and closed.value.rcvd.code == 1013
            # The token holder still gets in, and controls.
            teacher = await stack.enter_async_context(
                aconnect(_ws(base), open_timeout=5, additional_headers=classroom.auth))
            hello = json.loads(await teacher.recv())
            assert hello["type"] == "hello" and hello["access"]["control"] is True
            await teacher.send(json.dumps({"type": "set", "params": {"noise_deg": 0.9}}))
            for _ in range(200):
                msg = json.loads(await asyncio.wait_for(teacher.recv(), 5))
                if msg["type"] == "params" and msg["params"]["noise_deg"] == 0.9:
                    break
                assert msg["type"] != "error", msg
            else:
                raise AssertionError("the controller's change was not applied")

    asyncio.run(scenario())
    httpx.patch(base + "/api/params", json={"noise_deg": 0.5}, headers=classroom.auth)


def test_viser_viewers_have_their_own_cap(classroom: Classroom) -> None:
    base = classroom.base_url
    proto = [SUBPROTOCOL]

    async def scenario() -> None:
        async with contextlib.AsyncExitStack() as stack:
            for _ in range(VIEWER_CAP):
                await stack.enter_async_context(
                    aconnect(_ws(base, "/viser"), subprotocols=proto, open_timeout=10,
                             max_size=None))
            extra = await aconnect(_ws(base, "/viser"), subprotocols=proto, open_timeout=10)
            with pytest.raises(ConnectionClosed) as closed:
                while True:
                    await asyncio.wait_for(extra.recv(), 10)
            assert closed.value.rcvd is not None and closed.value.rcvd.code == 1013
            teacher = await stack.enter_async_context(
                aconnect(_ws(base, "/viser"), subprotocols=proto, open_timeout=10,
                         additional_headers=classroom.auth, max_size=None))
            assert isinstance(await asyncio.wait_for(teacher.recv(), 10), bytes)

    asyncio.run(scenario())


# -- 5. second round -----------------------------------------------------------------------------
FLOOD = 10_000


def test_a_flood_of_sets_is_coalesced_and_limited_while_the_stream_goes_on(
        classroom: Classroom) -> None:
    """A controller sends 10,000 valid ``set`` messages (physics_substeps at its maximum) as fast
    as it can; an observer keeps receiving frames meanwhile, the excess is refused with the rate
    limit's message (every refusal accounted for), the socket stays open, and the last accepted
    value of each name is the one applied."""
    base = classroom.base_url
    top = next(p for p in httpx.get(base + "/api/spec").json()
               if p["name"] == "physics_substeps")["max"]
    # A fresh lab waits paused at t = 0: run it, so there is a stream to keep.
    assert httpx.post(base + "/api/control", json={"action": "start"},
                      headers=classroom.auth).status_code == 200

    async def scenario() -> tuple[int, int, int, dict[str, Any]]:
        async with aconnect(_ws(base), open_timeout=5, max_queue=None) as observer, \
                aconnect(_ws(base), open_timeout=5, max_queue=None,
                         additional_headers=classroom.auth) as controller:
            for ws in (observer, controller):
                while json.loads(await ws.recv())["type"] != "hello":
                    pass
            rows_during = 0
            flooding = True

            async def observe() -> None:
                nonlocal rows_during
                while True:
                    msg = json.loads(await observer.recv())
                    if msg["type"] == "frames" and flooding:
                        rows_during += len(msg["rows"])

            watcher = asyncio.create_task(observe())
            for i in range(FLOOD):
                await controller.send(json.dumps({"type": "set", "params": {
                    "physics_substeps": top, "noise_deg": round(0.1 + (i % 50) * 0.01, 2)}}))
                if i % 500 == 0:
                    await asyncio.sleep(0)  # let the observer read
            await asyncio.sleep(2.5)  # the bucket refills: a polite client's next change
            await controller.send(json.dumps({"type": "set", "id": "last",
                                              "params": {"noise_deg": 0.77}}))
            refused = 0
            final: dict[str, Any] = {}
            deadline = time.monotonic() + 60
            while time.monotonic() < deadline:
                msg = json.loads(await asyncio.wait_for(controller.recv(), 30))
                if msg["type"] == "error":
                    m = re.match(r"^(\d+) messages refused: (.*)$", msg["error"])
                    refused += int(m.group(1)) if m else 1
                    assert (m.group(2) if m else msg["error"]) == RATE_REFUSED, msg
                elif msg["type"] == "params" and msg["params"]["noise_deg"] == 0.77:
                    final = msg["params"]
                    break
            flooding = False
            # The refusal summary may still be on its way: the socket is open, ask once more.
            await controller.send(json.dumps({"type": "set", "params": {"noise_deg": 0.5}}))
            while True:
                msg = json.loads(await asyncio.wait_for(controller.recv(), 30))
                if msg["type"] == "error":
                    m = re.match(r"^(\d+) messages refused: (.*)$", msg["error"])
                    refused += int(m.group(1)) if m else 1
                elif msg["type"] == "params" and msg["params"]["noise_deg"] == 0.5:
                    break
            watcher.cancel()
            return rows_during, refused, FLOOD + 2 - refused, final

    rows_during, refused, accepted, final = asyncio.run(scenario())
    assert final, "the controller's last change never arrived"
    assert final["physics_substeps"] == top and final["noise_deg"] == 0.77
    assert MESSAGE_BURST <= accepted < FLOOD // 2 and refused > FLOOD // 2
    assert rows_during > 0  # the observer's stream went on during the flood
    assert httpx.get(base + "/api/state").json()["running"]
    log = classroom.log()
    assert "Traceback" not in log
    httpx.patch(base + "/api/params", json={"physics_substeps": 2, "noise_deg": 0.5},
                headers=classroom.auth)


def test_sets_of_one_tick_are_applied_once_latest_value_winning() -> None:
    """The coalescer: changes within one interval become one application, the latest value per
    name winning; a control message flushes what is pending first."""
    applied: list[dict[str, Any]] = []

    class FakeLab:
        def update_params(self, changes: dict[str, Any]) -> None:
            applied.append(dict(changes))

    async def scenario() -> None:
        sets = SetCoalescer(FakeLab(), lambda reply: None, interval_s=0.05)  # type: ignore[arg-type]
        sets.add({"noise_deg": 0.1}, None)  # the first applies at once
        for i in range(100):
            sets.add({"noise_deg": 0.2 + i / 1000, "forgetting": 0.99}, i)
        sets.add({"noise_deg": 0.9}, "last")
        assert applied == [{"noise_deg": 0.1}]
        await asyncio.sleep(0.15)
        assert applied == [{"noise_deg": 0.1}, {"noise_deg": 0.9, "forgetting": 0.99}]
        sets.add({"noise_deg": 0.3}, None)
        sets.flush()  # what a control message does before its action
        assert applied[-1] == {"noise_deg": 0.3} and len(applied) == 3
        sets.add({"noise_deg": 0.4}, None)
        sets.close()  # a change sent just before the client went away still counts
        assert applied[-1] == {"noise_deg": 0.4} and len(applied) == 4
        await asyncio.sleep(0.1)
        assert len(applied) == 4

    asyncio.run(scenario())


def test_token_bucket_refuses_beyond_the_rate() -> None:
    now = [0.0]
    bucket = TokenBucket(100.0, 200, clock=lambda: now[0])
    assert sum(bucket.take() for _ in range(1000)) == 200  # the burst
    now[0] += 1.0
    assert sum(bucket.take() for _ in range(1000)) == 100  # then the rate


def test_a_slow_body_without_the_token_is_closed(classroom: Classroom) -> None:
    """The 403 comes at once, and the connection is closed with it (not held open while the
    client trickles the announced body), many at once."""
    socks = [_open_stalled_upload(classroom.base_url) for _ in range(10)]
    with ThreadPoolExecutor(10) as pool:
        results = list(pool.map(lambda s: _closed_within(s, 10.0), socks))
    assert all(closed for closed, _ in results)
    assert all(got.startswith(b"HTTP/1.1 403") for _, got in results), results[0][1][:200]
    assert all(b"connection: close" in got.lower() for _, got in results)


def _viser_bytes(message: dict[str, Any]) -> bytes:
    from viser_client import encode_message

    return encode_message(message)


CAMERA = {"type": "ViewerCameraMessage", "wxyz": [1.0, 0.0, 0.0, 0.0],
          "position": [3.0, 3.0, 3.0], "fov": 1.0, "near": 0.01, "far": 1000.0,
          "image_height": 480, "image_width": 640, "look_at": [0.0, 0.0, 0.0],
          "up_direction": [0.0, 0.0, 1.0]}


def test_malformed_viser_messages_leave_no_traceback(classroom: Classroom) -> None:
    """A viewer's camera with ``wxyz: "x"`` (20 times), and GUI updates with an unknown
    property or field, are dropped by the proxy: no traceback, no "Task exception was never
    retrieved", at most one (rate-limited) warning; the viewer stays connected."""
    base = classroom.base_url
    bad = [{**CAMERA, "wxyz": "x"}] * 20 + [
        {**CAMERA, "fov": "wide"}, {**CAMERA, "extra": 1}, {"type": "ViewerCameraMessage"},
        {"type": "GuiUpdateMessage", "uuid": "x", "updates": {"value": 1}, "bogus": True},
        {"type": "GuiUpdateMessage", "uuid": "x", "updates": {"no_such_prop": 1}},
        {"type": "GuiUpdateMessage", "updates": {"value": 1}},
        {"type": "NoSuchMessage"}]

    async def scenario(headers: dict[str, str]) -> None:
        async with aconnect(_ws(base, "/viser"), subprotocols=[SUBPROTOCOL], open_timeout=10,
                            max_size=None, additional_headers=headers) as ws:
            await ws.send(_viser_bytes(CAMERA))
            for message in bad:
                await ws.send(_viser_bytes(message))
            await ws.send(_viser_bytes(CAMERA))
            deadline = time.monotonic() + 2.0
            while (left := deadline - time.monotonic()) > 0:  # still served meanwhile
                with contextlib.suppress(TimeoutError):
                    await asyncio.wait_for(ws.recv(), left)

    asyncio.run(scenario({}))  # a viewer
    asyncio.run(scenario(classroom.auth))  # and the token holder
    time.sleep(0.5)
    log = classroom.log()
    assert "Traceback" not in log and "never retrieved" not in log
    assert log.count("viser proxy: dropped a client message") <= 2  # one per 10 s at most


def test_openapi_publishes_the_seed_maximum_exactly(live_server: str) -> None:
    text = httpx.get(live_server + "/openapi.json").text
    assert f'"maximum":{SEED_MAX}' in text.replace(" ", "")
    assert "9.223372036854776e+18" not in text
    doc = json.loads(text)
    seed = doc["paths"]["/api/control"]["post"]["requestBody"]["content"]["application/json"][
        "schema"]["properties"]["seed"]["anyOf"][0]
    assert seed["maximum"] == SEED_MAX and isinstance(seed["maximum"], int)


def test_a_seed_at_the_published_maximum_is_accepted(lab: str) -> None:
    r = httpx.post(lab + "/api/control", json={"action": "reset", "seed": SEED_MAX})
    assert r.status_code == 200, r.text
    r = httpx.post(lab + "/api/control", json={"action": "reset", "seed": SEED_MAX + 1})
    assert r.status_code == 422 and r.json()["detail"][0]["msg"].startswith("seed: ")


@pytest.mark.parametrize(("method", "path", "served"), [
    ("DELETE", "/api/params", {"GET", "PATCH"}), ("PUT", "/api/params", {"GET", "PATCH"}),
    ("PATCH", "/api/sweeps", {"GET", "POST"}), ("DELETE", "/api/health", {"GET"})])
def test_a_405_lists_every_method(live_server: str, method: str, path: str,
                                  served: set[str]) -> None:
    r = httpx.request(method, live_server + path)
    assert r.status_code == 405
    allow = {m.strip() for m in r.headers["allow"].split(",")}
    assert served <= allow and method not in allow
    for other in served:
        assert httpx.request(other, live_server + path).status_code != 405


def test_every_params_name_is_described_by_the_spec(live_server: str) -> None:
    params_ = httpx.get(live_server + "/api/params").json()
    spec = {p["name"]: p for p in httpx.get(live_server + "/api/spec").json()}
    assert set(params_) <= set(spec), set(params_) - set(spec)
    assert spec["speed"]["min"] <= params_["speed"] <= spec["speed"]["max"]
    assert spec["speed"]["ui"] is False and spec["speed"]["flight"] is False
    alias = spec["wind_dir_deg"]
    assert alias["alias_of"] == "wind_dir_rad" and alias["unit"] == "deg" and alias["ui"] is False
    assert (alias["min"], alias["max"]) == (-180, 180)


def test_importing_the_app_leaves_sweeps_reports_and_the_3d_view_for_later() -> None:
    """A fast start: ``import app.main`` (and the CLI) loads neither Dask, Arrow, viser nor
    httpx; each comes when its feature is first used."""
    import subprocess
    import sys

    code = ("import sys, app.main, app.cli, app.server; print(','.join(sorted(m for m in "
            "('distributed', 'dask', 'pyarrow', 'viser', 'httpx', 'plotly') if m in sys.modules)))")
    root = Path(__file__).resolve().parents[2]
    out = subprocess.run([sys.executable, "-c", code], cwd=root, capture_output=True, text=True,
                         check=True).stdout.strip()
    assert out == "", out
