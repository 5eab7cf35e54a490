"""Immutable parameter objects, SI units, units in the names, each field declared once.

Every physical constant of the paper lives here once (Table 1, Table 2, the sample time implied by
eq. 22 and the mass law of eq. 24). Each field of the frozen dataclasses below carries its whole
description in ``dataclasses.field(metadata=...)``: flat name, unit, range or choices, label, group,
help, display unit and scale, and whether it may change while running. The validator, the range
tables, :func:`spec_dicts` (served as ``GET /api/spec``, from which the UIs build their controls)
and the CLI options are all derived from that one declaration.

A parameter change never mutates one of these objects: it builds a new one with
:func:`dataclasses.replace`, validated by :func:`validate`, and the simulation swaps it in between
two steps.
"""

from __future__ import annotations

import math
from dataclasses import MISSING, dataclass, field, fields, replace
from typing import Any

CHANNELS: tuple[str, ...] = ("roll", "pitch", "yaw", "alt")
TURBULENCE_LEVELS: tuple[str, ...] = ("none", "light", "moderate", "severe")
PLANTS: tuple[str, ...] = ("linear", "nonlinear")
#: The tether's models: the paper's straight tether, or a lumped-mass cable (nonlinear plant).
TETHER_MODELS: tuple[str, ...] = ("straight", "cable")
GAIN_SOURCES: tuple[str, ...] = ("b1", "b_mean")
#: The estimator family (see :mod:`sim_core.estimator`).
ESTIMATORS: tuple[str, ...] = ("rls", "forgetting", "efra", "kalman", "window", "nlms")
#: ``arx4``: the paper's four parameters; ``known-a``: a1 = -2, a2 = 1 fixed by the physics.
MODEL_STRUCTURES: tuple[str, ...] = ("arx4", "known-a")
#: What the comparison flight flies: the fixed model gain, or adaptive with its own estimator.
TWIN_CONTROLS: tuple[str, ...] = ("fixed", "adaptive")

DEG = math.pi / 180.0


def param(
    default: Any,
    *,
    unit: str = "",
    lo: float | None = None,
    hi: float | None = None,
    choices: tuple[str, ...] | None = None,
    label: str = "",
    group: str = "",
    help: str = "",
    flat: str | None = None,
    display_unit: str | None = None,
    display_scale: float = 1.0,
    step: float | None = None,
    live: bool = True,
    ui: bool = False,
    integer: bool = False,
) -> Any:
    """A dataclass field with its one declaration in ``metadata``.

    Parameters
    ----------
    default : float, int, bool or str
        The default value, in SI units.
    unit : str
        SI unit of the value ("" for dimensionless).
    lo, hi : float, optional
        Inclusive range of a number; a value outside is refused with the field's name.
    choices : tuple of str, optional
        The allowed strings of a choice.
    label, group, help : str
        What a UI shows: a short label, the panel group, a one-sentence help text.
    flat : str, optional
        The flat name used by ``set_params``, the CLI and the API (defaults to the attribute name).
    display_unit, display_scale : str, float
        A labelled UI shows ``value * display_scale`` in ``display_unit`` (degrees for radians).
    step : float, optional
        Slider step in display units.
    live : bool
        Whether the parameter may change while the simulation runs.
    ui : bool
        Whether the dashboard and the 3D panel show a control for it.
    integer : bool
        Whether a number must be an integer.
    """
    meta = {
        "unit": unit, "lo": lo, "hi": hi, "choices": choices, "label": label, "group": group,
        "help": help, "flat": flat, "display_unit": display_unit if display_unit is not None
        else unit, "display_scale": display_scale, "step": step, "live": live, "ui": ui,
        "integer": integer,
    }
    return field(default=default, metadata=meta)


