"""The engine's public edges, as a caller meets them: PlackettRLS's arguments (any number type in,
float estimates out, the documented p0 domain), the errors of parameter changes (each names its
field and lists what is allowed), the ceiling notice at the exact limit, and the telemetry schema's
defaults (the twin included, labelled "fixed gain", with the flight's units)."""

from __future__ import annotations

import numpy as np
import pytest

from sim_core import SimConfig, Simulation
from sim_core.estimator import PlackettRLS
from sim_core.params import ESTIMATORS, PLANTS, apply_changes, climb_limit_m
from sim_core.telemetry import FLIGHT_FIELDS, TWIN_PREFIX, field_names, schema


def _samples(n: int) -> tuple[np.ndarray, np.ndarray]:
    rng = np.random.default_rng(11)
    X = rng.integers(-5, 6, size=(n, 3))
    return X, X @ np.array([0.5, -1.25, 2.0])


def test_rls_takes_integer_estimates_and_regressors_as_floats() -> None:
    """theta0 and x given as integers (lists or arrays) fly exactly as their float values: the
    estimate is a float vector from the start, never truncated by an in-place update."""
    X, Y = _samples(60)
    ref = PlackettRLS(3, theta0=[1.0, 0.0, -2.0], forgetting=0.98)
    for theta0, as_input in (([1, 0, -2], list), (np.array([1, 0, -2]), np.asarray)):
        rls = PlackettRLS(3, theta0=theta0, forgetting=0.98)
        assert rls.theta.dtype == np.float64
        fresh = PlackettRLS(3, theta0=[1.0, 0.0, -2.0], forgetting=0.98)
        for x, y in zip(X, Y, strict=True):
            rls.update(as_input([int(v) for v in x]), float(y))
            fresh.update(x.astype(float), float(y))
        np.testing.assert_array_equal(rls.theta, fresh.theta)
        np.testing.assert_array_equal(rls.P, fresh.P)
    for x, y in zip(X, Y, strict=True):
        ref.update(x.astype(np.float32), float(y))  # exactly representable: the same numbers
    np.testing.assert_array_equal(ref.theta, fresh.theta)
    np.testing.assert_allclose(ref.theta, [0.5, -1.25, 2.0], atol=1e-6)


def test_rls_p0_domain_and_size() -> None:
    """Any positive p0 is an initial covariance, small ones included; n_params is what was asked."""
    for p0 in (1e-6, 0.5, 1.0, 1e6):
        rls = PlackettRLS(4, p0=p0)
        np.testing.assert_array_equal(rls.P, p0 * np.eye(4))
        assert rls.n_params == 4 and rls.trace_max == 4 * p0
    for p0 in (0.0, -1.0, float("nan")):
        with pytest.raises(ValueError, match=r"^p0: must be positive$"):
            PlackettRLS(4, p0=p0)


@pytest.mark.parametrize(("name", "choices"), [("plant", PLANTS), ("estimator", ESTIMATORS)])
def test_a_refused_choice_lists_every_allowed_value(name: str, choices: tuple[str, ...]) -> None:
    with pytest.raises(ValueError) as err:
        apply_changes(SimConfig(), {name: "no-such-choice"})
    assert str(err.value) == f"{name}: must be one of {', '.join(choices)}"


@pytest.mark.parametrize("value", ["north", None, [1.0], True])
def test_a_degree_alias_that_is_no_number_is_refused_by_its_own_name(value: object) -> None:
    with pytest.raises(ValueError, match=r"^wind_dir_deg: must be a number$"):
        apply_changes(SimConfig(), {"wind_dir_deg": value})


def test_the_ceiling_notice_starts_just_above_the_limit() -> None:
    """A target exactly at the climb limit can be reached (hover at omega_max): no notice; the
    next float above it cannot."""
    cfg = apply_changes(SimConfig(), {"tether_density_kg_per_m": 2.0})
    h_max = climb_limit_m(cfg)
    assert 0.0 < h_max < 100.0
    at = Simulation(apply_changes(cfg, {"alt_target_m": h_max}), seed=0)
    assert at.notices() == []
    above = Simulation(apply_changes(cfg, {"alt_target_m": float(np.nextafter(h_max, 200.0))}),
                       seed=0)
    assert len(above.notices()) == 1 and above.notices()[0].startswith(
        f"cannot climb above h = {h_max:.1f} m")


def test_the_schema_defaults_to_the_twin_flying_fixed_gain_with_the_flights_units() -> None:
    full = schema()
    assert full == schema(twin=True, twin_label="fixed gain")
    assert field_names() == field_names(twin=True) == tuple(f.name for f in full)
    twin = {f.name: f for f in full if f.name.startswith(TWIN_PREFIX)}
    assert len(twin) == len(FLIGHT_FIELDS)
    for f in FLIGHT_FIELDS:
        t = twin[TWIN_PREFIX + f.name]
        assert t.unit == f.unit
        assert t.meaning == f"twin (fixed gain): {f.meaning}"
    assert len(schema(twin=False)) == 1 + len(FLIGHT_FIELDS)
