"""``/api/sweeps`` on the real server (uvicorn in a subprocess, with a lab token): the token, the
cap, one sweep at a time, progress over the websocket, cancel, the list, the map, the Parquet,
and the live stream's rate while a sweep flies."""

from __future__ import annotations

import io
import json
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

from app.sweeps import MAX_FLIGHTS
from sim_core.sweep import SweepSpec, run_local

TOKEN = "sweep-token-0123456789"
AUTH = {"Authorization": f"Bearer {TOKEN}"}
SENTINEL = "31415926"
SMALL = {"axes": [{"name": "tether_density_kg_per_m", "values": [0.2, 2.0]}],
         "seeds": 2, "duration_s": 6.0}


@pytest.fixture(scope="module")
def server(serve: Callable[..., ContextManager[str]],
           tmp_path_factory: pytest.TempPathFactory) -> Iterator[str]:
    env = {"TETHERLAB_TOKEN": TOKEN, "TETHERLAB_VISER": "0",
           "TETHERLAB_SWEEP_DIR": str(tmp_path_factory.mktemp("sweeps") / "store")}
    with serve("sweeps_api", env, startup_s=120.0, flying=True) as base:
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
