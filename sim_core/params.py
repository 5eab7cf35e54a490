"""Immutable parameter objects, SI units, units in the names.

Every physical constant of the paper lives here once (Table 1, Table 2, the sample time implied by
eq. 22 and the mass law of eq. 24). A parameter change never mutates one of these objects: it builds
a new one with :func:`dataclasses.replace`, validated by :func:`validate`, and the simulation swaps it
in between two steps.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field, fields, replace
from typing import Any

CHANNELS: tuple[str, ...] = ("roll", "pitch", "yaw", "alt")
TURBULENCE_LEVELS: tuple[str, ...] = ("none", "light", "moderate", "severe")
PLANTS: tuple[str, ...] = ("linear", "nonlinear")
GAIN_SOURCES: tuple[str, ...] = ("b1", "b_mean")


@dataclass(frozen=True)
class QuadParams:
    """Vehicle constants (paper Table 1) plus the motor limits the paper leaves out.

    The motor limit of 1300 rad/s gives a thrust-to-weight ratio of 1.65 at the 4 kg the quad weighs
    at 10 m (hover there needs 1010.9 rad/s), so the paper's climb keeps about 290 rad/s of
    attitude authority on every rotor.
    """

    mass0_kg: float = 2.0
    g_mps2: float = 9.81
    thrust_coeff_N_s2: float = 9.6e-6
    torque_coeff_N_m_s2: float = 1.24e-7
    arm_length_m: float = 0.25
    Ixx_kg_m2: float = 8.945e-3
    Iyy_kg_m2: float = 8.945e-3
    Izz_kg_m2: float = 0.0165
    Ir_kg_m2: float = 1.28e-4
    omega_max_radps: float = 1300.0
    omega_min_radps: float = 0.0
    drag_area_m2: float = 0.1
    air_density_kg_per_m3: float = 1.225


@dataclass(frozen=True)
class TetherParams:
    """A straight tether from a ground anchor; eq. 24 with rho = 0.2 kg/m."""

    density_kg_per_m: float = 0.2
    anchor_x_m: float = 0.0
    anchor_y_m: float = 0.0


@dataclass(frozen=True)
class WindParams:
    """Mean wind, Dryden turbulence (MIL-F-8785C low altitude) and a discrete 1-cosine gust.

    Directions are the heading the wind blows toward, measured in the world frame from +x toward +y
    (x north, y west, z up), in radians.
    """

    speed_mps: float = 0.0
    dir_rad: float = 0.0
    turbulence: str = "none"
    gust_amplitude_mps: float = 0.0
    gust_start_s: float = 10.0
    gust_length_s: float = 2.0
    min_airspeed_mps: float = 1.0


@dataclass(frozen=True)
class PIDAGains:
    """PID-A gains of eq. 23 (paper Table 2) and the filters a real loop needs.

    The derivative and acceleration of the error come from a second-order state-variable filter of
    natural frequency ``deriv_filter_radps``: twice differencing a +-0.5 degree noisy signal at 50 Hz
    would otherwise dominate the motor commands.
    """

    Kp: float = 90.0
    Kd: float = 15.0
    Ki: float = 60.0
    Ka: float = 0.2
    deriv_filter_radps: float = 40.0
    deriv_filter_zeta: float = 0.8
    integral_limit: float = 5.0


@dataclass(frozen=True)
class EstimatorParams:
    """Plackett RLS (eqs. 18-19) per channel, and the safety band on the adaptive gain M.

    ``gain_source`` chooses the numerator estimate behind M: ``"b1"`` is the paper's
    M = (T^2/2) / b1_hat; ``"b_mean"`` uses (b1_hat + b2_hat) / 2, which is far better determined
    when u(k-1) and u(k-2) are nearly equal.
    """

    p0: float = 1e6
    forgetting: float = 1.0
    covariance_trace_max: float = 1e8
    gain_source: str = "b_mean"
    prefilter_radps: float = 10.0
    M_band: float = 2.0
    adapt_after_s: float = 2.0
    M_slew_per_s: float = 0.5
    adaptive: bool = True


@dataclass(frozen=True)
class References:
    """Reference inputs, eqs. 25-28, each with amplitude, angular frequency, phase and offset."""

    roll_amp_rad: float = 1.0
    roll_freq_radps: float = 2.0
    roll_phase_rad: float = 0.0
    roll_offset_rad: float = 0.0
    pitch_amp_rad: float = 1.0
    pitch_freq_radps: float = 1.0
    pitch_phase_rad: float = math.pi / 2
    pitch_offset_rad: float = 0.0
    yaw_amp_rad: float = 0.0
    yaw_freq_radps: float = 0.0
    yaw_phase_rad: float = 0.0
    yaw_setpoint_rad: float = math.pi / 6
    alt_target_m: float = 10.0
    alt_climb_time_s: float = 65.0


@dataclass(frozen=True)
class SimConfig:
    """Everything a run depends on besides its seed."""

    quad: QuadParams = field(default_factory=QuadParams)
    tether: TetherParams = field(default_factory=TetherParams)
    wind: WindParams = field(default_factory=WindParams)
    gains: PIDAGains = field(default_factory=PIDAGains)
    estimator: EstimatorParams = field(default_factory=EstimatorParams)
    refs: References = field(default_factory=References)
    plant: str = "linear"
    sample_time_s: float = 0.02
    physics_substeps: int = 2
    noise_deg: float = 0.5
    noise_alt_m: float = 0.002
    twin: bool = False


# Flat names used by set_params, the CLI, the REST API and the dashboard, mapped to where they live.
# A name maps to (section, attribute); section "" is SimConfig itself.
FLAT_PARAMS: dict[str, tuple[str, str]] = {
    "plant": ("", "plant"),
    "noise_deg": ("", "noise_deg"),
    "noise_alt_m": ("", "noise_alt_m"),
    "physics_substeps": ("", "physics_substeps"),
    "twin": ("", "twin"),
    "tether_density_kg_per_m": ("tether", "density_kg_per_m"),
    "wind_speed_mps": ("wind", "speed_mps"),
    "wind_dir_rad": ("wind", "dir_rad"),
    "turbulence": ("wind", "turbulence"),
    "gust_amplitude_mps": ("wind", "gust_amplitude_mps"),
    "gust_start_s": ("wind", "gust_start_s"),
    "gust_length_s": ("wind", "gust_length_s"),
    "forgetting": ("estimator", "forgetting"),
    "adaptive": ("estimator", "adaptive"),
    "gain_source": ("estimator", "gain_source"),
    "M_band": ("estimator", "M_band"),
    "prefilter_radps": ("estimator", "prefilter_radps"),
    "adapt_after_s": ("estimator", "adapt_after_s"),
    "M_slew_per_s": ("estimator", "M_slew_per_s"),
    "p0": ("estimator", "p0"),
    "Kp": ("gains", "Kp"),
    "Kd": ("gains", "Kd"),
    "Ki": ("gains", "Ki"),
    "Ka": ("gains", "Ka"),
    "deriv_filter_radps": ("gains", "deriv_filter_radps"),
    "omega_max_radps": ("quad", "omega_max_radps"),
    "mass0_kg": ("quad", "mass0_kg"),
}
for _f in fields(References):
    FLAT_PARAMS[_f.name] = ("refs", _f.name)

# Inclusive numeric ranges; a value outside is refused with the field's name and the reason.
RANGES: dict[str, tuple[float, float]] = {
    "noise_deg": (0.0, 10.0),
    "noise_alt_m": (0.0, 1.0),
    "physics_substeps": (1, 64),
    "tether_density_kg_per_m": (0.0, 2.0),
    "wind_speed_mps": (0.0, 30.0),
    "wind_dir_rad": (-2 * math.pi, 2 * math.pi),
    "gust_amplitude_mps": (0.0, 30.0),
    "gust_start_s": (0.0, 1e6),
    "gust_length_s": (0.05, 120.0),
    "forgetting": (0.9, 1.0),
    "M_band": (1.0, 100.0),
    "prefilter_radps": (0.0, 150.0),
    "adapt_after_s": (0.0, 600.0),
    "M_slew_per_s": (0.0, 100.0),
    "p0": (1e-3, 1e12),
    "Kp": (0.0, 1e4),
    "Kd": (0.0, 1e4),
    "Ki": (0.0, 1e4),
    "Ka": (0.0, 1e2),
    "deriv_filter_radps": (1.0, 150.0),
    "omega_max_radps": (100.0, 5000.0),
    "mass0_kg": (0.1, 50.0),
    "roll_amp_rad": (0.0, 1.5),
    "pitch_amp_rad": (0.0, 1.5),
    "yaw_amp_rad": (0.0, 3.2),
    "roll_freq_radps": (0.0, 20.0),
    "pitch_freq_radps": (0.0, 20.0),
    "yaw_freq_radps": (0.0, 20.0),
    "roll_phase_rad": (-2 * math.pi, 2 * math.pi),
    "pitch_phase_rad": (-2 * math.pi, 2 * math.pi),
    "yaw_phase_rad": (-2 * math.pi, 2 * math.pi),
    "roll_offset_rad": (-1.0, 1.0),
    "pitch_offset_rad": (-1.0, 1.0),
    "yaw_setpoint_rad": (-math.pi, math.pi),
    "alt_target_m": (0.0, 100.0),
    "alt_climb_time_s": (0.1, 3600.0),
}
CHOICES: dict[str, tuple[str, ...]] = {
    "plant": PLANTS,
    "turbulence": TURBULENCE_LEVELS,
    "gain_source": GAIN_SOURCES,
}
BOOLEANS: frozenset[str] = frozenset({"adaptive", "twin"})
INTEGERS: frozenset[str] = frozenset({"physics_substeps"})


def _check_value(name: str, value: Any) -> Any:
    """Return ``value`` coerced to the field's type, or raise ``ValueError`` naming the field."""
    if name in CHOICES:
        if not isinstance(value, str) or value not in CHOICES[name]:
            raise ValueError(f"{name}: must be one of {', '.join(CHOICES[name])}, got {value!r}")
        return value
    if name in BOOLEANS:
        if not isinstance(value, bool):
            raise ValueError(f"{name}: must be a boolean, got {value!r}")
        return value
    if isinstance(value, bool) or not isinstance(value, int | float):
        raise ValueError(f"{name}: must be a number, got {type(value).__name__}")
    if not math.isfinite(value):
        raise ValueError(f"{name}: must be finite")
    lo, hi = RANGES[name]
    if not lo <= value <= hi:
        raise ValueError(f"{name}: must be between {lo:g} and {hi:g}, got {value:g}")
    if name in INTEGERS:
        if float(value) != int(value):
            raise ValueError(f"{name}: must be an integer, got {value!r}")
        return int(value)
    return float(value)