@dataclass(frozen=True)
class QuadParams:
    """Vehicle constants (paper Table 1) plus the motor limits the paper leaves out.

    The motor limit of 1300 rad/s gives a thrust-to-weight ratio of 1.65 at the 4 kg the quad weighs
    at 10 m (hover there needs 1010.9 rad/s), so the paper's climb keeps about 290 rad/s of
    attitude authority on every rotor. It is adjustable (up to 5000 rad/s) to carry heavy tethers.
    """

    mass0_kg: float = param(2.0, unit="kg", lo=0.1, hi=50.0, label="Mass m0", group="Plant",
                            help="mass of the quad without tether (Table 1)", step=0.1)
    g_mps2: float = 9.81
    thrust_coeff_N_s2: float = 9.6e-6
    torque_coeff_N_m_s2: float = 1.24e-7
    arm_length_m: float = 0.25
    Ixx_kg_m2: float = 8.945e-3
    Iyy_kg_m2: float = 8.945e-3
    Izz_kg_m2: float = 0.0165
    Ir_kg_m2: float = 1.28e-4
    omega_max_radps: float = param(
        1300.0, unit="rad/s", lo=100.0, hi=5000.0, label="Motor limit ω_max", group="Plant",
        help="highest rotor speed; too low for the tether's weight and the quad stops climbing",
        step=10.0, ui=True)
    omega_min_radps: float = 0.0
    drag_area_m2: float = 0.1
    air_density_kg_per_m3: float = 1.225
    # Rotor aerodynamics in the relative wind (nonlinear plant), as RotorPy's multirotor models
    # them: each rotor's H-force -omega K v_i (K = diag(k_d, k_d, k_z)) on its local airspeed v_i,
    # and its blade-flapping moment, which tilts the vehicle away from the relative wind. The
    # coefficients are RotorPy's Hummingbird's; the flapping one is this lab's estimate.
    rotor_drag_kg_per_rad: float = param(
        1.19e-4, unit="kg/rad", lo=0.0, hi=1e-2, label="Rotor drag k_d", group="Plant",
        help="in-plane H-force per rotor speed and airspeed (RotorPy's k_d)", step=1e-5)
    rotor_drag_z_kg_per_rad: float = 2.32e-4
    flap_coeff_kg_m_per_rad: float = param(
        5.0e-7, unit="kg m/rad", lo=0.0, hi=1e-3, label="Blade flapping k_flap", group="Plant",
        help="flapping moment per rotor speed and in-plane airspeed: wind tilts the quad",
        step=1e-7)
    motor_tau_s: float = param(
        0.0, unit="s", lo=0.0, hi=0.5, label="Motor lag τ", group="Plant",
        help="first-order rotor-speed lag; 0 gives the paper's instant motors", step=0.005,
        ui=True)


