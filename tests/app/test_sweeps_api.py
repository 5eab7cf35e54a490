"""``/api/sweeps`` on the real server (uvicorn in a subprocess, with a lab token): the token, the
cap, one sweep at a time, progress over the websocket, cancel, the list, the map, the Parquet,
the live stream's rate while a sweep flies, the default sweep and the form kept with a sweep, the
OpenAPI document's references, and the sweep's process shut down with the server (SIGTERM and
kill -9), its leftovers removed and its ids continued at the next start."""

from __future__ import annotations

import io
import json
import os
import signal
import tempfile
import time
import urllib.error
import urllib.request
from collections.abc import Callable, Iterator
from contextlib import AbstractContextManager as ContextManager
from pathlib import Path
from typing import Any

import numpy as np
import pyarrow.parquet as pq
import pytest
from websockets.sync.client import connect

from app.routes.sweeps import SweepRequest
from app.server import free_port, spawn, stop, wait_healthy
from app.sweeps import DEFAULT_REQUEST, MAX_FLIGHTS, PARTIAL_SUFFIX, cli_command
from sim_core.sweep import SweepSpec, run_local

TOKEN = "sweep-token-0123456789"
AUTH = {"Authorization": f"Bearer {TOKEN}"}
SENTINEL = "31415926"
SMALL = {"axes": [{"name": "tether_density_kg_per_m", "values": [0.2, 2.0]}],
         "seeds": 2, "duration_s": 6.0}


@pytest.fixture(scope="module")
def server(serve: Callable[..., ContextManager[str]],
           tmp_path_factory: pytest.TempPathFactory) -> Iterator[str]:
    env = {"TETHERLAB_TOKEN": TOKEN, "TETHERLAB_VISER": "0", "TETHERLAB_AUTOSTART": "1",
           "TETHERLAB_SWEEP_DIR": str(tmp_path_factory.mktemp("sweeps") / "store")}
    with serve("sweeps_api", env, startup_s=120.0) as base:
        # the live stream flies beside the sweeps (a fresh server may wait paused)
        assert call(base, "POST", "/api/control", {"action": "start"}, AUTH)[0] == 200
        yield base


def call(base: str, method: str, path: str, body: Any = None,
         headers: dict[str, str] | None = None) -> tuple[int, Any]:
    """(status, parsed JSON or raw bytes) of one request."""
    data = None if body is None else json.dumps(body).encode()
    req = urllib.request.Request(base + path, data=data, method=method,
                                 headers={"Content-Type": "application/json", **(headers or {})})
    try:
        with urllib.request.urlopen(req, timeout=60) as resp:
            status, raw, kind = resp.status, resp.read(), resp.headers.get("content-type", "")
    except urllib.error.HTTPError as exc:
        status, raw, kind = exc.code, exc.read(), exc.headers.get("content-type", "")
    return status, (json.loads(raw) if kind.startswith("application/json") else raw)


def wait_state(base: str, states: set[str], timeout_s: float = 120.0) -> dict[str, Any]:
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        status, body = call(base, "GET", "/api/sweeps")
        assert status == 200
        if body["current"]["state"] in states:
            return body
        time.sleep(0.1)
    raise AssertionError(f"the sweep did not reach {states}")


def _ws(base: str):
    return connect(base.replace("http://", "ws://") + "/ws", additional_headers=AUTH,
                   open_timeout=60)  # a loaded machine: the first answer may be slow


def test_starting_and_cancelling_need_the_token(server: str) -> None:
    status, body = call(server, "POST", "/api/sweeps", SMALL)
    assert status == 403 and body["detail"][0]["msg"] == "token: control needs the lab token"
    assert call(server, "POST", "/api/sweeps/cancel", {})[0] == 403
    assert call(server, "GET", "/api/sweeps")[0] == 200  # reading is open to viewers


