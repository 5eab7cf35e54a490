"""Parameter changes mid-run (``Simulation.set_params``): a refused change applies nothing; a
change takes effect at the next step and not before; a change undone between the same two steps
leaves the run as if nothing had happened (no state is reset, shared or perturbed by a change);
changes reach the wind and the twin; a plant switch carries the state of the plant that flew last,
in both directions."""

from __future__ import annotations

import dataclasses
import math
from typing import Any

import numpy as np
import pytest

from sim_core import Simulation, scenarios
from sim_core import params as params_module
from sim_core.params import SimConfig, apply_changes


def _cfg(**changes: object) -> SimConfig:
    return apply_changes(SimConfig(), changes)


def test_an_invalid_change_applies_nothing() -> None:
    sim = Simulation(scenarios.get("paper"), seed=1)
    sim.run(5)
    before = sim.params()
    with pytest.raises(ValueError, match=r"^noise_deg:"):
        sim.set_params(tether_density_kg_per_m=0.5, noise_deg=-1.0)
    assert sim.params() == before


def _changed_value(name: str, current: Any) -> Any:
    """A valid value different from ``current``, for every flat parameter."""
    choices = getattr(params_module, "CHOICES", {})
    if name in choices:
        return next(c for c in choices[name] if c != current)
    if isinstance(current, bool):
        return not current
    lo, hi = params_module.RANGES[name]
    value = current + 0.1 * (hi - lo) if current + 0.1 * (hi - lo) <= hi else current - 0.1 * (hi - lo)
    return round(value) if isinstance(current, int) else value


def _mid_run_names() -> list[str]:
    sim = Simulation(scenarios.get("nonlinear-climb"))
    return sorted(n for n in sim.params() if n != "wind_dir_deg")


@pytest.mark.parametrize("name", _mid_run_names())
def test_a_change_undone_between_two_steps_changes_nothing(name: str) -> None:
    config = apply_changes(scenarios.get("nonlinear-climb"),
                           {"turbulence": "light", "gust_amplitude_mps": 2.0, "gust_start_s": 0.1,
                            "omega_max_radps": 2000.0})
    ref = Simulation(config, seed=3)
    sim = Simulation(config, seed=3)
    a = ref.run(12)
    b = sim.run(12)
    np.testing.assert_array_equal(a, b)
    original = sim.params()[name]
    try:
        sim.set_params(**{name: _changed_value(name, original)})
    except ValueError as exc:  # a cross-field rule refused this value: nothing changed
        assert str(exc).startswith(f"{name}:")
    sim.set_params(**{name: original})
    assert sim.params() == ref.params()
    np.testing.assert_allclose(sim.run(15), ref.run(15), rtol=1e-9, atol=1e-12)


def test_a_change_takes_effect_at_the_next_step_and_not_before() -> None:
    config = scenarios.get("paper")
    ref, sim = Simulation(config, seed=2), Simulation(config, seed=2)
    np.testing.assert_array_equal(sim.run(20), ref.run(20))
    sim.set_params(tether_density_kg_per_m=0.4)
    ref_row, row = ref.step(), sim.step()
    assert row["t_s"] == ref_row["t_s"]
    assert row["tether_density_kg_per_m"] == 0.4 and ref_row["tether_density_kg_per_m"] == 0.2
    assert row["mass_kg"] > ref_row["mass_kg"]


def test_changes_reach_the_wind_and_the_twin() -> None:
    sim = Simulation(_cfg(twin=True, turbulence="none", gust_amplitude_mps=0.0), seed=2)
    sim.run(5)
    sim.set_params(wind_speed_mps=6.0)
    frame = sim.step()
    speed = math.hypot(frame["wind_x_mps"], frame["wind_y_mps"])
    assert speed == pytest.approx(6.0, rel=1e-9)
    sim.set_params(twin=False)
    assert sim.twin is None and "twin_roll" not in sim.step()
    sim.set_params(twin=True)
    assert sim.twin is not None and "twin_roll" in sim.step()


@pytest.mark.parametrize("first", ["linear", "nonlinear"])
def test_a_plant_switch_after_flying_on_the_other_plant_is_continuous(first: str) -> None:
    """Each switch carries the state of the plant that flew last, in both directions."""
    other = "nonlinear" if first == "linear" else "linear"
    sim = Simulation(dataclasses.replace(scenarios.get("nonlinear-climb"), plant=first), seed=0)
    sim.run(150)
    for plant in (other, first, other):
        sim.run(100)  # on the plant in use: the state moves on
        before = sim.flight.outputs().copy()
        sim.set_params(plant=plant)
        np.testing.assert_allclose(sim.flight.outputs(), before, rtol=1e-9, atol=1e-12)
    assert np.all(np.isfinite(sim.run(50)))
