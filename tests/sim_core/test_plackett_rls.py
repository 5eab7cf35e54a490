"""The paper's estimator, Plackett RLS, as the class a caller meets (``PlackettRLS``) and as the
function under it (``rls_update``): its argument checks (each naming its argument), its starting
state, what a frozen or a non-finite sample does, copies that never alias its state, and the
covariance bound (trace(P) <= n p0 by default) on collinear data under forgetting.
"""

from __future__ import annotations

import math

import numpy as np
import pytest

from sim_core.estimator import PlackettRLS, rls_update


@pytest.mark.parametrize(("kwargs", "message"), [
    ({"n_params": 0}, "n_params: must be at least 1"),
    ({"n_params": 4, "forgetting": 0.0}, "forgetting: must be in (0, 1]"),
    ({"n_params": 4, "forgetting": math.nextafter(1.0, 2.0)}, "forgetting: must be in (0, 1]"),
    ({"n_params": 4, "p0": 0.0}, "p0: must be positive"),
    ({"n_params": 4, "p0": -1.0}, "p0: must be positive"),
    ({"n_params": 4, "p0": math.nan}, "p0: must be positive"),
    ({"n_params": 4, "theta0": np.zeros(3)}, "theta0: must have shape (4,)"),
])
def test_bad_arguments_are_refused_by_name(kwargs: dict, message: str) -> None:
    n = kwargs.pop("n_params")
    with pytest.raises(ValueError) as info:
        PlackettRLS(n, **kwargs)
    assert str(info.value) == message


@pytest.mark.parametrize("p0", [1e-6, 0.5, 1.0, 1e6])
def test_any_positive_p0_is_the_initial_covariance(p0: float) -> None:
    rls = PlackettRLS(4, p0=p0)
    np.testing.assert_array_equal(rls.P, p0 * np.eye(4))
    assert rls.n_params == 4 and rls.trace_max == 4 * p0


def test_the_starting_state() -> None:
    assert np.array_equal(PlackettRLS(3).P, 1e6 * np.eye(3))  # the paper's "large" P0
    one = PlackettRLS(1, forgetting=1e-3)
    assert one.theta.shape == (1,) and one.forgetting == 1e-3
    rls = PlackettRLS(4, p0=50.0)
    assert np.array_equal(rls.P, 50.0 * np.eye(4)) and rls.trace_max == 200.0
    assert np.array_equal(rls.theta, np.zeros(4)) and np.array_equal(rls.gain, np.zeros(4))
    assert (rls.residual, rls.n_updates, rls.n_rejected, rls.n_frozen) == (0.0, 0, 0, 0)
    assert PlackettRLS(4, p0=50.0, trace_max=7.0).trace_max == 7.0
    theta0 = np.array([1.0, 2.0, 3.0, 4.0])
    seeded = PlackettRLS(4, theta0=theta0)
    theta0[0] = 99.0
    assert np.array_equal(seeded.theta, [1.0, 2.0, 3.0, 4.0])


def test_a_frozen_sample_is_measured_but_not_learned() -> None:
    rls = PlackettRLS(4, theta0=np.array([0.5, -0.25, 2.0, 0.5]))
    P = rls.P.copy()
    out = rls.update([1.0, 2.0, 3.0, 4.0], 10.0, frozen=True)
    assert rls.residual == 10.0 - (0.5 - 0.5 + 6.0 + 2.0)
    assert (rls.n_frozen, rls.n_updates, rls.n_rejected) == (1, 0, 0)
    assert np.array_equal(rls.P, P) and np.array_equal(out, rls.theta)
    out[0] = 99.0
    assert rls.theta[0] == 0.5


def test_counts_accumulate_per_kind_of_sample() -> None:
    rls = PlackettRLS(2, p0=1e3)
    rls.update([1.0, 0.0], 1.0, frozen=True)
    rls.update([1.0, 0.0], 1.0, frozen=True)
    rls.update([math.nan, 0.0], 1.0)
    rls.update([1.0, 0.0], 1.0)
    rls.update([0.0, 1.0], 1.0)
    assert (rls.n_frozen, rls.n_rejected, rls.n_updates) == (2, 1, 2)


def test_an_update_returns_a_copy_and_counts_whatever_the_input_type() -> None:
    rls = PlackettRLS(2, p0=1e3)
    for x, y in (([1, 0], 2), (np.array([0, 1]), 3), (np.array([1.0, 1.0], dtype=np.float32), 5)):
        out = rls.update(x, y)
        out[:] = -1.0
        assert not np.array_equal(rls.theta, out)
    assert rls.n_updates == 3 and rls.n_rejected == 0
    np.testing.assert_allclose(rls.theta, [2.0, 3.0], atol=1e-2)
    assert rls.residual == pytest.approx(5.0 - rls.theta.sum(), abs=1e-2)


# -- the covariance bound ---------------------------------------------------------------------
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


# -- rls_update --------------------------------------------------------------------------------
def test_rls_update_defaults_to_the_papers_algorithm_for_any_number_of_parameters() -> None:
    """No forgetting and no bound by default; nine parameters as well as four: batch least
    squares (plus the prior) after enough samples."""
    rng = np.random.default_rng(12)
    n = 9
    X = rng.standard_normal((60, n))
    y = X @ np.arange(1.0, n + 1.0) + 0.01 * rng.standard_normal(60)
    theta, P = np.zeros(n), 1e6 * np.eye(n)
    for x, yk in zip(X, y, strict=True):
        theta, P, _, _, accepted = rls_update(theta, P, x, float(yk))
        assert accepted
    ref_theta, ref_P = np.zeros(n), 1e6 * np.eye(n)
    for x, yk in zip(X, y, strict=True):
        ref_theta, ref_P, _, _, _ = rls_update(ref_theta, ref_P, x, float(yk), forgetting=1.0,
                                               trace_max=math.inf)
    assert np.array_equal(theta, ref_theta) and np.array_equal(P, ref_P)
    theta_ls, *_ = np.linalg.lstsq(X, y, rcond=None)
    np.testing.assert_allclose(theta, theta_ls, rtol=1e-6, atol=1e-6)


def test_rls_update_refuses_a_non_finite_result_and_keeps_the_old_estimate() -> None:
    theta, P = np.array([1.0, 2.0]), 10.0 * np.eye(2)
    x = np.array([1.0, 1.0])
    # An infinite measurement: theta would be infinite, P stays finite.
    new_theta, new_P, gain, residual, accepted = rls_update(theta, P, x, math.inf)
    assert accepted is False and new_theta is theta and new_P is P
    assert residual == math.inf and np.all(np.isfinite(gain)) and gain.shape == (2,)
    ok = rls_update(theta, P, x, 4.0)
    assert ok[4] is True and ok[3] == 1.0


def test_rls_update_bounds_a_small_trace_too() -> None:
    """The windup bound applies whatever the size of P: a trace of 0.4 bounded to 0.01."""
    theta, P = np.zeros(4), 0.1 * np.eye(4)
    x = np.array([1.0, 0.0, 0.0, 0.0])
    _, new_P, _, _, accepted = rls_update(theta, P, x, 1.0, forgetting=0.9, trace_max=0.01)
    assert accepted and np.trace(new_P) == pytest.approx(0.01, rel=1e-12)
