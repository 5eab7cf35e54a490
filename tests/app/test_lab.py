"""The lab wires pacer, hub, history and control: a reset is one new epoch, changes land between
two steps, and the wire messages keep their form."""

from __future__ import annotations

import ast
import asyncio
import itertools
import json
from collections.abc import Awaitable, Callable
from dataclasses import replace
from pathlib import Path
from typing import Any

import pytest

from app import control
from app.lab import Lab, LabUnavailableError
from sim_core import scenarios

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
