"""Reference inputs, eqs. 25-28, fully parameterised."""

from __future__ import annotations

import math

import numpy as np

from .params import References


def reference_values(t_s: float, refs: References) -> np.ndarray:
    """Roll, pitch, yaw (rad) and altitude (m) references at time ``t_s``, shape (4,).

    With the defaults these are the paper's: sin(2t), sin(t + pi/2), pi/6, and 10 t / 65 up to
    65 s, then holding 10 m (the paper does not say what follows the climb).
    """
    roll = refs.roll_amp_rad * math.sin(refs.roll_freq_radps * t_s + refs.roll_phase_rad)
    pitch = refs.pitch_amp_rad * math.sin(refs.pitch_freq_radps * t_s + refs.pitch_phase_rad)
    yaw = refs.yaw_setpoint_rad + refs.yaw_amp_rad * math.sin(
        refs.yaw_freq_radps * t_s + refs.yaw_phase_rad
    )
    alt = refs.alt_target_m * min(t_s / refs.alt_climb_time_s, 1.0)
    return np.array([roll + refs.roll_offset_rad, pitch + refs.pitch_offset_rad, yaw, alt])
