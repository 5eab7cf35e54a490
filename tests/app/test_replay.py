"""Replay: a recorded telemetry.parquet stepped in place of the simulation.

The recording is what ``tetherlab run`` writes; the real server replays it (by path under its data
directory and by upload) and its websocket carries the file's rows, unchanged.
"""

from __future__ import annotations

import asyncio
import io
import json
import math
import socket
import time
from collections.abc import Iterator
from pathlib import Path
from typing import Any
from urllib.parse import urlsplit

import httpx
import numpy as np
import pytest
from websockets.sync.client import connect
from ws_helpers import ws_until

from app.cli import main
from app.control import REPLAY_REFUSED, Replay
from app.lab import Lab, LabConflictError
from app.routes.replay import REPLAY_MAX_BYTES, list_recordings, resolve_data_path
from sim_core import lessons
from sim_core.recording import read_parquet, read_run

TOKEN = "replay-token-0123456789"
AUTH = {"Authorization": f"Bearer {TOKEN}"}


def _rows(n: int = 5) -> tuple[tuple[str, ...], np.ndarray, list[dict[str, str]]]:
    names = ("t_s", "x_m", "fault")
    rows = np.column_stack([np.arange(n) * 0.02, np.arange(n) + 0.5, np.zeros(n)])
    rows[1, 1] = math.nan
    return names, rows, [{"name": "t_s", "unit": "s", "meaning": "time"}]


@pytest.mark.parametrize(("names", "rows", "message"), [
    (("x_m",), [[1.0]], "file: has no t_s column"),
    (("t_s",), np.empty((0, 1)), "file: has no rows"),
    (("t_s", "t_s"), [[0.0, 0.0]], "file: column names must be distinct"),
    (("t_s", "bad\x00name"), [[0.0, 0.0]], "file: column names must be distinct"),
    (("t_s",), [[0.0], [0.0]], "file: t_s must be finite and increase"),
    (("t_s",), [[0.0], [math.nan]], "file: t_s must be finite and increase"),
])
def test_a_file_the_lab_cannot_replay_is_refused_naming_the_reason(
        names: tuple[str, ...], rows: Any, message: str) -> None:
    with pytest.raises(ValueError, match=f"^{message}"):
        Replay(names, rows, [], name="x.parquet")


def test_the_lab_steps_the_files_rows_and_refuses_parameter_changes() -> None:
    names, rows, fields = _rows()

    async def scenario() -> None:
        lab = Lab()
        await lab.start()
        try:
            epoch = lab.control.epoch
            state = lab.start_replay(Replay(names, rows, fields, name="r.parquet"))
            assert state["mode"] == "replay" and state["lesson"] is None
            assert state["replay"] == {"name": "r.parquet", "rows": 5, "t0_s": 0.0,
                                       "t1_s": 0.08, "state": "ready", "scenario": None,
                                       "seed": None}
            assert state["epoch"] == epoch + 1 and state["t_s"] == 0.0 and not state["running"]
            assert lab.field_names == names and lab.schema()[0] == fields[0]
            assert lab.schema()[1] == {"name": "x_m", "unit": "", "meaning": ""}
            before = lab.params()
            with pytest.raises(ValueError, match=f"^{REPLAY_REFUSED}$"):
                lab.update_params({"noise_deg": 0.2})
            assert lab.params() == before
            assert lab.update_params({"speed": 10})["speed"] == 10.0
            lab.run_control("step")
            lab.run_control("step")
            assert lab.state()["replay"]["state"] == "paused"
            lab.run_control("reset", 99)  # a recording has no seed: back to its first row
            assert lab.state()["t_s"] == 0.0 and len(lab.history) == 0
            lab.run_control("start")
            for _ in range(400):
                if lab.state()["replay"]["state"] == "done":
                    break
                await asyncio.sleep(0.02)
            state = lab.state()
            assert state["replay"]["state"] == "done" and not state["running"]
            assert state["t_s"] == pytest.approx(0.1)
            got = lab.history.snapshot().array()
            assert np.array_equal(got, rows, equal_nan=True)
            assert not lab.run_control("start")["running"]  # the end waits for a reset
            assert lab.run_control("step")["frames"] == 5
            state = lab.stop_replay()
            default = lessons.LESSONS[lessons.DEFAULT]
            assert state["mode"] == "live" and state["t_s"] == 0.0 and not state["running"]
            assert state["lesson"] == {"name": default.name, "duration_s": default.duration_s,
                                       "state": "ready"}
            assert "twin_z_m" in lab.field_names
            with pytest.raises(LabConflictError, match=r"^replay: "):
                lab.stop_replay()
        finally:
            await lab.stop()

    asyncio.run(scenario())


