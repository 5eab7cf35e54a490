"""Named presets."""

from __future__ import annotations

import math
from dataclasses import replace

from .params import DitherParams, EstimatorParams, References, SimConfig, TwinParams

# The paper's case: eqs. 25-28 on the linearised plants, the tether law of eq. 24, +-0.5 deg noise.
# Forgetting 0.995 (a memory of about 4 s) rather than the paper's 1.0: with 1.0 the estimates
# average over the whole flight and M cannot follow the growing mass (``--forgetting 1`` shows it).
PAPER = replace(SimConfig(), estimator=EstimatorParams(estimator="forgetting", forgetting=0.995))

# The full nonlinear model climbing to 10 m in 65 s under the paper's tether law. The paper's
# 1 rad roll and pitch references are far outside the small-angle regime of the nonlinear model,
# so this preset keeps their shapes at 0.1 rad.
NONLINEAR_CLIMB = replace(
    SimConfig(),
    plant="nonlinear",
    refs=References(roll_amp_rad=0.1, pitch_amp_rad=0.1, yaw_setpoint_rad=math.pi / 6),
    # In steady flight the references excite the channels too little for closed-loop least
    # squares (it fits the sensor noise fed back through PID-A, and M drifts low), so a small
    # PRBS dither keeps the information there; the take-off, where the rotors leave the trim's
    # neighbourhood, is kept from the estimator by its validity gate (docs/nonlinear_identification.md).
    dither=DitherParams(amp_rad=math.radians(0.25), alt_m=0.005, period_s=0.5),
    estimator=EstimatorParams(estimator="forgetting", forgetting=0.995, M_band=1.5),
)

# A hover-and-climb in a steady breeze with moderate turbulence and a gust, for demonstrations.
WINDY_CLIMB = replace(
    NONLINEAR_CLIMB,
    wind=replace(NONLINEAR_CLIMB.wind, speed_mps=4.0, dir_rad=math.radians(30.0),
                 turbulence="light", gust_amplitude_mps=3.0, gust_start_s=30.0,
                 gust_length_s=3.0),
)

# Lessons: each preset shows one fact, with the comparison flight (the twin) as its foil. Its
# lesson (sim_core.lessons) declares the claims, each checked on seeds 0-9 by
# tests/sim_core/test_lessons.py.

# A tether ten times the paper's, with motors strong enough to carry it: as the mass grows the
# fixed gain tuned at m0 becomes far too high a loop gain and loses the loop; adaptive M holds.
HEAVY_TETHER = replace(
    PAPER,
    tether=replace(PAPER.tether, density_kg_per_m=2.0),
    quad=replace(PAPER.quad, omega_max_radps=3500.0),
    # M* falls to about a third of its m0 value at 22 kg: the band must leave room for it. The
    # adaptive flight identifies with the structure the physics gives (arx4's b-sum is biased
    # low by a third at this mass; the model-structure lesson shows that bias on its own).
    estimator=replace(PAPER.estimator, M_band=5.0, model_structure="known-a"),
)

# The paper's lambda = 1: the estimate averages over the whole flight, so M lags the mass; the
# twin adapts with forgetting 0.995 on the same disturbances.
NO_FORGETTING = replace(
    PAPER,
    estimator=replace(PAPER.estimator, estimator="rls", forgetting=1.0),
    twin_params=TwinParams(control="adaptive", estimator="forgetting", model_structure="arx4",
                           forgetting=0.995),
)

# Persistent excitation: a PRBS on every reference. Yaw (a constant set-point) and altitude (a
# ramp) are otherwise excited by sensor noise only.
EXCITATION = replace(PAPER, dither=DitherParams(amp_rad=math.radians(1.0), alt_m=0.01,
                                                period_s=1.0))

# Two estimators race on identical noise and wind: forgetting RLS against a Kalman filter with a
# random-walk parameter model.
ESTIMATOR_RACE = replace(
    PAPER,
    twin_params=TwinParams(control="adaptive", estimator="kalman", model_structure="arx4"),
)

# The paper's four-parameter ARX against the structure the physics gives (a1 = -2, a2 = 1): over a
# long hold, closed-loop noise biases the arx4 b-sum by about 25 %; known-a stays within a few %.
MODEL_STRUCTURE = replace(
    PAPER,
    refs=replace(PAPER.refs, alt_climb_time_s=30.0),
    twin_params=TwinParams(control="adaptive", estimator="forgetting", model_structure="known-a",
                           forgetting=0.995),
)

# The nonlinear climb on the lumped-mass cable in an 8 m/s wind with moderate turbulence: the wind
# loads the cable, which sags and pulls at the attachment, and the rotors, whose drag and blade
# flapping load the attitude; adaptive M against the fixed gain.
WINDY_CABLE = replace(
    NONLINEAR_CLIMB,
    tether=replace(NONLINEAR_CLIMB.tether, model="cable"),
    wind=replace(NONLINEAR_CLIMB.wind, speed_mps=8.0, dir_rad=math.radians(30.0),
                 turbulence="moderate"),
)

# Motors with a rotor-speed lag of one sample (20 ms): the plant is no longer a double integrator,
# so the known-a structure (a1 = -2, a2 = 1 fixed) is the wrong one on purpose; the twin
# identifies the paper's four-parameter ARX on the same data. The paper's 1 rad references leave
# little margin for a lag: at 35 ms both loops are lost within half a minute, at 50 ms within 5 s.
MOTOR_LAG = replace(
    PAPER,
    quad=replace(PAPER.quad, motor_tau_s=0.02),
    estimator=replace(PAPER.estimator, model_structure="known-a"),
    twin_params=TwinParams(control="adaptive", estimator="forgetting", model_structure="arx4",
                           forgetting=0.995),
)

PRESETS: dict[str, SimConfig] = {
    "paper": PAPER,
    "nonlinear-climb": NONLINEAR_CLIMB,
    "windy-climb": WINDY_CLIMB,
    "heavy-tether": HEAVY_TETHER,
    "no-forgetting": NO_FORGETTING,
    "excitation": EXCITATION,
    "estimator-race": ESTIMATOR_RACE,
    "model-structure": MODEL_STRUCTURE,
    "windy-cable": WINDY_CABLE,
    "motor-lag": MOTOR_LAG,
}
NAMES: tuple[str, ...] = tuple(PRESETS)

# Every preset is flown by one lesson (sim_core.lessons): its title, duration and "what to watch"
# are declared there once. Imported here, after the presets, because a lesson names its preset.
from . import lessons as _lessons  # noqa: E402


def _lesson(name: str) -> _lessons.Lesson:
    lesson = _lessons.for_preset(name)
    if lesson is None:
        raise RuntimeError(f"preset {name} has no lesson in sim_core.lessons")
    return lesson


#: Flight time of each preset: its lesson's duration.
DEFAULT_DURATION_S: dict[str, float] = {n: _lesson(n).duration_s for n in NAMES}
#: One line per preset: its lesson's title.
DESCRIPTIONS: dict[str, str] = {n: _lesson(n).title for n in NAMES}
#: The lesson's "what to watch" lines, one per line, shown on the page and in the 3D panel.
WATCH: dict[str, str] = {n: "\n".join(_lesson(n).watch) for n in NAMES}


def get(name: str) -> SimConfig:
    """The preset called ``name``; ``KeyError`` naming the choices if there is none."""
    try:
        return PRESETS[name]
    except KeyError:
        raise KeyError(f"unknown scenario {name!r}; choose one of {', '.join(NAMES)}") from None
