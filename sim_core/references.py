"""The references of the four channels (eqs. 25-28): sinusoidal roll, pitch and yaw, and a
linear climb to the target altitude, read from a member's environment row
(:data:`sim_core.layout.MEMBER_PARAMS`)."""

from __future__ import annotations

import math

import numpy as np

from ._jit import jit_inline
from .layout import MP


@jit_inline
def references(mp: np.ndarray, t_s: float, out: np.ndarray, j: int) -> None:
    """The references at time ``t_s`` into ``out[j]`` (4,): roll, pitch, yaw (rad), altitude
    (m).

    Eqs. 25-27: A sin(w t + phase) (+ the offset for roll and pitch, + the setpoint for yaw);
    eq. 28: the altitude climbs linearly to its target over the climb time, then holds.
    """
    out[j, 0] = mp[MP.roll_amp_rad] * math.sin(mp[MP.roll_freq_radps] * t_s
                                            + mp[MP.roll_phase_rad]) + mp[MP.roll_offset_rad]
    out[j, 1] = mp[MP.pitch_amp_rad] * math.sin(mp[MP.pitch_freq_radps] * t_s
                                             + mp[MP.pitch_phase_rad]) + mp[MP.pitch_offset_rad]
    out[j, 2] = mp[MP.yaw_setpoint_rad] + mp[MP.yaw_amp_rad] * math.sin(
        mp[MP.yaw_freq_radps] * t_s + mp[MP.yaw_phase_rad])
    out[j, 3] = mp[MP.alt_target_m] * min(t_s / mp[MP.alt_climb_time_s], 1.0)


__all__ = ["references"]