@dataclass(frozen=True)
class TetherParams:
    """The tether from a ground anchor: eq. 24 with rho = 0.2 kg/m.

    ``straight`` is the paper's: a straight line whose weight rho g l the quad carries. ``cable``
    (nonlinear plant) is a lumped-mass cable (:mod:`sim_core.cable`): it sags, drags in the wind,
    goes slack and lies on the ground, and pulls at the attachment point with its moment. The
    defaults of the cable's properties are discussed in docs/cable.md.
    """

    density_kg_per_m: float = param(
        0.2, unit="kg/m", lo=0.0, hi=5.0, label="Tether density ρ", group="Tether & wind",
        help="tether mass per metre: the quad carries m = m0 + ρ h (eq. 24)",
        flat="tether_density_kg_per_m", step=0.01, ui=True)
    anchor_x_m: float = 0.0
    anchor_y_m: float = 0.0
    model: str = param("straight", choices=TETHER_MODELS, label="Tether model",
                       group="Tether & wind", flat="tether_model", ui=True,
                       help="straight (the paper's) or a lumped-mass cable (nonlinear plant)")
    nodes: int = param(10, lo=2, hi=40, integer=True, label="Cable segments",
                       group="Tether & wind", flat="tether_nodes",
                       help="segments of the lumped-mass cable")
    diameter_m: float = param(0.008, unit="m", lo=0.001, hi=0.05, label="Cable diameter",
                              group="Tether & wind", flat="tether_diameter_m", step=0.001,
                              help="the cable's drag diameter")
    cd_normal: float = param(1.2, lo=0.0, hi=3.0, label="Cable Cd normal", group="Tether & wind",
                             flat="tether_cd_normal", step=0.05,
                             help="cross-flow drag coefficient of the cable")
    cd_tangential: float = param(0.008, lo=0.0, hi=0.1, label="Cable Cd tangential",
                                 group="Tether & wind", flat="tether_cd_tangential", step=0.001,
                                 help="skin-friction coefficient along the cable")
    stiffness_N: float = param(1.0e5, unit="N", lo=1e3, hi=1e8, label="Cable stiffness EA",
                               group="Tether & wind", flat="tether_stiffness_N",
                               help="axial stiffness of the cable")
    damping_ratio: float = param(0.8, lo=0.0, hi=2.0, label="Cable damping ratio",
                                 group="Tether & wind", flat="tether_damping_ratio", step=0.05,
                                 help="damping of the cable's axial mode (MoorDyn's convention)")
    attach_x_m: float = param(0.0, unit="m", lo=-0.5, hi=0.5, label="Attachment x",
                              group="Tether & wind", flat="tether_attach_x_m", step=0.01,
                              help="the attachment point from the centre of gravity, body x")
    attach_y_m: float = param(0.0, unit="m", lo=-0.5, hi=0.5, label="Attachment y",
                              group="Tether & wind", flat="tether_attach_y_m", step=0.01,
                              help="the attachment point from the centre of gravity, body y")
    attach_z_m: float = param(0.02, unit="m", lo=-0.5, hi=0.5, label="Attachment z",
                              group="Tether & wind", flat="tether_attach_z_m", step=0.01,
                              help="the attachment point below the centre of gravity, body z")
    winch_speed_mps: float = param(3.0, unit="m/s", lo=0.1, hi=20.0, label="Winch speed",
                                   group="Tether & wind", flat="winch_speed_mps", step=0.1,
                                   help="the winch's pay-out and reel-in speed limit")
    winch_slack: float = param(0.05, lo=0.0, hi=1.0, label="Winch slack", group="Tether & wind",
                               flat="winch_slack", step=0.01,
                               help="paid-out length over the straight distance, minus 1")
    friction_coeff: float = 0.5
    length_max_m: float = param(100.0, unit="m", lo=1.0, hi=1000.0, label="Tether length max",
                                group="Tether & wind", flat="tether_length_max_m",
                                help="the longest tether the winch holds: it bounds the mass, "
                                     "and so the band that keeps M physically possible")


@dataclass(frozen=True)
class WindParams:
    """Mean wind, Dryden turbulence (MIL-F-8785C low altitude) and a discrete 1-cosine gust.

    Directions are the heading the wind blows toward, measured in the world frame from +x toward +y
    (x north, y west, z up), in radians.
    """

    speed_mps: float = param(0.0, unit="m/s", lo=0.0, hi=30.0, label="Wind speed",
                             group="Tether & wind", help="mean wind speed", flat="wind_speed_mps",
                             step=0.1, ui=True)
    dir_rad: float = param(0.0, unit="rad", lo=-math.pi, hi=math.pi, label="Wind direction",
                           group="Tether & wind",
                           help="heading the wind blows toward, from +x (north) toward +y (west)",
                           flat="wind_dir_rad", display_unit="deg", display_scale=1 / DEG,
                           step=1.0, ui=True)
    turbulence: str = param("none", choices=TURBULENCE_LEVELS, label="Turbulence",
                            group="Tether & wind",
                            help="Dryden turbulence intensity (MIL-F-8785C low altitude)", ui=True)
    gust_amplitude_mps: float = param(0.0, unit="m/s", lo=0.0, hi=30.0, label="Gust amplitude",
                                      group="Tether & wind", help="1-cosine gust peak speed",
                                      step=0.1)
    gust_start_s: float = param(10.0, unit="s", lo=0.0, hi=1e6, label="Gust start",
                                group="Tether & wind", help="time the gust begins")
    gust_length_s: float = param(2.0, unit="s", lo=0.05, hi=120.0, label="Gust length",
                                 group="Tether & wind", help="duration of the gust")
    min_airspeed_mps: float = 1.0


