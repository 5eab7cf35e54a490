"""The batch engine against the single flight: every member of a mixed batch is its own flight.

The reference is the plain Python flight of ``reference_sim`` (:class:`ReferenceSimulation`),
run member by member and summarised by
:func:`sim_core.summary.summarize` (``fly_metrics_reference``). The engine
(:mod:`sim_core.engine`) must give the same figures and, step by step, the same frames, to
1e-9 relative (the same maths, which the compiled code may order differently in the last bits).
"""

from __future__ import annotations

from dataclasses import replace

import numpy as np
import pytest
from reference_sim import ReferenceSimulation, fly_metrics_reference

from sim_core import scenarios
from sim_core.batch import (
    CONTROLS,
    TRACE_SIGNALS,
    _fly_engine,
    fly_frames,
    fly_metrics,
    member_config,
    metric_names,
)
from sim_core.params import apply_changes

RTOL = 1e-9


def _mixed_batch() -> list:
    """Members that differ in every way a sweep can vary them."""
    paper = scenarios.get("paper")
    climb = scenarios.get("nonlinear-climb")
    return [
        paper,
        scenarios.get("heavy-tether"),  # 2 kg/m, known-a, wide band
        scenarios.get("excitation"),  # PRBS dither
        scenarios.get("windy-climb"),  # nonlinear, light turbulence, gust
        apply_changes(climb, {"turbulence": "moderate", "wind_speed_mps": 5.0}),
        apply_changes(paper, {"estimator": "rls", "tether_density_kg_per_m": 0.5}),
        apply_changes(paper, {"estimator": "efra", "model_structure": "known-a",
                              "tether_density_kg_per_m": 1.0, "wind_speed_mps": 3.0}),
        apply_changes(paper, {"estimator": "kalman", "model_structure": "known-a"}),
        apply_changes(paper, {"estimator": "window", "window_length": 40,
                              "tether_density_kg_per_m": 0.3}),
        apply_changes(paper, {"estimator": "nlms", "model_structure": "known-a",
                              "gain_source": "b1"}),
        apply_changes(climb, {"estimator": "window", "window_length": 25,
                              "model_structure": "known-a", "turbulence": "severe",
                              "wind_speed_mps": 8.0}),
        apply_changes(climb, {"estimator": "kalman", "prefilter_radps": 0.0}),
    ]


def _assert_close(actual: np.ndarray, desired: np.ndarray, what: str) -> None:
    np.testing.assert_allclose(actual, desired, rtol=RTOL, atol=0.0, equal_nan=True,
                               err_msg=what)


def test_each_member_of_a_mixed_batch_equals_its_single_flight() -> None:
    configs = _mixed_batch()
    seeds = [3 * i + 1 for i in range(len(configs))]
    duration = 7.0  # past the 5 s transient, so every figure is defined
    fast = fly_metrics(configs, seeds, duration)
    slow = fly_metrics_reference(configs, seeds, round(duration / 0.02), 0)
    assert set(fast) == set(slow)
    for name in metric_names():
        _assert_close(fast[name], slow[name], name)
    # The figures are real: each member flew its own disturbances and parameters.
    assert np.isfinite(fast["rms_error_roll"]).all()
    assert len(set(np.round(fast["rms_error_roll"][::2], 12))) == len(configs)


def test_members_step_by_step_equal_the_single_simulation() -> None:
    configs = _mixed_batch()
    picks = [0, 4, 8, 10]  # linear, nonlinear turbulent, window, window on the nonlinear plant
    chosen = [configs[i] for i in picks]
    seeds = [11, 12, 13, 14]
    n = 300
    frames = fly_frames(chosen, seeds, n)
    for i, (config, seed) in enumerate(zip(chosen, seeds, strict=True)):
        sim = ReferenceSimulation(member_config(config), seed=seed)
        expected = sim.run(n)
        assert frames[i].shape == expected.shape
        for j, name in enumerate(sim.field_names):
            _assert_close(frames[i][:, j], expected[:, j], f"member {i}: {name}")


def test_a_deliberately_different_member_is_detected() -> None:
    """The comparison above is sharp: a density off by one part in 10^7 or another seed fails."""
    config = scenarios.get("paper")
    n = 300
    frames = fly_frames([config], [5], n)[0]
    nudged = apply_changes(config, {"tether_density_kg_per_m": 0.2 * (1 + 1e-7)})
    for other, seed in ((nudged, 5), (config, 6)):
        expected = ReferenceSimulation(member_config(other), seed=seed).run(n)
        with pytest.raises(AssertionError):
            _assert_close(frames, expected, "nudged member")


