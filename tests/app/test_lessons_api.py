"""The lessons API: list, run (a control action), the current lesson, its summary and report; the
buffered flight's decimated rows.

In process for the refusals, and on the real server for a whole lesson flown at x10 whose summary
must be ``tetherlab run``'s numbers for the same preset, seed and duration.
"""

from __future__ import annotations

import json
import math
import time
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import httpx
import pytest
from fastapi.testclient import TestClient
from websockets.sync.client import connect
from ws_helpers import ws_until

from app.cli import main
from app.main import create_app
from app.routes.lessons import REPORT_CSP
from app.settings import Settings
from sim_core import lessons

BASE = "http://127.0.0.1:8000"
TOKEN = "lessons-token-0123456789"
AUTH = {"Authorization": f"Bearer {TOKEN}"}
#: Keys of summary.json that describe the run rather than measure it.
RUN_KEYS = ("scenario", "seed", "params", "lesson")


def _settings(**kwargs: Any) -> Settings:
    return Settings(**{"host": "127.0.0.1", "token": None, "allowed_origins": [], "viser": False,
                       **kwargs})


@pytest.fixture(scope="module")
def client() -> Iterator[TestClient]:
    app = create_app(_settings(token=TOKEN), lab_options={"running": False})
    with TestClient(app, base_url=BASE) as c:
        yield c


def test_the_lessons_are_listed_as_declared(client: TestClient) -> None:
    r = client.get("/api/lessons")
    assert r.status_code == 200
    assert r.json() == {"lessons": [json.loads(json.dumps(lessons.lesson_info(lesson)))
                                    for lesson in lessons.LESSONS.values()]}
    assert [x["name"] for x in r.json()["lessons"]] == list(lessons.NAMES)


def test_the_current_lesson_of_a_fresh_lab_is_the_default_ready(client: TestClient) -> None:
    default = lessons.LESSONS[lessons.DEFAULT]
    client.post("/api/control", json={"action": "reset"}, headers=AUTH)
    body = client.get("/api/lessons/current").json()
    assert body == {"name": default.name, "title": default.title, "t_s": 0.0,
                    "duration_s": default.duration_s, "state": "ready", "changed": False}
    r = client.get("/api/lessons/current/report.html")
    assert r.status_code == 404 and r.json()["detail"][0]["msg"].startswith("lesson: ")


def test_running_a_lesson_is_a_control_action_and_refuses_bad_input(client: TestClient) -> None:
    before = client.get("/api/state").json()
    r = client.post("/api/lessons/paper/run")
    assert r.status_code == 403 and r.json()["detail"][0]["msg"].startswith("token: ")
    r = client.post("/api/lessons/paper/run", headers={**AUTH, "Origin": "http://evil.example"})
    assert r.status_code == 403
    r = client.post("/api/lessons/no-such-lesson%3Cb%3E/run", headers=AUTH)
    assert r.status_code == 404
    assert r.json()["detail"] == [{"loc": ["path", "name"], "type": "value_error",
                                   "msg": f"name: must be one of {', '.join(lessons.NAMES)}"}]
    assert "no-such" not in r.text
    for kwargs, status in [({"json": {"fast": True}}, 422), ({"json": [1]}, 422),
                           ({"content": b"{", "headers": {"content-type": "application/json"}},
                            422), ({"content": b"x", "headers": {"content-type": "text/plain"}},
                                   415)]:
        headers = {**AUTH, **kwargs.pop("headers", {})}
        r = client.post("/api/lessons/paper/run", headers=headers, **kwargs)
        assert r.status_code == status, r.text
    after = client.get("/api/state").json()
    assert (after["epoch"], after["running"]) == (before["epoch"], before["running"])
    r = client.post("/api/lessons/heavy-tether/run", headers=AUTH, json={})
    assert r.status_code == 200 and r.json()["name"] == "heavy-tether"
    assert r.json()["state"] == "running" and r.json()["t_s"] == 0.0
    state = client.post("/api/control", json={"action": "pause"}, headers=AUTH).json()
    assert state["preset"] == "heavy-tether" and state["lesson"]["state"] == "paused"


def test_rows_of_the_buffered_flight_are_decimated(client: TestClient) -> None:
    client.post("/api/preset", json={"name": "paper", "seed": 0}, headers=AUTH)
    for _ in range(10):
        client.post("/api/control", json={"action": "step"}, headers=AUTH)
    body = client.get("/api/telemetry/rows", params={"max_rows": 4}).json()
    names = body["names"]
    assert names == [f["name"] for f in client.get("/api/schema").json()["fields"]]
    assert body["stride"] == 3 and len(body["rows"]) == 4
    t = names.index("t_s")
    assert [row[t] for row in body["rows"]] == pytest.approx([0.0, 0.06, 0.12, 0.18])
    window = client.get("/api/telemetry/rows", params={"t0_s": 0.05, "t1_s": 0.1}).json()
    assert [row[t] for row in window["rows"]] == pytest.approx([0.06, 0.08, 0.1])
    for params, field in [({"max_rows": 0}, "max_rows"), ({"max_rows": 10**6}, "max_rows"),
                          ({"t0_s": "nan"}, "t0_s"), ({"t1_s": "inf"}, "t1_s"),
                          ({"t0_s": 1, "t1_s": 0}, "t1_s")]:
        r = client.get("/api/telemetry/rows", params=params)
        assert r.status_code == 422, params
        assert r.json()["detail"][0]["loc"] == ["query", field], r.text