@dataclass(frozen=True)
class PIDAGains:
    """PID-A gains of eq. 23 (paper Table 2) and the filters a real loop needs.

    The derivative and acceleration of the error come from a second-order state-variable filter of
    natural frequency ``deriv_filter_radps``: twice differencing a +-0.5 degree noisy signal at 50 Hz
    would otherwise dominate the motor commands.
    """

    Kp: float = param(90.0, lo=0.0, hi=1e4, label="Kp", group="Controller",
                      help="proportional gain (Table 2)")
    Kd: float = param(15.0, lo=0.0, hi=1e4, label="Kd", group="Controller",
                      help="derivative gain (Table 2)")
    Ki: float = param(60.0, lo=0.0, hi=1e4, label="Ki", group="Controller",
                      help="integral gain (Table 2)")
    Ka: float = param(0.2, lo=0.0, hi=1e2, label="Ka", group="Controller",
                      help="acceleration gain (Table 2)")
    deriv_filter_radps: float = param(40.0, unit="rad/s", lo=1.0, hi=150.0,
                                      label="Derivative filter", group="Controller",
                                      help="natural frequency of the derivative filter")
    deriv_filter_zeta: float = 0.8
    integral_limit: float = 5.0


@dataclass(frozen=True)
class EstimatorParams:
    """The per-channel estimator (eqs. 14-19 and the family beyond), and the safety band on M.

    ``gain_source`` chooses the numerator estimate behind M: ``"b1"`` is the paper's
    M = (T^2/2) / b1_hat; ``"b_mean"`` uses (b1_hat + b2_hat) / 2, which is far better determined
    when u(k-1) and u(k-2) are nearly equal.
    """

    estimator: str = param("rls", choices=ESTIMATORS, label="Estimator", group="Identification",
                           help="rls: the paper's (λ = 1); forgetting: exponential forgetting λ; "
                                "efra: bounded covariance (EFRA); kalman: random-walk parameters; "
                                "window: sliding-window least squares; nlms: normalised gradient",
                           ui=True)
    model_structure: str = param("arx4", choices=MODEL_STRUCTURES, label="Model structure",
                                 group="Identification",
                                 help="arx4: a1, a2, b1, b2 identified (the paper); known-a: "
                                      "a1 = -2, a2 = 1 from the double integrator, b1, b2 identified",
                                 ui=True)
    forgetting: float = param(1.0, lo=0.9, hi=1.0, label="Forgetting factor λ",
                              group="Identification",
                              help="memory of forgetting and efra, about T/(1-λ) seconds",
                              step=0.001, ui=True)
    p0: float = param(1e6, lo=1e-3, hi=1e12, label="Initial covariance P0",
                      group="Identification", help="P0 = p0 I on the normalised parameters")
    covariance_trace_max: float = param(1e6, lo=1.0, hi=1e14, label="trace(P) bound",
                                        group="Identification",
                                        help="upper bound on trace(P) under forgetting")
    window_length: int = param(250, unit="samples", lo=10, hi=5000, integer=True,
                               label="Window length", group="Identification",
                               help="samples in the sliding-window least squares")
    nlms_step: float = param(0.5, lo=1e-4, hi=1.99, label="NLMS step μ", group="Identification",
                             help="normalised-gradient step size, stable for 0 < μ < 2")
    kalman_q_a: float = param(1e-4, unit="1/sqrt(s)", lo=0.0, hi=10.0, label="Kalman q (a)",
                              group="Identification",
                              help="random-walk rate of a1, a2 (std per sqrt(s))")
    kalman_q_b: float = param(0.5, unit="1/sqrt(s)", lo=0.0, hi=10.0, label="Kalman q (b)",
                              group="Identification",
                              help="random-walk rate of b1, b2 relative to their nominal value")
    kalman_r: float = param(1.0, lo=1e-6, hi=1e6, label="Kalman R", group="Identification",
                            help="equation-error variance, in units of the sensor noise variance")
    efra_alpha: float = param(0.5, lo=0.01, hi=0.99, label="EFRA α", group="Identification",
                              help="EFRA gain factor (Salgado, Goodwin and Middleton 1988)")
    efra_beta: float = param(1e-6, lo=0.0, hi=1.0, label="EFRA β", group="Identification",
                             help="EFRA floor: adds β I to P every step (lower bound)")
    efra_delta: float = param(1e-8, lo=1e-12, hi=1.0, label="EFRA δ", group="Identification",
                              help="EFRA ceiling: removes δ P² every step (upper bound)")
    gain_source: str = param("b_mean", choices=GAIN_SOURCES, label="Gain source",
                             group="Identification",
                             help="b1: the paper's M = (T²/2)/b1; b_mean: uses (b1 + b2)/2")
    prefilter_radps: float = param(10.0, unit="rad/s", lo=0.0, hi=150.0, label="Prefilter",
                                   group="Identification",
                                   help="Butterworth cut-off applied to y and u before regression; "
                                        "0 is the raw algorithm")
    M_band: float = param(2.0, lo=1.0, hi=100.0, label="M safety band", group="Identification",
                          help="the last resort: M is kept within the M* of the physically "
                               "possible masses (m0 to m0 + ρ l_max, within the motors' thrust), "
                               "widened by this factor")
    rotor_spread_max: float = param(
        0.4, lo=0.0, hi=10.0, label="Model validity", group="Identification",
        help="nonlinear plant: identification pauses while a rotor is farther than this fraction "
             "of the trim speed from it, where the linear model does not hold", step=0.05)
    adapt_after_s: float = param(2.0, unit="s", lo=0.0, hi=600.0, label="Adapt after",
                                 group="Identification", help="M is held at the model value before")
    M_slew_per_s: float = param(0.5, unit="1/s", lo=0.0, hi=100.0, label="M slew limit",
                                group="Identification",
                                help="largest relative change of M per second")
    adaptive: bool = param(True, label="Adaptive M", group="Identification",
                           help="adapt M from the identified model; off flies the model gain",
                           ui=True)


