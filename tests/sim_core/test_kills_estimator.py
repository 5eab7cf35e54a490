"""The one-channel estimator and the prefilter at their edges: PlackettRLS's argument checks
(each naming its argument), its starting state, what a frozen sample does, and copies that never
alias its state; the prefilter as the pre-warped bilinear Butterworth (-3 dB exactly at the
cut-off, unit DC gain), started in steady state and equal to its difference equation."""

from __future__ import annotations

import cmath
import math

import numpy as np
import pytest
from reference_models import Prefilter

from sim_core.estimator import (
    PlackettRLS,
    efra_steady_p,
    rls_update,
    window_buffer,
    window_step,
)


@pytest.mark.parametrize(("kwargs", "message"), [
    ({"n_params": 0}, "n_params: must be at least 1"),
    ({"n_params": 4, "forgetting": 0.0}, "forgetting: must be in (0, 1]"),
    ({"n_params": 4, "forgetting": math.nextafter(1.0, 2.0)}, "forgetting: must be in (0, 1]"),
    ({"n_params": 4, "p0": 0.0}, "p0: must be positive"),
    ({"n_params": 4, "p0": math.nan}, "p0: must be positive"),
    ({"n_params": 4, "theta0": np.zeros(3)}, "theta0: must have shape (4,)"),
])
def test_bad_arguments_are_refused_by_name(kwargs: dict, message: str) -> None:
    n = kwargs.pop("n_params")
    with pytest.raises(ValueError) as info:
        PlackettRLS(n, **kwargs)
    assert str(info.value) == message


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


def test_any_numeric_input_is_updated_in_double_precision() -> None:
    as_given, as_double = PlackettRLS(2, p0=1e3), PlackettRLS(2, p0=1e3)
    for x, y in (([1, 3], 2), (np.array([0.1, 1.0], dtype=np.float32), 3.0)):
        as_given.update(x, y)
        as_double.update(np.asarray(x, dtype=np.float64), float(y))
    assert np.array_equal(as_given.theta, as_double.theta)
    assert np.array_equal(as_given.P, as_double.P)


def test_updates_count_and_return_copies_whatever_the_input_type() -> None:
    rls = PlackettRLS(2, p0=1e3)
    for x, y in (([1, 0], 2), (np.array([0, 1]), 3), (np.array([1.0, 1.0], dtype=np.float32), 5)):
        out = rls.update(x, y)
        out[:] = -1.0
        assert not np.array_equal(rls.theta, out)
    assert rls.n_updates == 3 and rls.n_rejected == 0
    np.testing.assert_allclose(rls.theta, [2.0, 3.0], atol=1e-2)
    assert rls.residual == pytest.approx(5.0 - rls.theta.sum(), abs=1e-2)


def _response(f: Prefilter, w: float, T_s: float) -> complex:
    z = cmath.exp(-1j * w * T_s)
    return (f.b0 + f.b1 * z + f.b2 * z * z) / (1.0 + f.a1 * z + f.a2 * z * z)


@pytest.mark.parametrize(("cutoff_radps", "T_s"), [(10.0, 0.02), (40.0, 0.01)])
def test_the_prefilter_is_the_prewarped_butterworth(cutoff_radps: float, T_s: float) -> None:
    f = Prefilter(cutoff_radps, T_s, (1,))
    assert abs(_response(f, 0.0, T_s)) == pytest.approx(1.0, rel=1e-12)
    assert abs(_response(f, cutoff_radps, T_s)) == pytest.approx(1 / math.sqrt(2), rel=1e-12)
    # Butterworth: |H|^2 = 1 / (1 + (tan(wT/2) / tan(wc T/2))^4) at every frequency.
    for w in (0.3 * cutoff_radps, 2.0 * cutoff_radps):
        ratio = math.tan(w * T_s / 2) / math.tan(cutoff_radps * T_s / 2)
        assert abs(_response(f, w, T_s)) ** 2 == pytest.approx(1 / (1 + ratio**4), rel=1e-12)


def test_the_prefilter_starts_in_steady_state_and_follows_its_difference_equation() -> None:
    f = Prefilter(10.0, 0.02, (2,))
    rng = np.random.default_rng(8)
    v = rng.standard_normal((40, 2)) + np.array([3.0, -2.0])
    out = np.array([f(x) for x in v])
    np.testing.assert_allclose(out[0], v[0], rtol=1e-12)
    # Reference: y[n] = b0 v[n] + b1 v[n-1] + b2 v[n-2] - a1 y[n-1] - a2 y[n-2], with the past at
    # the first sample's steady state.
    vp, yp = [v[0], v[0]], [v[0], v[0]]
    for n in range(len(v)):
        y = f.b0 * v[n] + f.b1 * vp[0] + f.b2 * vp[1] - f.a1 * yp[0] - f.a2 * yp[1]
        np.testing.assert_allclose(out[n], y, rtol=1e-9, atol=1e-12)
        vp, yp = [v[n], vp[0]], [y, yp[0]]


def test_a_zero_cutoff_passes_the_data_through() -> None:
    f = Prefilter(0.0, 0.02, (3,))
    v = np.array([1.0, -2.0, 3.0])
    assert f(v) is v and not f.enabled and not f.started
    assert np.array_equal(f.z1, np.zeros(3)) and np.array_equal(f.z2, np.zeros(3))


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


@pytest.mark.parametrize(("forgetting", "beta", "delta"), [
    (0.9, 1e-6, 1e-4), (0.99, 1e-3, 1e-2), (1.0, 1e-6, 1e-4), (0.5, 0.0, 1.0)])
def test_efras_level_without_excitation_is_the_positive_root(forgetting: float, beta: float,
                                                             delta: float) -> None:
    """delta p^2 - eta p - beta = 0 with eta = 1/lambda - 1; no delta, no level."""
    p = efra_steady_p(forgetting, beta, delta)
    eta = 1.0 / forgetting - 1.0
    assert p >= 0.0
    assert delta * p * p - eta * p - beta == pytest.approx(0.0, abs=1e-12 * max(1.0, p * p))
    assert efra_steady_p(forgetting, beta, 0.0) == math.inf


def test_the_window_estimator_reports_the_a_priori_residual() -> None:
    theta, P = np.array([[1.0, 2.0]]), 100.0 * np.eye(2)[None]
    buf = window_buffer(1, 2, 5)
    X, y = np.array([[1.0, 1.0]]), np.array([5.0])
    step, buf = window_step(theta, P, X, y, np.array([True]), buf, np.zeros(2), 100.0)
    assert step.residual.shape == (1,) and step.residual[0] == 5.0 - 3.0
    step, _ = window_step(step.theta, step.P, X, y, np.array([True]), buf, np.zeros(2), 100.0)
    assert step.residual[0] == pytest.approx(5.0 - float(X[0] @ step.theta[0]), abs=0.5)