def test_results_do_not_depend_on_chunks_or_blocks() -> None:
    """Chunks of members (the memory bound) and blocks of steps are bookkeeping only."""
    configs = _mixed_batch()[:5]
    seeds = list(range(5))
    n = 260
    whole, _ = _fly_engine(configs, seeds, n)
    for chunk, block in ((1, 7), (2, 100), (3, 260), (5, 1)):
        parts, _ = _fly_engine(configs, seeds, n, chunk_members=chunk, block_steps=block)
        for name, column in whole.items():
            np.testing.assert_array_equal(parts[name], column, err_msg=f"{name} {chunk} {block}")


def test_columns_are_member_major_with_both_controls() -> None:
    configs = [scenarios.get("paper"), scenarios.get("heavy-tether"), scenarios.get("paper")]
    out = fly_metrics(configs, [0, 0, 1], 6.0)
    assert list(out["member"]) == [0, 0, 1, 1, 2, 2]
    assert list(out["control"]) == list(CONTROLS) * 3
    assert out["diverged"].dtype == bool and out["fault_frames"].dtype.kind == "i"
    for name in metric_names():
        assert out[name].shape == (6,)
    # Members 0 and 2 differ only by their seed; the same seed gives the same numbers.
    again = fly_metrics(configs[:1], [0], 6.0)
    for name in metric_names():
        np.testing.assert_array_equal(again[name], out[name][:2])
    assert out["rms_error_roll"][0] != out["rms_error_roll"][4]


def test_the_fixed_twin_that_loses_the_loop_is_diverged_while_adaptive_holds() -> None:
    """The heavy-tether lesson as batch metrics: fixed gain diverges, adaptive does not."""
    out = fly_metrics([scenarios.get("heavy-tether")], [0], 80.0)
    adaptive, fixed = 0, 1
    assert out["diverged"][fixed] and not out["diverged"][adaptive]
    assert out["fault_frames"][fixed] > out["fault_frames"][adaptive]
    assert out["rms_error_roll"][fixed] > 5 * out["rms_error_roll"][adaptive]


def test_kept_traces_are_the_reference_traces() -> None:
    configs = [scenarios.get("excitation"), scenarios.get("nonlinear-climb")]
    fast = fly_metrics(configs, [2, 3], 6.0, keep_traces=1)
    slow = fly_metrics_reference(configs, [2, 3], 300, 1)
    assert fast["traces"].shape == slow["traces"].shape == (1, 2, 1 + len(TRACE_SIGNALS), 30)
    _assert_close(fast["traces"], slow["traces"], "traces")
    assert "traces" not in fly_metrics(configs, [2, 3], 1.0)


@pytest.mark.parametrize(("kwargs", "field"), [
    ({"seeds": [0]}, "seeds"),
    ({"seeds": [0, -1]}, "seeds"),
    ({"duration_s": -1.0}, "duration_s"),
    ({"duration_s": float("nan")}, "duration_s"),
    ({"duration_s": 0.001}, "duration_s"),  # not one sample time
    ({"keep_traces": -2}, "keep_traces"),
])
def test_bad_arguments_are_refused_naming_the_argument(kwargs: dict, field: str) -> None:
    args = {"configs": [scenarios.get("paper")] * 2, "seeds": [0, 1], "duration_s": 1.0} | kwargs
    with pytest.raises(ValueError, match=f"^{field}:"):
        fly_metrics(**args)


def test_an_empty_batch_has_empty_columns() -> None:
    out = fly_metrics([], [], 1.0, keep_traces=3)
    assert all(len(v) == 0 for k, v in out.items() if k != "traces")
    assert out["traces"].shape[0] == 0


def test_members_with_different_sample_times_are_refused() -> None:
    paper = scenarios.get("paper")
    with pytest.raises(ValueError, match=r"^configs:"):
        fly_metrics([paper, replace(paper, sample_time_s=0.01)], [0, 1], 1.0)


def test_the_kernels_median_is_numpys_over_the_finite_entries() -> None:
    from sim_core import engine as bk

    rng = np.random.default_rng(5)
    for trial in range(200):
        n = int(rng.integers(1, 40))
        hist = rng.normal(size=(2, n, 4))
        if trial % 3 == 0:
            hist = np.round(hist, 1)  # ties
        hist[rng.random(hist.shape) < 0.2] = np.nan
        hist[rng.random(hist.shape) < 0.05] = np.inf
        hist[1, :, 3] = np.nan  # nothing finite: NaN
        out = np.empty((2, 4))
        bk.medians(hist, n, out)
        for f in range(2):
            for c in range(4):
                finite = hist[f, :, c][np.isfinite(hist[f, :, c])]
                expected = np.median(finite) if finite.size else np.nan
                np.testing.assert_array_equal(out[f, c], expected)