@pytest.mark.parametrize(("body", "loc", "msg"), [
    ({"axes": [{"name": "noise_deg", "start": 0, "stop": 1, "count": 50}], "seeds": 50},
     "seeds", f"seeds: 2500 flights is more than the {MAX_FLIGHTS} a dashboard sweep may fly"),
    ({"axes": [{"name": "tether_densty", "values": [1]}]}, "axes.tether_densty",
     "axes.tether_densty: unknown parameter name (did you mean tether_density_kg_per_m?)"),
    ({"axes": [{"name": "wind_speed_mps", "values": [float(SENTINEL)]}]}, "axes.wind_speed_mps",
     "axes.wind_speed_mps: must be between 0 and 30"),
    ({"axes": [{"name": "turbulence", "values": ["x" + SENTINEL]}]}, "axes.turbulence",
     "axes.turbulence: must be one of none, light, moderate, severe"),
    ({"sets": {"noise_deg": float(SENTINEL)}}, "sets.noise_deg",
     "sets.noise_deg: must be between 0 and 10"),
    ({"axes": [{"name": "noise_deg", "values": [1]}, {"name": "noise_deg", "values": [2]}]},
     "axes", "axes: the two axes must differ"),
    ({"axes": [{"name": "noise_deg", "values": [1], "count": 3}]}, "axes.noise_deg",
     "axes.noise_deg: give values or start, stop and count"),
])
def test_bad_sweeps_are_refused_naming_the_field(server: str, body: dict, loc: str,
                                                 msg: str) -> None:
    status, answer = call(server, "POST", "/api/sweeps", body, AUTH)
    assert status == 422, answer
    detail = answer["detail"][0]
    assert detail["loc"] == ["body", loc]
    assert detail["msg"].startswith(msg)
    assert SENTINEL not in json.dumps(answer)
    assert call(server, "GET", "/api/sweeps")[1]["current"]["state"] != "running"


def test_a_sweep_runs_alone_reports_progress_and_is_listed_with_its_parquet(server: str) -> None:
    with _ws(server) as ws:
        status, started = call(server, "POST", "/api/sweeps", SMALL, AUTH)
        assert status == 202, started
        assert started["state"] == "running" and started["total"] == 4
        # one at a time
        status, busy = call(server, "POST", "/api/sweeps", SMALL, AUTH)
        assert status == 409 and busy["detail"][0]["msg"].startswith("sweep: one is running")
        seen: list[dict[str, Any]] = []
        deadline = time.monotonic() + 120
        while time.monotonic() < deadline:
            msg = json.loads(ws.recv(timeout=deadline - time.monotonic()))
            if msg.get("type") == "sweep":
                seen.append(msg["sweep"])
                if msg["sweep"]["state"] != "running":
                    break
    assert seen[-1]["state"] == "done" and seen[-1]["id"] == started["id"]
    assert seen[-1]["done"] == 4 == seen[-1]["total"]
    assert [s["done"] for s in seen] == sorted(s["done"] for s in seen)

    status, listing = call(server, "GET", "/api/sweeps")
    assert status == 200
    record = next(r for r in listing["sweeps"] if r["id"] == started["id"])
    assert record["flights"] == 4 and record["live"]["tether_density_kg_per_m"] == 0.2
    assert record["spec"]["grids"] == {"tether_density_kg_per_m": [0.2, 2.0]}

    status, raw = call(server, "GET", record["parquet"])
    assert status == 200 and isinstance(raw, bytes)
    table = pq.read_table(io.BytesIO(raw))
    assert table.num_rows == 8
    assert table.column_names[:3] == ["tether_density_kg_per_m", "seed", "control"]
    # the same spec flown here gives the same numbers
    local = run_local(SweepSpec.from_dict(record["spec"]).validated(), workers=1).table()
    for name in table.column_names:
        np.testing.assert_array_equal(table.column(name).to_numpy(zero_copy_only=False),
                                      local[name], err_msg=name)

    status, heat = call(server, "GET", f"/api/sweeps/{record['id']}/map?channel=pitch")
    assert status == 200
    assert heat["x"]["name"] == "tether_density_kg_per_m" and heat["y"] is None
    assert np.shape(heat["adaptive_rms"]) == (1, 2)
    cell = heat["member"][0][1]
    assert cell["params"] == {"tether_density_kg_per_m": 2.0} and cell["seed"] in (0, 1)
    assert call(server, "GET", f"/api/sweeps/{record['id']}/map?x=noise_deg")[0] == 422
    assert call(server, "GET", "/api/sweeps/19990101T000000-000/map")[0] == 404
    assert call(server, "GET", "/api/sweeps/..%2Fetc/results.parquet")[0] == 404


def _frame_rows(msg: dict[str, Any]) -> int:
    return len(msg.get("rows", ())) if msg.get("type") == "frames" else 0


#: The largest sweep the dashboard allows: long enough to measure the live rate beside it.
BIG = {"axes": [{"name": "noise_deg", "start": 0.1, "stop": 5, "count": 40}],
       "seeds": 50, "duration_s": 120.0}


