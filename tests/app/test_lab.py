"""The lab wires pacer, hub, history and control: a reset is one new epoch, changes land between
two steps, and the wire messages keep their form."""

from __future__ import annotations

import ast
import asyncio
import json
from pathlib import Path
from typing import Any

import pytest

from app.lab import Lab, LabUnavailableError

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


def test_frames_messages_carry_epoch_fields_and_rows() -> None:
    async def scenario() -> list[dict[str, Any]]:
        lab = Lab(running=False)
        await lab.start()
        sent: list[str] = []

        async def send(text: str) -> None:
            sent.append(text)

        client = lab.connect(send, hello_extra={"access": {"control": True}})
        pump = asyncio.create_task(client.pump())
        try:
            lab.run_control("step")
            lab.run_control("reset")
            lab.run_control("step")
            await asyncio.sleep(0.05)
        finally:
            pump.cancel()
            await lab.stop()
        return [json.loads(t) for t in sent]

    messages = _run(scenario)
    assert messages[0]["type"] == "hello" and messages[0]["access"] == {"control": True}
    assert messages[0]["state"]["clients"] == 1
    frames = [m for m in messages if m["type"] == "frames"]
    assert [m["epoch"] for m in frames] == [0, 1]
    for m in frames:
        assert m["fields"][0] == "t_s" and len(m["rows"][0]) == len(m["fields"])
    assert frames[1]["rows"][0][0] == 0.0  # the new epoch starts at t = 0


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
