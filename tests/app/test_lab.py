"""The lab wires pacer, hub, history and control: a reset is one new epoch, changes land between
two steps, and the wire messages keep their form."""

from __future__ import annotations

import ast
import asyncio
import itertools
import json
import threading
from collections.abc import Awaitable, Callable
from dataclasses import replace
from pathlib import Path
from typing import Any

import pytest

from app import control
from app import lab as lab_module
from app.lab import Lab, LabUnavailableError
from sim_core import Simulation, lessons, scenarios
from sim_core.summary import summarize_lesson

APP = Path(__file__).resolve().parents[2] / "app"


def test_the_four_parts_do_not_import_each_other() -> None:
    parts = {"pacer", "hub", "history", "control"}
    for part in parts:
        tree = ast.parse((APP / f"{part}.py").read_text())
        imported = {node.module for node in ast.walk(tree)
                    if isinstance(node, ast.ImportFrom) and node.module}
        assert not imported & (parts - {part}), (part, imported)
    assert not (APP / "runner.py").exists()


def _run(scenario: Any) -> Any:
    return asyncio.run(scenario())


def test_a_reset_is_one_new_epoch_with_an_empty_history() -> None:
    async def scenario() -> None:
        lab = Lab(running=False)
        await lab.start()
        try:
            for _ in range(5):
                lab.run_control("step")
            assert len(lab.history) == 5 and lab.state()["t_s"] > 0
            state = lab.run_control("reset", 7)
            assert state["epoch"] == 1 and state["seed"] == 7 and state["t_s"] == 0.0
            assert len(lab.history) == 0 and state["frames"] == 0
            state = lab.preset("windy-climb")
            assert state["epoch"] == 2 and state["preset"] == "windy-climb" and state["seed"] == 7
        finally:
            await lab.stop()

    _run(scenario)


def _received(actions: Callable[[Lab], None], **extra: Any) -> list[dict[str, Any]]:
    """The messages one client (connected with ``extra``) receives while ``actions(lab)`` runs on
    a started, paused lab."""
    async def scenario() -> list[dict[str, Any]]:
        lab = Lab(running=False)
        await lab.start()
        sent: list[str] = []

        async def send(text: str) -> None:
            sent.append(text)

        client = lab.connect(send, **extra)
        pump = asyncio.create_task(client.pump())
        try:
            actions(lab)
            await asyncio.sleep(0.05)
        finally:
            pump.cancel()
            await lab.stop()
        return [json.loads(t) for t in sent]

    return _run(scenario)


def test_frames_messages_carry_epoch_layout_and_rows_only() -> None:
    def actions(lab: Lab) -> None:
        lab.run_control("step")
        lab.run_control("reset")
        lab.run_control("step")

    messages = _received(actions, hello_extra={"access": {"control": True}})
    hello = messages[0]
    assert hello["type"] == "hello" and hello["access"] == {"control": True}
    assert hello["state"]["clients"] == 1
    names = [f["name"] for f in hello["schema"]]
    frames = [m for m in messages if m["type"] == "frames"]
    assert [m["epoch"] for m in frames] == [0, 1]
    for m in frames:  # rows only, named by the hello's layout
        assert set(m) == {"type", "epoch", "schema_id", "rows", "sent_wall_s"}
        assert m["schema_id"] == hello["schema_id"] and len(m["rows"][0]) == len(names)
    t_s = names.index("t_s")
    assert frames[1]["rows"][0][t_s] == 0.0  # the new epoch starts at t = 0


