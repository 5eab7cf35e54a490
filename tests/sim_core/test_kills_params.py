"""Parameters at their edges and changed mid-run; the twin switched on mid-run; the RLS bound.

* every numeric range's limits are accepted and the values just outside (``np.nextafter``) are
  refused with a ``ValueError`` that starts with the field's name; the cases are read at test time
  from ``sim_core.params.RANGES`` (name -> (lo, hi)), so they follow the table;
* a parameter changed and changed back between the same two steps leaves the run exactly as if
  nothing had happened (no state is reset, shared or perturbed by a change);
* ``set_params(twin=True)`` mid-run gives a twin that flies exactly like a fresh reference flight
  that was switched to fixed gain at that step, and leaves the adaptive flight untouched;
* ``PlackettRLS`` with forgetting keeps trace(P) within its bound on collinear data.
"""

from __future__ import annotations

import math
from typing import Any

import numpy as np
import pytest

import sim_core.params as params_module
from sim_core import PlackettRLS, Simulation, scenarios
from sim_core.params import SimConfig, apply_changes


def _ranges() -> dict[str, tuple[float, float]]:
    """The public range table, read when the test runs."""
    return dict(params_module.RANGES)


def _permissive_base() -> SimConfig:
    """A valid config with room for every single-field edge (strong motors, light vehicle)."""
    return apply_changes(SimConfig(), {"omega_max_radps": 5000.0})


def _outcome(config: SimConfig, name: str, value: float) -> str:
    try:
        apply_changes(config, {name: value})
    except ValueError as exc:
        assert str(exc).startswith(f"{name}:"), str(exc)
        return "refused"
    return "accepted"


@pytest.mark.parametrize("name", sorted(_ranges()))
def test_range_limits_are_accepted_and_values_just_outside_refused(name: str) -> None:
    lo, hi = _ranges()[name]
    base = _permissive_base()
    for edge, outward in ((lo, -math.inf), (hi, math.inf)):
        outside = float(np.nextafter(edge, outward))
        with pytest.raises(ValueError) as info:
            apply_changes(base, {name: outside})
        assert str(info.value).startswith(f"{name}:"), str(info.value)
        inside = float(np.nextafter(edge, -outward))
        got = _outcome(base, name, edge)
        if got == "refused":
            # Only a cross-field rule may refuse a limit, and then it refuses its neighbour too
            # (omega_max_radps = 100 rad/s cannot hover any mass the table allows).
            assert _outcome(base, name, inside) == "refused", name
            with pytest.raises(ValueError) as refusal:
                apply_changes(base, {name: edge})
            assert "between" not in str(refusal.value), str(refusal.value)
        else:
            new = apply_changes(base, {name: edge})
            assert Simulation(base).set_params(**{name: edge}) == new
            assert new != base or edge == _flat(base)[name]
            assert _flat(new)[name] == edge


def _flat(config: SimConfig) -> dict[str, Any]:
    return params_module.flat_params(config)


def test_every_range_has_at_least_one_reachable_limit() -> None:
    base = _permissive_base()
    for name, (lo, hi) in _ranges().items():
        assert lo < hi, name
        assert "accepted" in (_outcome(base, name, lo), _outcome(base, name, hi)), name


@pytest.mark.parametrize("bad", [math.nan, math.inf, -math.inf, "1.0", None, True])
def test_non_numbers_are_refused_naming_the_field(bad: Any) -> None:
    for name in sorted(_ranges()):
        with pytest.raises(ValueError) as info:
            apply_changes(SimConfig(), {name: bad})
        assert str(info.value).startswith(f"{name}:")


def test_integer_fields_refuse_fractions_and_keep_integers() -> None:
    new = apply_changes(SimConfig(), {"physics_substeps": 3.0})
    assert new.physics_substeps == 3 and isinstance(new.physics_substeps, int)
    with pytest.raises(ValueError, match=r"^physics_substeps:"):
        apply_changes(SimConfig(), {"physics_substeps": 2.5})


def test_an_invalid_change_applies_nothing() -> None:
    sim = Simulation(scenarios.get("paper"), seed=1)
    sim.run(5)
    before = sim.params()
    with pytest.raises(ValueError, match=r"^noise_deg:"):
        sim.set_params(tether_density_kg_per_m=0.5, noise_deg=-1.0)
    assert sim.params() == before


# -- changes mid-run ------------------------------------------------------------------------------
def _changed_value(name: str, current: Any) -> Any:
    """A valid value different from ``current``, for every flat parameter."""
    choices = getattr(params_module, "CHOICES", {})
    if name in choices:
        return next(c for c in choices[name] if c != current)
    if isinstance(current, bool):
        return not current
    lo, hi = _ranges()[name]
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


# -- the twin, switched on mid-run ----------------------------------------------------------------
def _columns(sim: Simulation, rows: np.ndarray, prefix: str = "") -> dict[str, np.ndarray]:
    names = sim.field_names
    return {n[len(prefix):]: rows[:, i] for i, n in enumerate(names)
            if n.startswith(prefix) and (prefix or not n.startswith("twin_"))}