def test_paths_stay_inside_the_data_directory(tmp_path: Path) -> None:
    data = tmp_path / "data"
    (data / "a" / ".hidden").mkdir(parents=True)
    for rel in ("one.parquet", "a/two.parquet", "a/notes.txt", "a/.hidden/three.parquet"):
        (data / rel).write_bytes(b"x" * 3)
    outside = tmp_path / "secret.parquet"
    outside.write_bytes(b"s")
    (data / "link.parquet").symlink_to(outside)
    assert resolve_data_path(data, "a/two.parquet") == (data / "a/two.parquet").resolve()
    assert resolve_data_path(data, "a\\two.parquet") == (data / "a/two.parquet").resolve()
    for bad, why in [("/etc/passwd.parquet", "relative"), (str(outside), "relative"),
                     ("C:/x.parquet", "relative"), ("../secret.parquet", "'..'"),
                     ("a/../../secret.parquet", "'..'"), ("a/notes.txt", ".parquet"),
                     ("link.parquet", "inside"), ("", "relative"), ("a\x00.parquet", "relative")]:
        with pytest.raises(ValueError, match=r"^path: ") as info:
            resolve_data_path(data, bad)
        assert why in str(info.value) and "secret" not in str(info.value)
    with pytest.raises(FileNotFoundError, match=r"^path: no such"):
        resolve_data_path(data, "none.parquet")
    listed = list_recordings(data)
    assert [f["path"] for f in listed] == ["one.parquet", "a/two.parquet"]  # no link, no dotfile
    assert all(f["bytes"] == 3 for f in listed)
    assert list_recordings(tmp_path / "absent") == []


# -- the real server -----------------------------------------------------------------------------------


