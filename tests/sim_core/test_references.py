"""The references of eqs. 25-28: sinusoids with their phases and offsets on roll and pitch, a
sinusoid about the yaw set point, and a ramp to the altitude target."""

from __future__ import annotations

import math

import numpy as np
from reference_models import reference_values

from sim_core.params import References


def test_references_are_eqs_25_to_28_with_phases_offsets_and_a_yaw_sinusoid() -> None:
    r = References(roll_amp_rad=0.4, roll_freq_radps=1.3, roll_phase_rad=0.5, roll_offset_rad=0.1,
                   pitch_amp_rad=0.2, pitch_freq_radps=0.7, pitch_phase_rad=-1.1,
                   pitch_offset_rad=-0.05, yaw_amp_rad=0.3, yaw_freq_radps=0.9,
                   yaw_phase_rad=0.25, yaw_setpoint_rad=0.6, alt_target_m=8.0,
                   alt_climb_time_s=20.0)
    for t in (0.0, 3.3, 19.9, 25.0):
        got = reference_values(t, r)
        want = [0.4 * math.sin(1.3 * t + 0.5) + 0.1, 0.2 * math.sin(0.7 * t - 1.1) - 0.05,
                0.6 + 0.3 * math.sin(0.9 * t + 0.25), 8.0 * min(t / 20.0, 1.0)]
        np.testing.assert_allclose(got, want, rtol=1e-14, atol=1e-15)