def _rows_per_s(ws, window_s: float) -> float:
    """Rows of ``frames`` messages per second over ``window_s``, as one client receives them."""
    rows, t0 = 0, time.monotonic()
    while (elapsed := time.monotonic() - t0) < window_s:
        rows += _frame_rows(json.loads(ws.recv(timeout=5)))
    return rows / elapsed


def test_the_live_stream_keeps_its_rate_while_a_sweep_flies(server: str) -> None:
    with _ws(server) as ws:
        # 50 frames/s on a quiet machine; on one shared by others, whatever it manages without a
        # sweep is the reference (a sweep must not take the loop's time).
        baseline = _rows_per_s(ws, 3.0)
        wanted = min(45.0, 0.85 * baseline)
        status, started = call(server, "POST", "/api/sweeps", BIG, AUTH)
        assert status == 202, started
        # the child is up and flying once it reports its first chunk
        msg: dict[str, Any] = {}
        while not (msg.get("type") == "sweep" and msg["sweep"]["done"] > 0):
            msg = json.loads(ws.recv(timeout=60))
        rows, running, t0 = 0, True, time.monotonic()
        while running and (elapsed := time.monotonic() - t0) < 4.0:
            msg = json.loads(ws.recv(timeout=5))
            rows += _frame_rows(msg)
            running = not (msg.get("type") == "sweep" and msg["sweep"]["state"] != "running")
        assert elapsed >= 1.5, "the sweep ended too soon to measure the rate beside it"
        assert rows / elapsed >= wanted, (f"{rows / elapsed:.1f} frames/s while a sweep runs, "
                                          f"{baseline:.1f} without")
    if call(server, "GET", "/api/sweeps")[1]["current"]["state"] == "running":
        assert call(server, "POST", "/api/sweeps/cancel", {}, AUTH)[0] == 200


def test_cancel_stops_the_sweep_and_forgets_it(server: str) -> None:
    status, started = call(server, "POST", "/api/sweeps", BIG, AUTH)
    assert status == 202, started
    status, cancelled = call(server, "POST", "/api/sweeps/cancel", {}, AUTH)
    assert status == 200 and cancelled["state"] == "cancelled"
    assert cancelled["id"] == started["id"] and cancelled["done"] < cancelled["total"]
    assert call(server, "POST", "/api/sweeps/cancel", {}, AUTH)[0] == 409
    listing = call(server, "GET", "/api/sweeps")[1]
    assert listing["current"]["state"] == "cancelled"
    assert started["id"] not in [r["id"] for r in listing["sweeps"]]
    assert call(server, "GET", f"/api/sweeps/{started['id']}")[0] == 404
    # a new sweep may start at once
    assert call(server, "POST", "/api/sweeps", SMALL, AUTH)[0] == 202
    assert wait_state(server, {"done", "failed"})["current"]["state"] == "done"


def test_the_store_is_the_configured_directory(server: str,
                                               tmp_path_factory: pytest.TempPathFactory) -> None:
    listing = call(server, "GET", "/api/sweeps")[1]
    assert listing["sweeps"], "no finished sweep"
    stores = list(Path(tmp_path_factory.getbasetemp()).glob("sweeps*/store"))
    assert any((s / listing["sweeps"][0]["id"] / "results.parquet").is_file() for s in stores)


def test_every_reference_of_the_openapi_document_resolves(server: str) -> None:
    status, doc = call(server, "GET", "/openapi.json")
    assert status == 200
    refs: list[str] = []

    def walk(node: Any) -> None:
        if isinstance(node, dict):
            if isinstance(node.get("$ref"), str):
                refs.append(node["$ref"])
            for value in node.values():
                walk(value)
        elif isinstance(node, list):
            for value in node:
                walk(value)

    walk(doc)
    assert refs, "no reference at all: the walk is broken"
    for ref in refs:
        assert ref.startswith("#/"), ref
        target: Any = doc
        for part in ref[2:].split("/"):
            part = part.replace("~1", "/").replace("~0", "~")
            assert isinstance(target, dict) and part in target, f"{ref} does not resolve"
            target = target[part]
    body = doc["paths"]["/api/sweeps"]["post"]["requestBody"]["content"]["application/json"]
    assert "$defs" not in json.dumps(body)
    assert body["schema"]["properties"]["axes"]["items"]["properties"]["name"]["type"] == "string"