# Degrees are accepted only at the edge, for labelled UI and CLI use; they become radians here.
DEGREE_ALIASES: dict[str, str] = {"wind_dir_deg": "wind_dir_rad"}


def apply_changes(config: SimConfig, changes: dict[str, Any]) -> SimConfig:
    """Return a new config with the flat ``changes`` applied; ``config`` is never modified.

    Raises
    ------
    ValueError
        If a name is unknown or a value is of the wrong type, not finite or out of range. The message
        starts with the field's name. Nothing is applied unless every change is valid.
    """
    grouped: dict[str, dict[str, Any]] = {}
    for name, value in changes.items():
        if name in DEGREE_ALIASES:
            if isinstance(value, bool) or not isinstance(value, int | float):
                raise ValueError(f"{name}: must be a number, got {type(value).__name__}")
            if not math.isfinite(value):
                raise ValueError(f"{name}: must be finite")
            if not -360.0 <= value <= 360.0:
                raise ValueError(f"{name}: must be between -360 and 360, got {value:g}")
            name, value = DEGREE_ALIASES[name], math.radians(value)
        if name not in FLAT_PARAMS:
            raise ValueError(f"{name}: unknown parameter")
        section, attr = FLAT_PARAMS[name]
        grouped.setdefault(section, {})[attr] = _check_value(name, value)
    top = dict(grouped.pop("", {}))
    for section, attrs in grouped.items():
        top[section] = replace(getattr(config, section), **attrs)
    new = replace(config, **top)
    validate(new)
    return new


def validate(config: SimConfig) -> None:
    """Check cross-field consistency that single-field ranges cannot express."""
    q = config.quad
    hover_4kg = math.sqrt((q.mass0_kg + config.tether.density_kg_per_m * config.refs.alt_target_m)
                          * q.g_mps2 / (4 * q.thrust_coeff_N_s2))
    if q.omega_max_radps <= hover_4kg:
        raise ValueError(
            f"omega_max_radps: {q.omega_max_radps:g} rad/s cannot hover the quad at the altitude "
            f"target (needs more than {hover_4kg:.1f} rad/s)"
        )
    if config.sample_time_s <= 0:
        raise ValueError("sample_time_s: must be positive")


def flat_params(config: SimConfig) -> dict[str, Any]:
    """The current value of every flat parameter, keyed as in :data:`FLAT_PARAMS`."""
    out: dict[str, Any] = {}
    for name, (section, attr) in FLAT_PARAMS.items():
        holder = config if section == "" else getattr(config, section)
        out[name] = getattr(holder, attr)
    out["wind_dir_deg"] = math.degrees(config.wind.dir_rad)
    return out
