"""The live flight's control (app/control.py) on its own: every change all or nothing, the live
server's own rules (the twin stays on, the speed's range, the seed's range, the action names),
and the epoch counting each restart."""

from __future__ import annotations

import logging
from typing import Any

import pytest

from app.control import ACTIONS, TWIN_REFUSED, Control, check_action, check_seed, live_config
from app.schemas import SEED_MAX, SPEED_MAX, SPEED_MIN
from sim_core import scenarios


def test_a_seed_is_an_integer_from_zero_to_the_maximum() -> None:
    assert check_seed(None) is None
    assert check_seed(0) == 0 and check_seed(SEED_MAX) == SEED_MAX
    for bad in (-1, SEED_MAX + 1):
        with pytest.raises(ValueError) as info:
            check_seed(bad)
        assert str(info.value) == f"seed: must be between 0 and {SEED_MAX}"
    for bad in (True, False, 1.0, "1"):
        with pytest.raises(ValueError) as info:
            check_seed(bad)
        assert str(info.value) == "seed: must be an integer"


def test_the_actions_are_start_pause_step_and_reset() -> None:
    assert ACTIONS == ("start", "pause", "step", "reset")
    for action in ACTIONS:
        assert check_action(action) == action
    for bad in ("START", "fly", "", 1, None):
        with pytest.raises(ValueError) as info:
            check_action(bad)
        assert str(info.value) == "action: must be one of start, pause, step, reset"


def test_a_new_control_flies_the_preset_with_the_twin_from_epoch_zero() -> None:
    c = Control("heavy-tether", seed=7)
    assert c.preset_name == "heavy-tether" and c.epoch == 0 and c.sim.seed == 7
    assert c.sim.config == live_config("heavy-tether") and c.sim.config.twin is True
    default = Control()
    assert default.preset_name == "paper" and default.sim.seed == 0
    assert default.sim.config == live_config("paper")


def test_changes_apply_at_once_and_speed_is_returned_not_applied() -> None:
    c = Control()
    before = c.params()
    assert c.apply({"speed": SPEED_MAX}) == SPEED_MAX and c.params() == before
    assert c.apply({"speed": 2}) == 2.0
    assert c.apply({}) is None and c.params() == before
    assert c.apply({"tether_density_kg_per_m": 0.3, "speed": SPEED_MIN}) == SPEED_MIN
    assert c.params() == {**before, "tether_density_kg_per_m": 0.3}
    assert c.apply({"twin": True}) is None and c.sim.config.twin is True


@pytest.mark.parametrize(("changes", "message"), [
    ({"twin": False}, TWIN_REFUSED),
    ({"twin": False, "tether_density_kg_per_m": 0.3}, TWIN_REFUSED),
    ({"speed": 99, "tether_density_kg_per_m": 0.3}, "speed: must be between 0.25 and 10"),
    ({"tether_density_kg_per_m": 0.3, "noise_deg": 99}, "noise_deg: must be between 0 and 10"),
    ({"tether_density_kg_per_m": 0.3, "no_such_name": 1}, "params: unknown parameter name"),
])
def test_a_refused_change_changes_nothing(changes: dict[str, Any], message: str) -> None:
    c = Control()
    before = c.params()
    with pytest.raises(ValueError) as info:
        c.apply(changes)
    assert str(info.value) == message
    assert c.params() == before


def test_a_non_object_is_refused() -> None:
    for bad in ([("speed", 1)], "speed", None):
        with pytest.raises(ValueError) as info:
            Control().apply(bad)  # type: ignore[arg-type]
        assert str(info.value) == ("params: must be a JSON object mapping parameter names to "
                                   "values")


@pytest.mark.parametrize(("error", "message"), [
    # a name that is no keyword (e.g. a lone surrogate) is an unknown name
    (TypeError("keywords must be strings"), "params: unknown parameter name"),
    # the engine's message loses an echoed value
    (ValueError("noise_deg: must be between 0 and 10, got 99"),
     "noise_deg: must be between 0 and 10"),
])
def test_the_engines_refusals_are_reworded_without_echo(monkeypatch: pytest.MonkeyPatch,
                                                        error: Exception, message: str) -> None:
    c = Control()

    def refusing(**_: Any) -> None:
        raise error

    monkeypatch.setattr(c.sim, "set_params", refusing)
    with pytest.raises(ValueError) as info:
        c.apply({"noise_deg": 99})
    assert str(info.value) == message


@pytest.mark.parametrize(("changes", "field"), [
    ({"tether_density_kg_per_m": 0.3}, "tether_density_kg_per_m"),
    ({"tether_density_kg_per_m": 0.3, "noise_deg": 1.0}, "params"),
])
def test_a_defect_in_a_check_is_a_refusal_naming_the_field_and_is_logged(
        monkeypatch: pytest.MonkeyPatch, caplog: pytest.LogCaptureFixture,
        changes: dict[str, Any], field: str) -> None:
    c = Control()

    def broken(**_: Any) -> None:
        raise ZeroDivisionError("secret 12345")

    monkeypatch.setattr(c.sim, "set_params", broken)
    with caplog.at_level(logging.ERROR, logger="app.control"), pytest.raises(ValueError) as info:
        c.apply(changes)
    assert str(info.value) == f"{field}: cannot be applied (ZeroDivisionError)"
    assert "12345" not in str(info.value)
    (record,) = [r for r in caplog.records if r.name == "app.control"]
    assert record.levelno == logging.ERROR and record.exc_info is not None
    assert "'tether_density_kg_per_m'" in record.getMessage()


def test_reset_keeps_or_replaces_the_seed_and_counts_the_epoch() -> None:
    c = Control(seed=3)
    c.sim.step()
    c.reset()
    assert c.epoch == 1 and c.sim.seed == 3 and c.sim.t_s == 0.0
    c.reset(11)
    assert c.epoch == 2 and c.sim.seed == 11
    c.reset(0)  # zero is a seed like any other, not "no seed"
    assert c.epoch == 3 and c.sim.seed == 0
    c.reset()
    assert c.epoch == 4 and c.sim.seed == 0
    with pytest.raises(ValueError, match=r"^seed: must be an integer$"):
        c.reset("4")  # type: ignore[arg-type]
    assert c.epoch == 4 and c.sim.seed == 0


def test_preset_restarts_from_the_scenario_with_the_twin() -> None:
    c = Control(seed=5)
    c.sim.step()
    old_sim = c.sim
    c.preset("windy-climb")
    assert c.sim is not old_sim and c.sim.t_s == 0.0
    assert c.preset_name == "windy-climb" and c.epoch == 1 and c.sim.seed == 5
    assert c.sim.config == live_config("windy-climb")
    c.preset("paper", seed=0)  # zero replaces the seed too
    assert c.preset_name == "paper" and c.epoch == 2 and c.sim.seed == 0
    c.preset("paper", seed=9)
    assert c.preset_name == "paper" and c.epoch == 3 and c.sim.seed == 9
    for bad_name in ("nope", "PAPER", 1):
        with pytest.raises(ValueError) as info:
            c.preset(bad_name)  # type: ignore[arg-type]
        assert str(info.value) == f"name: must be one of {', '.join(scenarios.NAMES)}"
    with pytest.raises(ValueError, match=r"^seed: must be between"):
        c.preset("paper", seed=-1)
    assert c.preset_name == "paper" and c.epoch == 3 and c.sim.seed == 9