def test_the_default_sweep_is_density_by_motor_limit_on_the_heavy_tether(server: str) -> None:
    listing = call(server, "GET", "/api/sweeps")[1]
    assert listing["default"] == DEFAULT_REQUEST
    request = SweepRequest.model_validate(listing["default"])
    assert request.scenario == "heavy-tether"
    assert [a.name for a in request.axes] == ["tether_density_kg_per_m", "omega_max_radps"]
    flights = request.seeds * int(np.prod([a.count or len(a.values or ()) for a in request.axes]))
    assert flights <= MAX_FLIGHTS
    assert listing["default_command"] == cli_command(DEFAULT_REQUEST)
    assert listing["default_command"].startswith("tetherlab sweep --scenario heavy-tether ")


def test_the_forms_ranges_are_those_the_request_is_checked_against(server: str) -> None:
    limits = call(server, "GET", "/api/sweeps")[1]["limits"]
    assert limits["seeds"]["step"] == 1 and "step" not in limits["duration_s"]
    base = {**DEFAULT_REQUEST, "axes": DEFAULT_REQUEST["axes"][:1]}
    for name, limit in limits.items():
        # the published ends are accepted, a step beyond the top is refused naming the field
        SweepRequest.model_validate({**base, name: limit["max"]})
        beyond = limit["max"] + 1
        status, answer = call(server, "POST", "/api/sweeps", {**base, name: beyond}, AUTH)
        assert status == 422 and answer["detail"][0]["loc"][-1] == name, answer
        assert str(beyond) not in str(answer)
    assert SweepRequest.model_validate({**base, "seeds": limits["seeds"]["min"]}).seeds == 1


def test_a_sweep_from_a_preset_keeps_its_form(server: str) -> None:
    body = {"scenario": "heavy-tether",
            "axes": [{"name": "tether_density_kg_per_m", "values": [0.5, 2.5]},
                     {"name": "omega_max_radps", "start": 2000, "stop": 3500, "count": 2}],
            "seeds": 1, "duration_s": 4.0}
    status, started = call(server, "POST", "/api/sweeps", body, AUTH)
    assert status == 202, started
    assert started["total"] == 4 and started["spec"]["scenario"] == "heavy-tether"
    # the preset's values, not the live flight's: nothing set besides the axes
    assert started["spec"]["sets"] == {}
    wait_state(server, {"done", "failed"})
    record = call(server, "GET", f"/api/sweeps/{started['id']}")[1]
    assert record["request"] == {**body, "sets": {}}
    assert record["command"] == cli_command(record["request"])
    heat = call(server, "GET", f"/api/sweeps/{started['id']}/map")[1]
    assert heat["x"]["title"] == "Tether density ρ [kg/m]"
    assert heat["y"]["title"] == "Motor limit ω_max [rad/s]"
    assert heat["cannot_climb"] == [[False, True], [False, False]]
    status, refused = call(server, "POST", "/api/sweeps", {**body, "scenario": "x" + SENTINEL},
                           AUTH)
    assert status == 422 and refused["detail"][0]["msg"].startswith("scenario: must be one of")
    assert SENTINEL not in json.dumps(refused)


# -- the sweep's process and the server's end ----------------------------------------------------

def _children(pid: int) -> list[int]:
    """The processes whose parent is ``pid`` (from /proc)."""
    out = []
    for entry in os.listdir("/proc"):
        if entry.isdigit():
            try:
                with open(f"/proc/{entry}/stat", encoding="utf-8") as f:
                    stat = f.read()
            except OSError:
                continue
            if int(stat.rpartition(")")[2].split()[1]) == pid:
                out.append(int(entry))
    return out


def _is_sweep(pid: int) -> bool:
    try:
        with open(f"/proc/{pid}/cmdline", "rb") as f:
            cmd = f.read()
    except OSError:
        return False
    return b"spawn_main" in cmd


def _alive(pid: int) -> bool:
    try:
        with open(f"/proc/{pid}/stat", encoding="utf-8") as f:
            return f.read().rpartition(")")[2].split()[0] != "Z"
    except OSError:
        return False