@dataclass(frozen=True)
class TwinParams:
    """The comparison flight: same noise and wind, fixed gain or its own estimator."""

    control: str = param("fixed", choices=TWIN_CONTROLS, label="Twin control", group="Comparison",
                         help="fixed: the model gain at m0; adaptive: its own estimator below",
                         flat="twin_control", ui=True)
    estimator: str = param("kalman", choices=ESTIMATORS, label="Twin estimator",
                           group="Comparison", help="the twin's estimator when it adapts",
                           flat="twin_estimator", ui=True)
    model_structure: str = param("arx4", choices=MODEL_STRUCTURES, label="Twin model structure",
                                 group="Comparison", help="the twin's model structure when it adapts",
                                 flat="twin_model_structure", ui=True)
    forgetting: float = param(0.995, lo=0.9, hi=1.0, label="Twin forgetting λ", group="Comparison",
                              help="the twin's forgetting factor when it adapts",
                              flat="twin_forgetting", step=0.001)


@dataclass(frozen=True)
class DitherParams:
    """Persistent excitation: a PRBS added to every channel's reference (off by default)."""

    amp_rad: float = param(0.0, unit="rad", lo=0.0, hi=0.2, label="Dither (angles)",
                           group="Excitation", help="PRBS amplitude on roll, pitch and yaw",
                           flat="dither_amp_rad", display_unit="deg", display_scale=1 / DEG,
                           step=0.1, ui=True)
    alt_m: float = param(0.0, unit="m", lo=0.0, hi=1.0, label="Dither (altitude)",
                         group="Excitation", help="PRBS amplitude on the altitude reference",
                         flat="dither_alt_m", step=0.01, ui=True)
    period_s: float = param(0.5, unit="s", lo=0.02, hi=10.0, label="Dither clock",
                            group="Excitation",
                            help="PRBS clock period: the dither's band reaches about 1/period Hz",
                            flat="dither_period_s", step=0.02)


_ANGLE = {"unit": "rad", "display_unit": "deg", "display_scale": 1 / DEG}


