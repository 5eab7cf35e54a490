"""``estimator_update``: the one dispatch of the estimator family (the simulation, the bench and
the batch engine's reference all call it) equals the family's own step functions, with the trace
bound on exactly the members that need it."""

from __future__ import annotations

from dataclasses import replace

import numpy as np
import pytest

from sim_core.estimator import (
    TRACE_BOUNDED,
    bound_trace,
    efra_step,
    estimator_update,
    kalman_step,
    nlms_step,
    rls_step,
    window_buffer,
    window_step,
)
from sim_core.params import ESTIMATORS, EstimatorParams

Q, R = np.full(4, 1e-6), np.full(3, 1e-4)


def _data(n: int, collinear: bool) -> tuple[np.ndarray, np.ndarray]:
    rng = np.random.default_rng(7)
    X = rng.normal(size=(n, 3, 4))
    if collinear:  # one direction only: the others are never excited and P winds up there
        X = X[:, :, :1] * np.ones(4)
    return X, X @ np.array([1.5, -0.5, 0.2, 0.1]) + 1e-3 * rng.normal(size=(n, 3))


def _reference(est: EstimatorParams, th, P, x, y, a, window, prior):
    kind = est.estimator
    step = {
        "rls": lambda: rls_step(th, P, x, y, a),
        "forgetting": lambda: rls_step(th, P, x, y, a, est.forgetting),
        "efra": lambda: efra_step(th, P, x, y, a, est.forgetting, est.efra_alpha, est.efra_beta,
                                  est.efra_delta),
        "kalman": lambda: kalman_step(th, P, x, y, a, Q, R),
        "nlms": lambda: nlms_step(th, P, x, y, a, est.nlms_step),
        "window": lambda: window_step(th, P, x, y, a, window, prior, est.p0),
    }[kind]()
    if kind == "window":
        step, window = step
    if kind in ("rls", "forgetting", "kalman"):
        tmax = est.covariance_trace_max
        step = step._replace(P=bound_trace(step.P, tmax, tmax * 1e-14))
    return step, window


@pytest.mark.parametrize("kind", ESTIMATORS)
@pytest.mark.parametrize("collinear", [False, True])
def test_every_member_equals_its_own_step_function(kind: str, collinear: bool) -> None:
    est = replace(EstimatorParams(), estimator=kind, covariance_trace_max=50.0)
    X, Y = _data(400, collinear)
    active = np.array([True, True, False])
    prior = np.zeros((3, 4))
    th = th_ref = np.zeros((3, 4))
    P = P_ref = np.stack([10.0 * np.eye(4)] * 3)
    win = win_ref = window_buffer(3, 4, est.window_length)
    for x, y in zip(X, Y, strict=True):
        step, win_out = estimator_update(est, th, P, x, y, active, kalman_Q=Q, kalman_R=R,
                                         window=win, theta_prior=prior)
        ref, win_ref = _reference(est, th_ref, P_ref, x, y, active, win_ref, prior)
        np.testing.assert_array_equal(step.theta, ref.theta)
        np.testing.assert_array_equal(step.P, ref.P)
        np.testing.assert_array_equal(step.residual, ref.residual)
        assert (win_out is None) == (kind != "window")
        th, P, th_ref, P_ref = step.theta, step.P, ref.theta, ref.P
        win = win_out if win_out is not None else win
    np.testing.assert_array_equal(th[2], 0.0)  # the inactive channel never moved
    if kind in TRACE_BOUNDED:
        assert np.trace(P, axis1=1, axis2=2)[:2].max() <= 50.0 * (1 + 1e-12)


def test_the_trace_bound_binds_on_collinear_data_under_forgetting() -> None:
    """Without the bound, forgetting winds P up on the unexcited directions past any limit."""
    est = replace(EstimatorParams(), estimator="forgetting", forgetting=0.95,
                  covariance_trace_max=50.0)
    X, Y = _data(400, True)
    th, P = np.zeros((3, 4)), np.stack([10.0 * np.eye(4)] * 3)
    th_raw, P_raw = th, P
    active = np.ones(3, dtype=bool)
    peak = np.zeros(3)
    for x, y in zip(X, Y, strict=True):
        th, P = estimator_update(est, th, P, x, y, active)[0][:2]
        peak = np.maximum(peak, np.trace(P, axis1=1, axis2=2))
        raw = rls_step(th_raw, P_raw, x, y, active, est.forgetting)
        th_raw, P_raw = raw.theta, raw.P
    assert np.trace(P_raw, axis1=1, axis2=2).min() > 1e3  # what the bound prevents
    # Grown to near the bound, never past it (a reset puts the trace back to at most half).
    assert np.all((peak > 40.0) & (peak <= 50.0 * (1 + 1e-12))), peak


def test_missing_inputs_and_unknown_kinds_are_refused() -> None:
    th, P = np.zeros((3, 4)), np.stack([np.eye(4)] * 3)
    x, y, a = np.ones((3, 4)), np.ones(3), np.ones(3, dtype=bool)
    kalman = replace(EstimatorParams(), estimator="kalman")
    window = replace(EstimatorParams(), estimator="window")
    buffer = window_buffer(3, 4, window.window_length)
    for inputs in ({}, {"kalman_Q": Q}, {"kalman_R": R}):
        with pytest.raises(AssertionError) as err:
            estimator_update(kalman, th, P, x, y, a, **inputs)
        assert str(err.value) == "kalman needs Q and R"
    for inputs in ({}, {"window": buffer}, {"theta_prior": np.zeros((3, 4))}):
        with pytest.raises(AssertionError) as err:
            estimator_update(window, th, P, x, y, a, **inputs)
        assert str(err.value) == "window needs its buffer and prior"
    with pytest.raises(ValueError, match="unknown kind 'lms'"):
        estimator_update(replace(EstimatorParams(), estimator="lms"), th, P, x, y, a)


@pytest.mark.parametrize("kind", sorted(TRACE_BOUNDED))
def test_the_covariance_is_floored_far_below_the_data(kind: str) -> None:
    """Regressors of 1e4 drive P's eigenvalues toward 1 / sum(x^2) ~ 1e-11; the floor
    (trace_max x 1e-14 = 1e-8 here) keeps them there, so P stays positive definite."""
    est = replace(EstimatorParams(), estimator=kind, covariance_trace_max=1e6)
    rng = np.random.default_rng(3)
    th, P = np.zeros((3, 4)), np.stack([np.eye(4)] * 3)
    active = np.ones(3, dtype=bool)
    for _ in range(300):
        x = 1e4 * rng.normal(size=(3, 4))
        th, P = estimator_update(est, th, P, x, x @ np.ones(4), active, kalman_Q=np.zeros(4),
                                 kalman_R=R)[0][:2]
    lowest = np.linalg.eigvalsh(P).min()
    assert 1e-8 * (1 - 1e-9) <= lowest <= 1e-8 * (1 + 1e-6), lowest
