"""Named presets."""

from __future__ import annotations

import math
from dataclasses import replace

from .params import EstimatorParams, References, SimConfig

# The paper's case: eqs. 25-28 on the linearised plants, the tether law of eq. 24, +-0.5 deg noise.
# Forgetting 0.995 (a memory of about 4 s) rather than the paper's 1.0: with 1.0 the estimates
# average over the whole flight and M cannot follow the growing mass (``--forgetting 1`` shows it).
PAPER = replace(SimConfig(), estimator=EstimatorParams(forgetting=0.995))

# The full nonlinear model climbing to 10 m in 65 s under the paper's tether law. The paper's
# 1 rad roll and pitch references are far outside the small-angle regime of the nonlinear model,
# so this preset keeps their shapes at 0.1 rad.
NONLINEAR_CLIMB = replace(
    SimConfig(),
    plant="nonlinear",
    refs=References(roll_amp_rad=0.1, pitch_amp_rad=0.1, yaw_setpoint_rad=math.pi / 6),
    # The rotors' gyroscopic coupling makes the SISO ARX fits of roll and pitch unreliable on this
    # plant, so M is held to a narrower band around the model value.
    estimator=EstimatorParams(forgetting=0.995, M_band=1.5),
)

# A hover-and-climb in a steady breeze with moderate turbulence and a gust, for demonstrations.
WINDY_CLIMB = replace(
    NONLINEAR_CLIMB,
    wind=replace(NONLINEAR_CLIMB.wind, speed_mps=4.0, dir_rad=math.radians(30.0),
                 turbulence="light", gust_amplitude_mps=3.0, gust_start_s=30.0,
                 gust_length_s=3.0),
)

PRESETS: dict[str, SimConfig] = {
    "paper": PAPER,
    "nonlinear-climb": NONLINEAR_CLIMB,
    "windy-climb": WINDY_CLIMB,
}
NAMES: tuple[str, ...] = tuple(PRESETS)
DEFAULT_DURATION_S: dict[str, float] = {"paper": 80.0, "nonlinear-climb": 80.0, "windy-climb": 80.0}
DESCRIPTIONS: dict[str, str] = {
    "paper": "eqs. 25-28 on the linearised plants (the paper's Figs. 3-17)",
    "nonlinear-climb": "nonlinear 6-DOF climb to 10 m in 65 s, 0.1 rad roll/pitch references",
    "windy-climb": "nonlinear climb in a 4 m/s breeze with light turbulence and a 3 m/s gust",
}


def get(name: str) -> SimConfig:
    """The preset called ``name``; ``KeyError`` naming the choices if there is none."""
    try:
        return PRESETS[name]
    except KeyError:
        raise KeyError(f"unknown scenario {name!r}; choose one of {', '.join(NAMES)}") from None