@dataclass(frozen=True)
class References:
    """Reference inputs, eqs. 25-28, each with amplitude, angular frequency, phase and offset."""

    roll_amp_rad: float = param(1.0, lo=0.0, hi=1.5, label="Roll amplitude", group="References",
                                help="eq. 25", step=0.1, ui=True, **_ANGLE)
    roll_freq_radps: float = param(2.0, unit="rad/s", lo=0.0, hi=20.0, label="Roll frequency",
                                   group="References", help="eq. 25", step=0.05, ui=True)
    roll_phase_rad: float = param(0.0, lo=-math.pi, hi=math.pi, label="Roll phase",
                                  group="References", help="eq. 25", step=1.0, ui=True, **_ANGLE)
    roll_offset_rad: float = param(0.0, lo=-1.0, hi=1.0, label="Roll offset", group="References",
                                   help="eq. 25", **_ANGLE)
    pitch_amp_rad: float = param(1.0, lo=0.0, hi=1.5, label="Pitch amplitude", group="References",
                                 help="eq. 26", step=0.1, ui=True, **_ANGLE)
    pitch_freq_radps: float = param(1.0, unit="rad/s", lo=0.0, hi=20.0, label="Pitch frequency",
                                    group="References", help="eq. 26", step=0.05, ui=True)
    pitch_phase_rad: float = param(math.pi / 2, lo=-math.pi, hi=math.pi, label="Pitch phase",
                                   group="References", help="eq. 26", step=1.0, ui=True, **_ANGLE)
    pitch_offset_rad: float = param(0.0, lo=-1.0, hi=1.0, label="Pitch offset",
                                    group="References", help="eq. 26", **_ANGLE)
    yaw_amp_rad: float = param(0.0, lo=0.0, hi=3.2, label="Yaw amplitude", group="References",
                               help="eq. 27", **_ANGLE)
    yaw_freq_radps: float = param(0.0, unit="rad/s", lo=0.0, hi=20.0, label="Yaw frequency",
                                  group="References", help="eq. 27")
    yaw_phase_rad: float = param(0.0, lo=-math.pi, hi=math.pi, label="Yaw phase",
                                 group="References", help="eq. 27", **_ANGLE)
    yaw_setpoint_rad: float = param(math.pi / 6, lo=-math.pi, hi=math.pi, label="Yaw set-point",
                                    group="References", help="eq. 27", step=1.0, ui=True,
                                    **_ANGLE)
    alt_target_m: float = param(10.0, unit="m", lo=0.0, hi=100.0, label="Altitude target",
                                group="References", help="eq. 28: the climb ends here",
                                step=0.5, ui=True)
    alt_climb_time_s: float = param(65.0, unit="s", lo=1.0, hi=3600.0, label="Climb time",
                                    group="References", help="eq. 28: time to reach the target",
                                    step=1.0, ui=True)


@dataclass(frozen=True)
class SimConfig:
    """Everything a run depends on besides its seed."""

    quad: QuadParams = field(default_factory=QuadParams)
    tether: TetherParams = field(default_factory=TetherParams)
    wind: WindParams = field(default_factory=WindParams)
    gains: PIDAGains = field(default_factory=PIDAGains)
    estimator: EstimatorParams = field(default_factory=EstimatorParams)
    twin_params: TwinParams = field(default_factory=TwinParams)
    dither: DitherParams = field(default_factory=DitherParams)
    refs: References = field(default_factory=References)
    plant: str = param("linear", choices=PLANTS, label="Plant", group="Plant",
                       help="linear: the paper's SISO double integrators; nonlinear: 6-DOF",
                       ui=True)
    sample_time_s: float = 0.02
    # At most 16: a 1.25 ms RK4 step is far below what the 6-DOF plant needs (halving the default
    # 10 ms step changes a trajectory by < 0.1 %), and the cap bounds a live step's cost.
    physics_substeps: int = param(2, lo=1, hi=16, integer=True, label="RK4 substeps",
                                  group="Plant", help="RK4 steps per control step (nonlinear)")
    noise_deg: float = param(0.5, unit="deg", lo=0.0, hi=10.0, label="Angle noise",
                             group="Plant", help="uniform sensor noise amplitude on the angles",
                             step=0.05, ui=True)
    noise_alt_m: float = param(0.002, unit="m", lo=0.0, hi=1.0, label="Altitude noise",
                               group="Plant", help="uniform sensor noise amplitude on altitude")
    twin: bool = param(False, label="Twin", group="Comparison",
                       help="fly the comparison flight in lockstep")

    def twin_config(self) -> SimConfig:
        """The config the comparison flight flies: fixed gain, or its own estimator settings."""
        t = self.twin_params
        if t.control == "fixed":
            return replace(self, estimator=replace(self.estimator, adaptive=False))
        est = replace(self.estimator, estimator=t.estimator, model_structure=t.model_structure,
                      forgetting=t.forgetting, adaptive=True)
        return replace(self, estimator=est)