def test_a_new_layout_is_announced_before_its_first_row(monkeypatch: pytest.MonkeyPatch) -> None:
    # The live server always flies the twin; a flight without it has fewer fields, i.e. the
    # layout a schema change brings (e.g. twin on/off).
    def actions(lab: Lab) -> None:
        lab.run_control("step")
        monkeypatch.setattr(control, "live_config",
                            lambda name: replace(scenarios.get(name), twin=False))
        lab.preset("paper")
        lab.run_control("step")
        lab.run_control("reset")  # a new epoch, the same layout: no schema message
        lab.run_control("step")

    messages = _received(actions)
    layouts = [m for m in messages if m["type"] in ("hello", "schema")]
    assert [m["type"] for m in layouts] == ["hello", "schema"]
    assert [m["schema_id"] for m in layouts] == [0, 1]
    twin, solo = ([f["name"] for f in m["schema"]] for m in layouts)
    assert "twin_z_m" in twin and "twin_z_m" not in solo and set(solo) < set(twin)
    kinds = [(m["type"], m.get("schema_id")) for m in messages if m["type"] != "state"
             and m["type"] != "params"]
    assert kinds == [("hello", 0), ("frames", 0), ("schema", 1), ("frames", 1), ("frames", 1)]
    for m in messages:
        if m["type"] == "frames":
            names = twin if m["schema_id"] == 0 else solo
            assert all(len(row) == len(names) for row in m["rows"])


def test_each_client_gets_every_row_once_and_the_phases_take_turns() -> None:
    async def scenario() -> list[list[dict[str, Any]]]:
        lab = Lab(running=True)
        await lab.start()
        received: list[list[str]] = [[] for _ in range(4)]

        def sender(texts: list[str]) -> Callable[[str], Awaitable[None]]:
            async def send(text: str) -> None:
                texts.append(text)
            return send

        clients = [lab.connect(sender(texts)) for texts in received]
        pumps = [asyncio.create_task(c.pump()) for c in clients]
        try:
            # Steps, not seconds: a loaded machine (or a first, compiling step) runs slower.
            for _ in range(400):
                if len(lab.history) >= 15:
                    break
                await asyncio.sleep(0.05)
            lab.run_control("pause")  # flushes every phase
            await asyncio.sleep(0.05)
        finally:
            for pump in pumps:
                pump.cancel()
            await lab.stop()
        return [[json.loads(t) for t in texts] for texts in received]

    per_client = _run(scenario)
    names = [f["name"] for f in per_client[0][0]["schema"]]
    t_s = names.index("t_s")
    last_times: list[set[float]] = []
    for messages in per_client:
        frames = [m for m in messages if m["type"] == "frames"]
        times = [row[t_s] for m in frames for row in m["rows"]]
        assert len(times) >= 10
        steps = [round((b - a) / 0.02) for a, b in itertools.pairwise(times)]
        assert steps == [1] * len(steps), steps  # every row, once, in order
        assert all(len(m["rows"]) <= 2 for m in frames)  # x1: a message per 40 ms at most
        last_times.append({m["rows"][-1][t_s] for m in frames[1:-1]})
    # Two phases at x1: half of the clients are sent to after one tick, half after the next.
    assert sum(not (last_times[0] & other) for other in last_times[1:]) == 2


def test_changes_are_applied_at_once_and_refusals_change_nothing() -> None:
    async def scenario() -> None:
        lab = Lab(running=True)
        await lab.start()
        try:
            before = lab.params()
            with pytest.raises(ValueError, match=r"^noise_deg: must be between 0 and 10$"):
                lab.update_params({"noise_deg": 99, "tether_density_kg_per_m": 0.4})
            assert lab.params() == before
            after = lab.update_params({"tether_density_kg_per_m": 0.4, "speed": 2})
            assert after["tether_density_kg_per_m"] == 0.4 and after["speed"] == 2.0
            assert lab.control.sim.config.tether.density_kg_per_m == 0.4  # no shadow config
            with pytest.raises(ValueError, match=r"^twin: "):
                lab.update_params({"twin": False})
        finally:
            await lab.stop()
        with pytest.raises(LabUnavailableError):
            lab.update_params({"noise_deg": 1.0})

    _run(scenario)


def test_the_loop_keeps_real_time_at_x1() -> None:
    """Timing under load: may flake on a saturated machine (then rtf is lower)."""
    async def scenario() -> dict[str, Any]:
        lab = Lab(running=True)
        await lab.start()
        try:
            await asyncio.sleep(2.5)
            return lab.state()
        finally:
            await lab.stop()

    state = _run(scenario)
    assert state["running"] and state["error"] is None
    assert 0.7 <= state["rtf"] <= 1.1, state