def _start_with_sweep(store: Path, log) -> tuple[Any, str, dict[str, Any], int]:
    """A server on ``store`` with the BIG sweep flying; (process, base URL, status, child pid)."""
    port = free_port()
    base = f"http://127.0.0.1:{port}"
    proc = spawn(port, log_file=log, env={"TETHERLAB_VISER": "0", "TETHERLAB_TOKEN": "",
                                          "TETHERLAB_SWEEP_DIR": str(store)})
    wait_healthy(base, proc, timeout_s=120.0)
    status, started = call(base, "POST", "/api/sweeps", BIG)
    assert status == 202, started
    deadline = time.monotonic() + 60
    while not (sweep := [p for p in _children(proc.pid) if _is_sweep(p)]):
        assert time.monotonic() < deadline, "no sweep process"
        time.sleep(0.05)
    return proc, base, started, sweep[0]


def _wait_gone(pid: int, timeout_s: float) -> float:
    t0 = time.monotonic()
    while _alive(pid) and time.monotonic() - t0 < timeout_s:
        time.sleep(0.01)
    return time.monotonic() - t0


def test_sigterm_stops_the_sweep_quietly_and_leaves_nothing_behind(tmp_path: Path) -> None:
    store = tmp_path / "store"
    with tempfile.TemporaryFile() as log:
        proc, _, _started, child = _start_with_sweep(store, log)
        try:
            time.sleep(1.0)  # flying, its progress on the pipe
            proc.send_signal(signal.SIGTERM)
            # uvicorn re-raises the signal once it has shut down: -15 is its clean end
            assert proc.wait(30) in (0, -signal.SIGTERM)
        finally:
            stop(proc)
        gone_s = _wait_gone(child, 10.0)
        log.seek(0)
        output = log.read().decode("utf-8", "replace")
    print(f"sweep process gone {gone_s:.2f} s after the server exited")
    print(output[-1500:])
    assert not _alive(child)
    tail = output.partition("Finished server process")[2]
    for bad in ("sweep failed", "BrokenPipe", "Traceback"):
        assert bad not in tail, output
    assert "Traceback" not in output, output
    assert not any(store.iterdir()), [p.name for p in store.iterdir()]


def test_kill_9_takes_the_sweep_down_and_the_next_server_tidies_and_continues(
        tmp_path: Path) -> None:
    store = tmp_path / "store"
    store.mkdir()
    # a finished sweep of an earlier server, and the directory an old-style interruption left
    done_id = "20240101T000000-041"
    (store / done_id).mkdir()
    local = run_local(SweepSpec(duration_s=1.0).validated(), workers=1)
    from sim_core.sweep import write_outputs
    write_outputs(store / done_id, local.spec, local, wall_s=1.0, executor="test")
    (store / "20240101T000001-042").mkdir()
    (store / "20240101T000001-042" / "dashboard.json").write_text("{}", encoding="utf-8")
    with tempfile.TemporaryFile() as log:
        proc, _, started, child = _start_with_sweep(store, log)
        assert started["id"].endswith("-043"), started["id"]  # ids continue after the newest
        assert not (store / "20240101T000001-042").exists()  # results-less leftovers go
        try:
            proc.kill()
            proc.wait(10)
            gone_s = _wait_gone(child, 10.0)
        finally:
            stop(proc)
        print(f"sweep process gone {gone_s:.2f} s after kill -9 of the server")
        assert not _alive(child)
        # it took its partial directory with it; one a killed child would leave behind:
        assert not (store / started["id"]).exists()
        assert not [p.name for p in store.iterdir() if PARTIAL_SUFFIX in p.name]
        orphan = store / f"20240101T000002-045{PARTIAL_SUFFIX}{proc.pid}"
        orphan.mkdir()
        (orphan / "dashboard.json").write_text("{}", encoding="utf-8")
        # the next server removes it and lists only the finished sweep, its ids going on
        port = free_port()
        base = f"http://127.0.0.1:{port}"
        proc = spawn(port, log_file=log, env={"TETHERLAB_VISER": "0", "TETHERLAB_TOKEN": "",
                                              "TETHERLAB_SWEEP_DIR": str(store)})
        try:
            wait_healthy(base, proc, timeout_s=120.0)
            status, again = call(base, "POST", "/api/sweeps", SMALL)
            assert status == 202 and again["id"].endswith("-046"), again
            assert not orphan.exists()
            wait_state(base, {"done", "failed"})
            listing = call(base, "GET", "/api/sweeps")[1]
            assert [r["id"] for r in listing["sweeps"]] == [again["id"], done_id]
        finally:
            stop(proc)
    assert sorted(p.name for p in store.iterdir()) == sorted([done_id, again["id"]])