# -- the real server ---------------------------------------------------------------------------------


@pytest.fixture(scope="module")
def fresh_server(serve: Any) -> Iterator[str]:
    """A fresh lab as a teacher meets it: no --autostart, a token for control."""
    env = {"TETHERLAB_AUTOSTART": "0", "TETHERLAB_VISER": "0", "TETHERLAB_TOKEN": TOKEN}
    with serve("lessons_api", env) as base:
        yield base


def _without(record: dict[str, Any], keys: tuple[str, ...]) -> dict[str, Any]:
    return {k: v for k, v in record.items() if k not in keys}


def test_a_lesson_at_x10_runs_to_its_end_with_the_clis_numbers(
        fresh_server: str, tmp_path: Path) -> None:
    lesson = lessons.LESSONS[lessons.DEFAULT]
    ws_url = fresh_server.replace("http://", "ws://", 1) + "/ws"
    with httpx.Client(base_url=fresh_server, timeout=30) as http:
        state = http.get("/api/state").json()
        assert state["running"] is False and state["t_s"] == 0.0 and state["frames"] == 0
        assert state["lesson"] == {"name": lesson.name, "duration_s": lesson.duration_s,
                                   "state": "ready"}
        assert (state["preset"], state["seed"]) == (lesson.preset, lesson.seed)
        assert http.post(f"/api/lessons/{lesson.name}/run").status_code == 403
        assert http.patch("/api/params", json={"speed": 10}, headers=AUTH).status_code == 200
        with connect(ws_url) as ws:  # a viewer follows the lesson
            json.loads(ws.recv(timeout=10))
            r = http.post(f"/api/lessons/{lesson.name}/run", headers=AUTH)
            assert r.status_code == 200 and r.json()["state"] == "running"
            end = ws_until(ws, lambda m: m["type"] == "state" and m["state"]["lesson"]
                           and m["state"]["lesson"]["state"] == "done", timeout=300)["state"]
        assert end["running"] is False and end["t_s"] == pytest.approx(lesson.duration_s)
        assert end["frames"] == round(lesson.duration_s / 0.02)
        current = http.get("/api/lessons/current").json()
        report = http.get(current["report_url"])
    assert current["state"] == "done" and current["t_s"] == pytest.approx(lesson.duration_s)
    summary = current["summary"]
    assert summary["changed"] is False
    assert summary["duration_s"] == pytest.approx(lesson.duration_s)
    assert [c["text"] for c in summary["claims"]] == [c.text for c in lesson.claims]
    assert all(isinstance(c["holds"], bool) for c in summary["claims"])
    assert all(c["measured"] is None or math.isfinite(c["measured"]) for c in summary["claims"])
    assert "fixed" in summary  # the twin's numbers

    out = tmp_path / "cli"
    assert main(["run", "--scenario", lesson.preset, "--seed", str(lesson.seed), "--duration",
                 f"{lesson.duration_s:g}", "--out", str(out)]) == 0
    record = json.loads((out / "summary.json").read_text())
    assert record["lesson"] == lesson.name
    assert _without(summary, ("changed",)) == _without(record, RUN_KEYS)

    assert report.status_code == 200 and report.headers["content-type"].startswith("text/html")
    assert report.headers["content-security-policy"] == REPORT_CSP
    assert "<h2>Claims</h2>" in report.text and lesson.claims[0].text.split(":")[0] in report.text


def test_rows_of_a_page_opened_mid_flight_and_at_the_end(fresh_server: str) -> None:
    with httpx.Client(base_url=fresh_server, timeout=30) as http:
        if http.get("/api/lessons/current").json()["state"] not in ("running", "done"):
            http.patch("/api/params", json={"speed": 10}, headers=AUTH)
            http.post(f"/api/lessons/{lessons.DEFAULT}/run", headers=AUTH)
        mid = http.get("/api/telemetry/rows", params={"max_rows": 50}).json()
        assert len(mid["rows"]) <= 50 and mid["names"][0] == "t_s"
        deadline = time.monotonic() + 300
        while http.get("/api/lessons/current").json()["state"] != "done":
            assert time.monotonic() < deadline, "the lesson of the previous test did not end"
            time.sleep(0.2)
        body = http.get("/api/telemetry/rows", params={"max_rows": 500}).json()
    t = body["names"].index("t_s")
    assert body["stride"] == 8 and len(body["rows"]) == 500
    assert body["rows"][0][t] == 0.0 and body["rows"][-1][t] == pytest.approx(79.84)
