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
    # The rotors' gyroscopic coupling makes the SISO ARX fits of roll and pitch unreliable on this
    # plant, so M is held to a narrower band around the model value.
    estimator=EstimatorParams(estimator="forgetting", forgetting=0.995, M_band=1.5),
)

# A hover-and-climb in a steady breeze with moderate turbulence and a gust, for demonstrations.
WINDY_CLIMB = replace(
    NONLINEAR_CLIMB,
    wind=replace(NONLINEAR_CLIMB.wind, speed_mps=4.0, dir_rad=math.radians(30.0),
                 turbulence="light", gust_amplitude_mps=3.0, gust_start_s=30.0,
                 gust_length_s=3.0),
)

# Lessons: each preset shows one fact, with the comparison flight (the twin) as its foil. Each
# claim in WATCH is a test (tests/sim_core/test_lessons.py).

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

PRESETS: dict[str, SimConfig] = {
    "paper": PAPER,
    "nonlinear-climb": NONLINEAR_CLIMB,
    "windy-climb": WINDY_CLIMB,
    "heavy-tether": HEAVY_TETHER,
    "no-forgetting": NO_FORGETTING,
    "excitation": EXCITATION,
    "estimator-race": ESTIMATOR_RACE,
    "model-structure": MODEL_STRUCTURE,
}
NAMES: tuple[str, ...] = tuple(PRESETS)
DEFAULT_DURATION_S: dict[str, float] = {
    "paper": 80.0, "nonlinear-climb": 80.0, "windy-climb": 80.0, "heavy-tether": 80.0,
    "no-forgetting": 80.0, "excitation": 80.0, "estimator-race": 80.0, "model-structure": 600.0,
}
DESCRIPTIONS: dict[str, str] = {
    "paper": "eqs. 25-28 on the linearised plants (the paper's Figs. 3-17)",
    "nonlinear-climb": "nonlinear 6-DOF climb to 10 m in 65 s, 0.1 rad roll/pitch references",
    "windy-climb": "nonlinear climb in a 4 m/s breeze with light turbulence and a 3 m/s gust",
    "heavy-tether": "lesson: a 2 kg/m tether, motors up to 3500 rad/s; fixed twin vs adaptive",
    "no-forgetting": "lesson: the paper's lambda = 1 against forgetting 0.995 (twin)",
    "excitation": "lesson: a PRBS dither on every reference (persistent excitation)",
    "estimator-race": "lesson: forgetting RLS against a Kalman estimator (twin)",
    "model-structure": "lesson: arx4 against known-a (twin) over a long hold",
}
#: Two lines of "what to watch", shown on the page and in the 3D panel.
WATCH: dict[str, str] = {
    "paper": "M follows M* on roll and pitch while the tether doubles the mass.\n"
             "Yaw and altitude are excited by noise only: their estimates wander.",
    "nonlinear-climb": "The full 6-DOF model: gyroscopic coupling disturbs the SISO fits.\n"
                       "M still follows M* within the narrower band.",
    "windy-climb": "Gusts and turbulence push the quad; the tether tilts with it.\n"
                   "The adaptive flight and the twin meet the very same wind.",
    "heavy-tether": "As the mass grows the fixed gain becomes far too high: the twin loses the loop.\n"
                    "The adaptive M shrinks with the mass and the flight holds its attitude.",
    "no-forgetting": "With lambda = 1 the estimate averages the whole flight: M lags M* more and more.\n"
                     "The twin forgets (lambda = 0.995) and keeps M on M*.",
    "excitation": "The dither keeps exciting yaw and altitude, so their M follows M* too.\n"
                  "Set the dither to 0 and watch those estimates drift with the noise.",
    "estimator-race": "Same noise, same wind: forgetting RLS (flight) against Kalman (twin).\n"
                      "Compare M against M* and the trace of P in the health chart.",
    "model-structure": "arx4 fits four parameters and its b-sum settles about 25 % high in the hold.\n"
                       "known-a fixes a1 = -2, a2 = 1 by physics: its M stays on M*.",
}


def get(name: str) -> SimConfig:
    """The preset called ``name``; ``KeyError`` naming the choices if there is none."""
    try:
        return PRESETS[name]
    except KeyError:
        raise KeyError(f"unknown scenario {name!r}; choose one of {', '.join(NAMES)}") from None