@dataclass(frozen=True)
class ParamSpec:
    """One flat parameter's declaration, as read from its dataclass field."""

    name: str
    section: str
    attr: str
    kind: str  # "number", "integer", "boolean" or "choice"
    default: Any
    unit: str
    lo: float | None
    hi: float | None
    choices: tuple[str, ...] | None
    label: str
    group: str
    help: str
    display_unit: str
    display_scale: float
    step: float | None
    live: bool
    ui: bool

    def as_dict(self) -> dict[str, Any]:
        """JSON-ready form, as served by ``GET /api/spec``."""
        return {
            "name": self.name, "kind": self.kind, "default": self.default, "unit": self.unit,
            "min": self.lo, "max": self.hi,
            "choices": list(self.choices) if self.choices is not None else None,
            "label": self.label, "group": self.group, "help": self.help,
            "display_unit": self.display_unit, "display_scale": self.display_scale,
            "step": self.step, "live": self.live, "ui": self.ui,
        }


_SECTIONS: dict[str, type] = {
    "": SimConfig, "quad": QuadParams, "tether": TetherParams, "wind": WindParams,
    "gains": PIDAGains, "estimator": EstimatorParams, "twin_params": TwinParams,
    "dither": DitherParams, "refs": References,
}


def _build_spec() -> dict[str, ParamSpec]:
    out: dict[str, ParamSpec] = {}
    for section, cls in _SECTIONS.items():
        for f in fields(cls):
            meta = f.metadata
            if "unit" not in meta:
                continue  # an internal constant, not a flat parameter
            default = f.default if f.default is not MISSING else None
            if meta["choices"] is not None:
                kind = "choice"
            elif isinstance(default, bool):
                kind = "boolean"
            elif meta["integer"]:
                kind = "integer"
            else:
                kind = "number"
            name = meta["flat"] or f.name
            out[name] = ParamSpec(
                name=name, section=section, attr=f.name, kind=kind, default=default,
                unit=meta["unit"], lo=meta["lo"], hi=meta["hi"], choices=meta["choices"],
                label=meta["label"] or name, group=meta["group"], help=meta["help"],
                display_unit=meta["display_unit"], display_scale=meta["display_scale"],
                step=meta["step"], live=meta["live"], ui=meta["ui"],
            )
    return out


#: The order the UIs show the groups in: what a lesson changes first.
GROUP_ORDER: tuple[str, ...] = ("Tether & wind", "References", "Identification", "Comparison",
                                "Excitation", "Plant", "Controller")

#: Every flat parameter's declaration, by flat name, grouped in GROUP_ORDER.
SPEC: dict[str, ParamSpec] = dict(sorted(
    _build_spec().items(),
    key=lambda item: GROUP_ORDER.index(item[1].group) if item[1].group in GROUP_ORDER
    else len(GROUP_ORDER)))

# Derived views of SPEC, for the validator and for callers that need one aspect.
FLAT_PARAMS: dict[str, tuple[str, str]] = {n: (s.section, s.attr) for n, s in SPEC.items()}
RANGES: dict[str, tuple[float, float]] = {
    n: (s.lo, s.hi) for n, s in SPEC.items() if s.lo is not None and s.hi is not None}
CHOICES: dict[str, tuple[str, ...]] = {
    n: s.choices for n, s in SPEC.items() if s.choices is not None}
BOOLEANS: frozenset[str] = frozenset(n for n, s in SPEC.items() if s.kind == "boolean")
INTEGERS: frozenset[str] = frozenset(n for n, s in SPEC.items() if s.kind == "integer")


def spec_dicts() -> list[dict[str, Any]]:
    """Every parameter's declaration as plain dictionaries (``GET /api/spec``)."""
    return [s.as_dict() for s in SPEC.values()]


