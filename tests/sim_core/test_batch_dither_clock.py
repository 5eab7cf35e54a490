"""The batch flies a member exactly as the live :class:`Simulation` of the same config and seed,
whatever the dither's clock: a period that is not a whole number of samples (0.03 s and 0.11 s
are 1.5 and 5.5 samples of 0.02 s, 0.07 s is 3.5000...1 in floating point) holds each PRBS sign
for the same rounded number of steps, round(period / T), in both."""

from __future__ import annotations

import numpy as np
import pytest

from sim_core import Simulation, scenarios
from sim_core.batch import fly_frames, member_config
from sim_core.params import CHANNELS, apply_changes


@pytest.mark.parametrize("period_s", [0.03, 0.07, 0.11, 0.5])
def test_batch_dither_equals_the_live_dither_for_any_clock(period_s: float) -> None:
    config = apply_changes(scenarios.get("paper"), {
        "dither_amp_rad": 0.02, "dither_alt_m": 0.05, "dither_period_s": period_s})
    n, seed = 300, 7
    batch = fly_frames([config], [seed], n)[0]
    sim = Simulation(member_config(config), seed=seed)
    live = sim.run(n)
    hold = round(period_s / config.sample_time_s)  # the live lab's clock, in steps
    for ch in CHANNELS:
        j = sim.field_names.index(f"{ch}_ref")
        np.testing.assert_allclose(batch[:, j], live[:, j], rtol=1e-12, atol=1e-15, err_msg=ch)
    # Both hold a sign for `hold` steps: the dither on the (level) yaw set-point changes only on
    # multiples of it.
    yaw_ref = batch[:, sim.field_names.index("yaw_ref")]
    changes = np.flatnonzero(np.diff(yaw_ref) != 0.0) + 1
    assert changes.size > 0
    assert (changes % hold == 0).all(), (hold, changes)