@pytest.fixture(scope="module")
def recording(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """The data directory, holding ``paper/telemetry.parquet`` from ``tetherlab run``."""
    data = tmp_path_factory.mktemp("replay-data")
    # A tether other than the live default's: the replay must show the recorded parameters.
    assert main(["run", "--scenario", "paper", "--duration", "2", "--density", "0.5", "--seed",
                 "3", "--out", str(data / "paper")]) == 0
    return data


@pytest.fixture(scope="module")
def server(serve: Any, recording: Path) -> Iterator[str]:
    env = {"TETHERLAB_AUTOSTART": "0", "TETHERLAB_VISER": "0", "TETHERLAB_TOKEN": TOKEN,
           "TETHERLAB_DATA_DIR": str(recording)}
    with serve("replay", env) as base:
        yield base


def _json_rows(rows: np.ndarray) -> list[list[float | None]]:
    """Rows as the websocket sends them: non-finite values as null."""
    return [[v if math.isfinite(v) else None for v in row] for row in rows.tolist()]


def test_a_recording_replays_over_the_websocket_row_for_row(server: str, recording: Path
                                                            ) -> None:
    names, rows, fields = read_parquet(recording / "paper" / "telemetry.parquet")
    ws_url = server.replace("http://", "ws://", 1) + "/ws"
    with httpx.Client(base_url=server, timeout=30) as http:
        listed = http.get("/api/replay/files").json()["files"]
        assert [f["path"] for f in listed] == ["paper/telemetry.parquet"]
        r = http.post("/api/replay", json={"path": "paper/telemetry.parquet"})
        assert r.status_code == 403  # a control action: the token first
        r = http.post("/api/replay", json={"path": "paper/telemetry.parquet"}, headers=AUTH)
        assert r.status_code == 200, r.text
        state = r.json()
        assert state["mode"] == "replay" and state["t_s"] == 0.0 and not state["running"]
        assert state["replay"]["rows"] == len(rows) == 100
        # The recorded run's preset, seed and parameters, not the live flight's.
        assert (state["replay"]["scenario"], state["replay"]["seed"]) == ("paper", 3)
        recorded = http.get("/api/params").json()
        assert recorded["tether_density_kg_per_m"] == 0.5
        assert {k: v for k, v in recorded.items() if k != "speed"} == \
            read_run(recording / "paper" / "telemetry.parquet")["params"]
        # The control view analyses the recorded flight.
        view = http.get("/api/control_view")
        assert view.status_code == 200 and set(view.json()["channels"]) == {
            "roll", "pitch", "yaw", "alt"}
        with connect(ws_url, additional_headers=AUTH) as ws:
            hello = json.loads(ws.recv(timeout=10))
            assert [f["name"] for f in hello["schema"]] == list(names)
            assert hello["schema"] == fields
            r = http.patch("/api/params", json={"noise_deg": 0.2}, headers=AUTH)
            assert r.status_code == 422 and r.json()["detail"][0]["msg"] == REPLAY_REFUSED
            assert http.patch("/api/params", json={"speed": 10}, headers=AUTH).status_code == 200
            assert http.post("/api/control", json={"action": "start"},
                             headers=AUTH).status_code == 200
            got: list[list[float | None]] = []
            deadline = time.monotonic() + 60
            while len(got) < len(rows) and time.monotonic() < deadline:
                msg = ws_until(ws, lambda m: m["type"] == "frames", timeout=30)
                assert msg["schema_id"] == hello["schema_id"]
                got.extend(msg["rows"])
            assert got == _json_rows(rows)
            ws_until(ws, lambda m: m["type"] == "state"
                     and m["state"]["replay"]["state"] == "done", timeout=30)
        state = http.get("/api/state").json()
        assert not state["running"] and state["t_s"] == pytest.approx(2.0)
        # The lab's own download of the replayed flight is the file again.
        r = http.get("/api/telemetry.parquet")
        assert r.status_code == 200 and r.headers["content-type"] == \
            "application/vnd.apache.parquet"
        again = read_parquet(io.BytesIO(r.content))
        assert again[0] == names and np.array_equal(again[1], rows, equal_nan=True)
        assert read_run(io.BytesIO(r.content))["params"]["tether_density_kg_per_m"] == 0.5
        state = http.post("/api/control", json={"action": "reset"}, headers=AUTH).json()
        assert state["t_s"] == 0.0 and state["replay"]["state"] == "ready"
        state = http.post("/api/replay/stop", headers=AUTH).json()
        assert state["mode"] == "live" and state["lesson"]["state"] == "ready"
        assert http.get("/api/params").json()["tether_density_kg_per_m"] == 0.2
        assert state["t_s"] == 0.0 and not state["running"]
        assert http.post("/api/replay/stop", headers=AUTH).status_code == 409


def test_an_upload_replays_and_bad_input_is_refused_naming_the_field(
        server: str, recording: Path) -> None:
    content = (recording / "paper" / "telemetry.parquet").read_bytes()
    with httpx.Client(base_url=server, timeout=30, headers=AUTH) as http:
        r = http.post("/api/replay", files={"file": ("lesson run.parquet", content)})
        assert r.status_code == 200, r.text
        assert r.json()["replay"]["name"] == "lesson run.parquet"
        assert r.json()["replay"]["rows"] == 100
        before = http.get("/api/state").json()
        refusals = [
            ({"files": {"file": ("x.parquet", b"not parquet at all")}}, 422, ["body", "file"]),
            ({"files": {"other": ("x.parquet", content)}}, 422, ["body", "file"]),
            ({"json": {"path": "../secret.parquet"}}, 422, ["body", "path"]),
            ({"json": {"path": "/etc/hosts.parquet"}}, 422, ["body", "path"]),
            ({"json": {"path": "paper/none.parquet"}}, 404, ["body", "path"]),
            ({"json": {"path": 7}}, 422, ["body", "path"]),
            ({"json": {"path": "paper/telemetry.parquet", "x": 1}}, 422, ["body"]),
            ({"content": b"raw", "headers": {"content-type": "text/plain"}}, 415,
             ["header", "content-type"]),
        ]
        for kwargs, status, loc in refusals:
            r = http.post("/api/replay", **kwargs)
            assert r.status_code == status, (kwargs.keys(), r.text)
            assert r.json()["detail"][0]["loc"] == loc, r.text
            assert "secret" not in r.text and "hosts" not in r.text
        after = http.get("/api/state").json()
        assert after["epoch"] == before["epoch"] and after["replay"] == before["replay"]
        assert http.post("/api/replay/stop").status_code == 200


def test_an_upload_over_the_cap_is_413_before_its_body(server: str) -> None:
    host, port = urlsplit(server).hostname, urlsplit(server).port
    assert host is not None and port is not None
    with socket.create_connection((host, port), timeout=10) as sock:
        sock.sendall((f"POST /api/replay HTTP/1.1\r\nHost: {host}:{port}\r\n"
                      f"Authorization: Bearer {TOKEN}\r\n"
                      "Content-Type: multipart/form-data; boundary=x\r\n"
                      f"Content-Length: {REPLAY_MAX_BYTES + 1}\r\n\r\n").encode())
        reply = b""
        while chunk := sock.recv(4096):  # the answer closes the connection
            reply += chunk
    assert reply.startswith(b"HTTP/1.1 413"), reply[:200]
    assert f"body: larger than {REPLAY_MAX_BYTES} bytes".encode() in reply


def test_a_stalled_upload_does_not_hold_the_lab(server: str) -> None:
    # Not the upload's deadline itself (two minutes): the lab answers others meanwhile.
    host, port = urlsplit(server).hostname, urlsplit(server).port
    assert host is not None and port is not None
    with socket.create_connection((host, port), timeout=10) as sock:
        sock.sendall((f"POST /api/replay HTTP/1.1\r\nHost: {host}:{port}\r\n"
                      f"Authorization: Bearer {TOKEN}\r\n"
                      "Content-Type: multipart/form-data; boundary=x\r\n"
                      "Content-Length: 100000\r\n\r\n--x\r\n").encode())
        assert httpx.get(server + "/api/health", timeout=10).status_code == 200
        state = httpx.get(server + "/api/state", timeout=10).json()
        assert state["error"] is None