# -- lessons ---------------------------------------------------------------------------------------


@pytest.fixture
def short_lesson(monkeypatch: pytest.MonkeyPatch) -> lessons.Lesson:
    """The default lesson cut to 0.5 s (25 frames), registered as ``short``."""
    lesson = replace(lessons.LESSONS[lessons.DEFAULT], name="short", duration_s=0.5)
    monkeypatch.setitem(lessons.LESSONS, "short", lesson)
    monkeypatch.setattr(lessons, "NAMES", (*lessons.NAMES, "short"))
    return lesson


async def _until_done(lab: Lab) -> None:
    for _ in range(1200):  # steps, not seconds: a loaded machine runs slower
        if lab.lesson is not None and lab.lesson.state == "done":
            return
        await asyncio.sleep(0.05)
    raise AssertionError(f"the lesson did not end: {lab.lesson_current()}")


def _cli_summary(lesson: lessons.Lesson) -> dict[str, Any]:
    """What ``tetherlab run --scenario PRESET --seed S --duration D`` summarises (with the twin,
    as a lesson flies): columns are views of the run's rows."""
    config = control.live_config(lesson.preset)
    sim = Simulation(config, seed=lesson.seed)
    data = sim.run(round(lesson.duration_s / config.sample_time_s))
    columns = {name: data[:, i] for i, name in enumerate(sim.field_names)}
    return summarize_lesson(columns, config, lesson)


def test_a_fresh_lab_waits_paused_at_t0_with_the_default_lesson_ready() -> None:
    default = lessons.LESSONS[lessons.DEFAULT]
    lab = Lab()
    state = lab.hello()["state"]
    assert state["running"] is False and state["t_s"] == 0.0 and state["frames"] == 0
    assert (state["preset"], state["seed"]) == (default.preset, default.seed)
    assert state["lesson"] == {"name": default.name, "duration_s": default.duration_s,
                               "state": "ready"}
    assert state["mode"] == "live" and state["replay"] is None and state["cursor_t_s"] is None
    current = lab.lesson_current()
    assert current["state"] == "ready" and current["title"] == default.title
    assert "summary" not in current and "report_url" not in current
    # --autostart: the same flight, flying freely (no lesson to end it).
    flying = Lab(running=True)
    assert flying.state()["lesson"] is None and flying.lesson_current()["state"] == "idle"
    assert flying.state()["preset"] == default.preset


def test_a_lesson_at_x10_ends_on_its_last_step_with_the_clis_summary(
        short_lesson: lessons.Lesson) -> None:
    async def scenario() -> tuple[dict[str, Any], dict[str, Any], int, list[dict[str, Any]]]:
        lab = Lab()
        await lab.start()
        try:
            lab.update_params({"speed": 10})  # ten steps a tick: the end falls inside a tick
            started = lab.run_lesson("short")
            assert started["state"] == "running" and started["t_s"] == 0.0
            await _until_done(lab)
            return lab.state(), lab.lesson_current(), len(lab.history), lab.timeline()["marks"]
        finally:
            await lab.stop()

    state, current, frames, marks = _run(scenario)
    n = round(short_lesson.duration_s / 0.02)
    assert frames == n and not state["running"]
    assert current["t_s"] == pytest.approx(short_lesson.duration_s)
    assert state["lesson"] == {"name": "short", "duration_s": 0.5, "state": "done"}
    summary = dict(current["summary"])
    assert summary.pop("changed") is False
    assert summary == _cli_summary(short_lesson)
    assert summary["duration_s"] == pytest.approx(short_lesson.duration_s)
    assert [c["text"] for c in summary["claims"]] == [c.text for c in short_lesson.claims]
    assert current["report_url"] == "/api/lessons/current/report.html"
    assert [(m["kind"], m["t_s"]) for m in marks] == [("preset", 0.0), ("lesson", 0.0),
                                                      ("lesson", pytest.approx(0.5))]