def _as_number(name: str, value: Any) -> float:
    """``value`` as a finite float, or ``ValueError`` naming ``name`` (never echoing the value)."""
    if isinstance(value, bool) or not isinstance(value, int | float):
        raise ValueError(f"{name}: must be a number")
    try:
        number = float(value)
    except OverflowError:
        raise ValueError(f"{name}: out of range") from None
    if not math.isfinite(number):
        raise ValueError(f"{name}: must be finite")
    return number


def _check_value(name: str, value: Any) -> Any:
    """Return ``value`` coerced to the field's type, or raise ``ValueError`` naming the field."""
    spec = SPEC[name]
    if spec.kind == "choice":
        if not isinstance(value, str) or value not in spec.choices:  # type: ignore[operator]
            raise ValueError(f"{name}: must be one of {', '.join(spec.choices or ())}")
        return value
    if spec.kind == "boolean":
        if not isinstance(value, bool):
            raise ValueError(f"{name}: must be a boolean")
        return value
    number = _as_number(name, value)
    lo, hi = RANGES[name]
    if not lo <= number <= hi:
        raise ValueError(f"{name}: must be between {lo:g} and {hi:g}")
    if spec.kind == "integer":
        if number != int(number):
            raise ValueError(f"{name}: must be an integer")
        return int(number)
    return number


# Degrees are accepted only at the edge, for labelled UI and CLI use; they become radians here.
DEGREE_ALIASES: dict[str, str] = {"wind_dir_deg": "wind_dir_rad"}


def apply_changes(config: SimConfig, changes: dict[str, Any]) -> SimConfig:
    """Return a new config with the flat ``changes`` applied; ``config`` is never modified.

    Raises
    ------
    ValueError
        If a name is unknown or a value is of the wrong type, not finite or out of range. The message
        starts with the field's name and never repeats the value. Nothing is applied unless every
        change is valid.
    """
    grouped: dict[str, dict[str, Any]] = {}
    for name, value in changes.items():
        if name in DEGREE_ALIASES:
            target = SPEC[DEGREE_ALIASES[name]]
            number = _as_number(name, value)
            lo, hi = (v * target.display_scale for v in (target.lo, target.hi))  # type: ignore[operator]
            if not lo <= number <= hi:
                raise ValueError(f"{name}: must be between {lo:g} and {hi:g}")
            name, value = target.name, min(max(math.radians(number), target.lo), target.hi)
        if name not in SPEC:
            raise ValueError("params: unknown parameter name")
        section, attr = FLAT_PARAMS[name]
        grouped.setdefault(section, {})[attr] = _check_value(name, value)
    top = dict(grouped.pop("", {}))
    for section, attrs in grouped.items():
        top[section] = replace(getattr(config, section), **attrs)
    new = replace(config, **top)
    validate(new)
    return new


def validate(config: SimConfig) -> None:
    """Check what single-field ranges cannot express.

    A tether too heavy for the motors is not refused: the quad climbs until its thrust runs out
    (see :func:`climb_limit_m`), which is physics a student should see.
    """
    if config.sample_time_s <= 0:
        raise ValueError("sample_time_s: must be positive")


def climb_limit_m(config: SimConfig) -> float:
    """The altitude above which the rotors at ``omega_max`` can no longer carry m0 + rho h.

    Hover needs 4 b omega^2 = m g with m = m0 + rho h (eq. 24), so the ceiling is
    h = (4 b omega_max^2 / g - m0) / rho; infinite without a tether, 0 if even m0 is too heavy.
    """
    q, rho = config.quad, config.tether.density_kg_per_m
    liftable_kg = 4.0 * q.thrust_coeff_N_s2 * q.omega_max_radps**2 / q.g_mps2
    if liftable_kg <= q.mass0_kg:
        return 0.0
    return math.inf if rho <= 0.0 else (liftable_kg - q.mass0_kg) / rho


def flat_params(config: SimConfig) -> dict[str, Any]:
    """The current value of every flat parameter, keyed as in :data:`SPEC`."""
    out: dict[str, Any] = {}
    for name, (section, attr) in FLAT_PARAMS.items():
        holder = config if section == "" else getattr(config, section)
        out[name] = getattr(holder, attr)
    out["wind_dir_deg"] = math.degrees(config.wind.dir_rad)
    return out
