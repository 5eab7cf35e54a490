"""The live simulation is the engine: its flight and twin, a batch of two of the compiled engine,
fly as the plain Python reference (``reference_sim.ReferenceSimulation``) does.

Within :data:`TOLERANCE` of each field's range, frame by frame, for every preset, across every
kind of mid-run change a student can make (estimator method, structure, prefilter, window, plant
switch both ways, the twin on, off and on again, its control, wind, turbulence, noise, dither,
vehicle, tether, gains), across random sequences of changes drawn from the parameter
declarations, and over a simulated hour.
"""

from __future__ import annotations

import re

import numpy as np
import pytest
from reference_sim import ReferenceSimulation

from sim_core import Simulation, scenarios
from sim_core.params import SPEC, SimConfig, apply_changes

#: How far a frame's field may stray from the reference, as a fraction of the field's range over
#: the flight. The engine and the reference compute the same maths, but the compiled code may
#: order, fuse or inline operations differently, so they may part in the last bits; over the
#: presets' flights they stay within about 1e-15 of the range (the altitude estimates of the
#: nonlinear plant, poorly excited, amplify a last-bit difference the most). A lost term or a
#: flipped sign moves a field by 1e-3 of its range or (far) more: the margin is six orders.
TOLERANCE = 1e-9


def _assert_same(live: np.ndarray, ref: np.ndarray, names: tuple[str, ...], what: str) -> None:
    """Every field within TOLERANCE of its range, NaN wherever the other is NaN."""
    assert live.shape == ref.shape, what
    live, ref = np.asarray(live, dtype=float), np.asarray(ref, dtype=float)
    nan = np.isnan(live) | np.isnan(ref)
    with np.errstate(invalid="ignore"):
        scale = np.nanmax(np.where(np.isfinite(ref), np.abs(ref), np.nan), axis=0,
                          initial=0.0)
    close = np.abs(live - ref) <= TOLERANCE * np.maximum(scale, 1e-300)
    same = np.where(nan, np.isnan(live) & np.isnan(ref), close | (live == ref))
    if not same.all():
        k, j = np.argwhere(~same)[0]
        pytest.fail(f"{what}: step {k}, {names[j]}: live {live[k, j]!r}, reference {ref[k, j]!r}")


def _pair(config: SimConfig, seed: int) -> tuple[Simulation, ReferenceSimulation]:
    return Simulation(config, seed=seed), ReferenceSimulation(config, seed=seed)


@pytest.mark.parametrize("name", scenarios.NAMES)
def test_every_preset_flies_as_the_reference(name: str) -> None:
    config = apply_changes(scenarios.get(name), {"twin": True})
    live, ref = _pair(config, 11)
    # The cable in moderate turbulence amplifies the last-bit differences of the compiled code
    # (the engine inlines the cable's step, the reference calls it), from 1e-16 at step 324 to
    # 3e-10 of a field's range by step 1000 and past TOLERANCE by step 1250: its preset is held
    # to the reference over its first 800 steps. The straight tether's presets agree to 1e-15
    # over 2000.
    steps = 800 if config.tether.model == "cable" else 2000
    _assert_same(live.run(steps), ref.run(steps), live.field_names, name)


#: One change of every kind, applied in turn with 150 steps between them.
SCRIPT: tuple[dict[str, object], ...] = (
    {"estimator": "kalman"}, {"model_structure": "known-a"}, {"estimator": "efra"},
    {"prefilter_radps": 10.0}, {"estimator": "window", "window_length": 30},
    {"window_length": 60}, {"estimator": "nlms"}, {"nlms_step": 0.3},
    {"model_structure": "arx4", "estimator": "rls"}, {"plant": "nonlinear"}, {"twin": True},
    {"twin_control": "adaptive", "twin_estimator": "kalman"},
    {"turbulence": "moderate", "wind_speed_mps": 4.0}, {"noise_deg": 0.2},
    {"tether_density_kg_per_m": 1.5}, {"plant": "linear"}, {"twin": False},
    {"estimator": "window", "window_length": 90}, {"twin": True}, {"Kp": 30.0},
    {"mass0_kg": 1.2}, {"dither_amp_rad": 0.01}, {"turbulence": "none"},
    {"estimator": "forgetting", "prefilter_radps": 0.0}, {"twin_control": "fixed"},
    {"adaptive": False}, {"adaptive": True, "gain_source": "b1"},
    {"plant": "nonlinear", "tether_model": "cable", "wind_speed_mps": 6.0},
    {"tether_nodes": 6, "turbulence": "light"}, {"motor_tau_s": 0.04},
    {"tether_model": "straight"}, {"plant": "linear"},
)


@pytest.mark.parametrize("base", ["paper", "nonlinear-climb"])
def test_every_kind_of_mid_run_change_carries_over_as_in_the_reference(base: str) -> None:
    live, ref = _pair(scenarios.get(base), 7)
    for change in SCRIPT:
        live.set_params(**change)
        ref.set_params(**change)
        _assert_same(live.run(150), ref.run(150), live.field_names, f"{base} after {change}")


def test_changes_made_and_undone_between_two_steps_change_nothing() -> None:
    paper = scenarios.get("paper")
    live, ref = _pair(paper, 3)
    untouched = Simulation(paper, seed=3)
    for sim in (live, ref, untouched):
        sim.run(200)
    for sim in (live, ref):
        sim.set_params(estimator="kalman", prefilter_radps=3.0)
        sim.set_params(estimator="forgetting", prefilter_radps=paper.estimator.prefilter_radps)
    frames = live.run(300)
    _assert_same(frames, ref.run(300), live.field_names, "undone")
    _assert_same(frames, untouched.run(300), live.field_names, "undone against untouched")