@pytest.mark.parametrize("preset", ["paper", "nonlinear-climb"])
def test_twin_switched_on_mid_run_flies_like_a_fresh_fixed_gain_reference(preset: str) -> None:
    config = apply_changes(scenarios.get(preset), {"twin": False})
    n_before, n_after = 150, 120
    sim = Simulation(config, seed=4)  # the twin comes on mid-run
    solo = Simulation(config, seed=4)  # never has a twin
    ref = Simulation(config, seed=4)  # switched to fixed gain where the twin comes on
    for s in (sim, solo, ref):
        s.run(n_before)
    sim.set_params(twin=True)
    ref.set_params(adaptive=False)
    assert "twin_roll" in sim.field_names
    rows = sim.run(n_after)
    flight = _columns(sim, rows)
    twin = _columns(sim, rows, "twin_")
    solo_cols = _columns(solo, solo.run(n_after))
    ref_cols = _columns(ref, ref.run(n_after))
    # The adaptive flight does not notice the twin at all ...
    for name, col in solo_cols.items():
        np.testing.assert_array_equal(flight[name], col, err_msg=name)
    # ... and the twin is the fixed-gain reference, frame by frame.
    assert set(twin) <= set(ref_cols)
    for name, col in twin.items():
        np.testing.assert_allclose(col, ref_cols[name], rtol=1e-12, atol=1e-12, err_msg=name)
    # Fixed gain: M is the model value, and differs from the adaptive flight's.
    assert np.all(twin["M_roll"] == twin["M_roll"][0])
    assert not np.array_equal(twin["roll"], flight["roll"])


def test_twin_changes_mid_run_follow_the_reference_too() -> None:
    config = apply_changes(scenarios.get("paper"), {"twin": False})
    sim, ref = Simulation(config, seed=6), Simulation(config, seed=6)
    sim.run(100)
    ref.run(100)
    sim.set_params(twin=True)
    ref.set_params(adaptive=False)
    sim.run(30)
    ref.run(30)
    for s in (sim, ref):
        s.set_params(tether_density_kg_per_m=0.4, Kp=70.0)
    rows = sim.run(60)
    twin = _columns(sim, rows, "twin_")
    ref_cols = _columns(ref, ref.run(60))
    for name, col in twin.items():
        np.testing.assert_allclose(col, ref_cols[name], rtol=1e-12, atol=1e-12, err_msg=name)
    # Off again: no twin columns, and on again starts from the flight's state once more.
    sim.set_params(twin=False)
    assert not any(n.startswith("twin_") for n in sim.field_names)
    assert len(sim.step()) == len(sim.field_names)


# -- the covariance bound, through the public estimator class --------------------------------------
@pytest.mark.parametrize("forgetting", [0.9, 0.98])
@pytest.mark.parametrize("trace_max", [1e3, 1e8])
def test_rls_trace_bound_holds_on_collinear_data(forgetting: float, trace_max: float) -> None:
    rng = np.random.default_rng(12)
    rls = PlackettRLS(4, p0=10.0, forgetting=forgetting, trace_max=trace_max)
    direction = np.array([1.0, 1.0, 0.5, 0.5])
    for _ in range(3000):
        x = direction * rng.uniform(0.5, 1.5)  # every regressor on one line
        rls.update(x, float(x @ [2.0, -1.0, 0.1, 0.1]))
        tr = float(np.trace(rls.P))
        assert np.isfinite(tr) and tr <= trace_max * (1 + 1e-9)
        assert np.all(np.isfinite(rls.theta))
    # Without excitation the unexcited directions do grow up to the bound.
    assert float(np.trace(rls.P)) > 0.5 * trace_max
    np.testing.assert_allclose(rls.P, rls.P.T, rtol=1e-9, atol=1e-9 * trace_max)
    assert np.min(np.linalg.eigvalsh(rls.P)) > -1e-9 * trace_max
    # The excited direction is still identified exactly.
    assert float(direction @ rls.theta) == pytest.approx(direction @ [2.0, -1.0, 0.1, 0.1],
                                                         rel=1e-6)


def test_rls_default_bound_is_n_p0() -> None:
    rls = PlackettRLS(4, p0=5.0, forgetting=0.9)
    x = np.array([1.0, 1.0, 1.0, 1.0])
    for _ in range(500):
        rls.update(x, 1.0)
        assert float(np.trace(rls.P)) <= 4 * 5.0 * (1 + 1e-9)


def test_a_config_with_a_non_positive_sample_time_is_refused_naming_the_field() -> None:
    from dataclasses import replace

    for T in (0.0, -0.02):
        with pytest.raises(ValueError, match=r"^sample_time_s: must be positive$"):
            params_module.validate(replace(SimConfig(), sample_time_s=T))