def test_the_summary_is_computed_off_the_loop(short_lesson: lessons.Lesson,
                                              monkeypatch: pytest.MonkeyPatch) -> None:
    threads: list[int] = []
    original = lab_module._lesson_summary

    def spy(*args: Any) -> Any:
        threads.append(threading.get_ident())
        return original(*args)

    monkeypatch.setattr(lab_module, "_lesson_summary", spy)

    async def scenario() -> None:
        lab = Lab()
        await lab.start()
        try:
            lab.update_params({"speed": 10})
            lab.run_lesson("short")
            await _until_done(lab)
        finally:
            await lab.stop()

    _run(scenario)
    assert threads and threads[0] != threading.get_ident()


def test_a_parameter_change_keeps_the_lesson_marked_and_changed(
        short_lesson: lessons.Lesson) -> None:
    async def scenario() -> tuple[dict[str, Any], list[dict[str, Any]]]:
        lab = Lab()
        await lab.start()
        try:
            lab.run_lesson("short")
            lab.run_control("pause")  # no await in between: no step was taken
            assert lab.lesson_current()["state"] == "paused"
            for _ in range(5):
                lab.run_control("step")
            lab.update_params({"tether_density_kg_per_m": 0.3, "speed": 10})
            assert lab.lesson_current()["state"] == "paused"
            lab.run_control("start")
            await _until_done(lab)
            return lab.lesson_current(), lab.timeline()["marks"]
        finally:
            await lab.stop()

    current, marks = _run(scenario)
    assert current["state"] == "done" and current["changed"] is True
    assert current["summary"]["changed"] is True
    params = [m for m in marks if m["kind"] == "param"]
    assert params == [{"t_s": pytest.approx(0.1), "kind": "param",
                       "text": "tether_density_kg_per_m = 0.3"}]  # SI, speed is no parameter


def test_restarts_end_a_lesson_unless_they_restart_its_own_flight() -> None:
    async def scenario() -> None:
        lab = Lab()
        await lab.start()
        default = lessons.LESSONS[lessons.DEFAULT]
        try:
            lab.run_control("step")  # a step starts the lesson, paused
            assert lab.lesson_current()["state"] == "paused"
            assert [m["kind"] for m in lab.timeline()["marks"]] == ["preset", "lesson"]
            state = lab.run_control("reset")  # the lesson's own flight again: ready
            assert state["lesson"]["state"] == "ready" and state["t_s"] == 0.0
            assert [m["kind"] for m in lab.timeline()["marks"]] == ["reset"]
            assert lab.run_control("reset", default.seed)["lesson"]["state"] == "ready"
            assert lab.run_control("reset", default.seed + 1)["lesson"] is None  # another seed
            lab.run_lesson(default.name)
            lab.run_control("pause")
            lab.update_params({"noise_deg": 0.2})
            assert lab.run_control("reset")["lesson"] is None  # other parameters
            lab.run_lesson(default.name)
            assert lab.preset("windy-climb")["lesson"] is None
            epoch = lab.control.epoch
            with pytest.raises(ValueError, match=r"^name: must be one of "):
                lab.run_lesson("no-such-lesson")
            assert lab.control.epoch == epoch and lab.state()["preset"] == "windy-climb"
        finally:
            await lab.stop()

    _run(scenario)


def test_stepping_through_a_lesson_ends_it_on_its_last_frame(short_lesson: lessons.Lesson) -> None:
    async def scenario() -> tuple[dict[str, Any], int]:
        lab = Lab()
        await lab.start()
        try:
            lab.run_lesson("short")
            lab.run_control("pause")
            n = round(short_lesson.duration_s / 0.02)
            for _ in range(n - 1):
                lab.run_control("step")
            assert lab.lesson_current()["state"] == "paused"
            lab.run_control("step")  # the last frame of the lesson
            await _until_done(lab)
            lab.run_control("step")  # the flight goes on; the lesson stays as it ended
            return lab.lesson_current(), len(lab.history)
        finally:
            await lab.stop()

    current, frames = _run(scenario)
    assert current["state"] == "done" and frames == round(short_lesson.duration_s / 0.02) + 1
    assert current["summary"]["duration_s"] == pytest.approx(short_lesson.duration_s)