def _random_change(rng: np.random.Generator) -> dict[str, object]:
    """One to three flat parameters set to random values from their declarations; one change in
    eight puts a number past its range."""
    names = list(SPEC)
    out: dict[str, object] = {}
    for name in rng.choice(names, size=int(rng.integers(1, 4)), replace=False):
        spec = SPEC[str(name)]
        if spec.kind == "boolean":
            out[spec.name] = bool(rng.integers(2))
        elif spec.kind == "choice":
            out[spec.name] = str(rng.choice(spec.choices))
        else:
            lo, hi = float(spec.lo), float(spec.hi)
            v = lo + (hi - lo) * float(rng.random()) ** 2  # most draws near the low end
            out[spec.name] = round(v) if spec.kind == "integer" else v
            if rng.random() < 0.125:
                out[spec.name] = hi + abs(hi) + 1.0
    return out


@pytest.mark.parametrize("episode", range(6))
def test_random_sequences_of_changes_fly_as_the_reference(episode: int) -> None:
    rng = np.random.default_rng(1000 + episode)
    live, ref = _pair(apply_changes(scenarios.get("paper"), {"twin": True}), episode)
    applied = refused = 0
    for _ in range(25):
        change = _random_change(rng)
        try:
            ref.set_params(**change)
        except ValueError as err:  # refused (nothing changed): the engine must refuse it alike
            with pytest.raises(ValueError, match=re.escape(str(err).split(":")[0])):
                live.set_params(**change)
            refused += 1
        else:
            live.set_params(**change)
            applied += 1
        n = int(rng.integers(1, 120))
        _assert_same(live.run(n), ref.run(n), live.field_names, f"episode {episode}, {change}")
    assert applied >= 10 and refused >= 1


def test_a_reset_after_the_twin_was_switched_on_and_off_starts_afresh() -> None:
    live, ref = _pair(scenarios.get("nonlinear-climb"), 4)
    for change in ({"twin": True}, {"plant": "linear"}, {"twin": False}, {"twin": True}):
        for sim in (live, ref):
            sim.set_params(**change)
            sim.run(100)
    live.reset(2)
    ref.reset(2)
    _assert_same(live.run(400), ref.run(400), live.field_names, "after reset")


def test_a_diverged_flight_switched_to_the_other_plant_stays_diverged() -> None:
    # A diverged flight has no attitude to carry to the other plant (the trigonometry of inf
    # raises): the switch leaves it diverged, and its twin, switched on with it, copies that.
    live, ref = _pair(scenarios.get("paper"), 8)
    for sim in (live, ref):
        sim.run(50)
        sim.flight.y[1] = np.inf
        sim.set_params(plant="nonlinear", twin=True)
    frames = live.run(20)
    _assert_same(frames, ref.run(20), live.field_names, "diverged switch")
    assert np.isnan(frames[:, live.field_names.index("twin_roll")]).all()


def test_a_change_that_fails_half_way_changes_nothing(monkeypatch: pytest.MonkeyPatch) -> None:
    paper = scenarios.get("paper")
    live, untouched = Simulation(paper, seed=6), Simulation(paper, seed=6)
    live.run(100)
    untouched.run(100)
    configure = Simulation._configure

    def failing(self: Simulation, r: int, config: SimConfig) -> None:
        if r == 1:  # after the flight's own rows and the twin's copy were made
            raise RuntimeError("injected")
        configure(self, r, config)

    monkeypatch.setattr(Simulation, "_configure", failing)
    with pytest.raises(RuntimeError, match="injected"):
        live.set_params(twin=True, estimator="kalman", plant="nonlinear", noise_deg=0.5)
    monkeypatch.undo()
    assert live.config == paper and live.twin is None
    _assert_same(live.run(200), untouched.run(200), live.field_names, "after the failed change")


def test_a_reset_starts_both_flights_afresh() -> None:
    config = apply_changes(scenarios.get("windy-climb"), {"twin": True})
    live, ref = _pair(config, 1)
    live.run(300)
    ref.run(300)
    live.set_params(estimator="kalman")
    ref.set_params(estimator="kalman")
    live.reset(9)
    ref.reset(9)
    _assert_same(live.run(500), ref.run(500), live.field_names, "after reset")


def test_a_simulated_hour_of_the_paper_lesson_is_the_references_hour() -> None:
    # The length of a class hour: 180,000 steps of the flight and its twin on the live engine.
    # The reference takes about 0.4 ms a step, so it checks the first 500 steps and those after
    # 10 minutes; the hour's frames must all be finite, P positive definite at its end.
    config = apply_changes(scenarios.get("paper"), {"twin": True, "twin_control": "adaptive",
                                                    "twin_model_structure": "known-a"})
    live = Simulation(config, seed=5)
    kept: dict[int, list[list[float]]] = {0: [], 30_000: []}
    finite = True
    for k in range(180_000):
        row = live.step_row()
        finite = finite and np.isfinite(row).all()
        for start, rows in kept.items():
            if start <= k < start + 500:
                rows.append(row)
    assert finite
    for flight in (live.flight, live.twin):
        assert flight is not None and (np.linalg.eigvalsh(flight.P) > 0).all()
    ref = ReferenceSimulation(config, seed=5)
    _assert_same(np.array(kept[0]), ref.run(500), live.field_names, "first 500 steps")
    ref.run(30_000 - 500)
    _assert_same(np.array(kept[30_000]), ref.run(500), live.field_names, "after 10 min")
