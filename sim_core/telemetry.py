"""The one telemetry schema: every signal's name, unit and meaning.

The same names are CSV columns, websocket fields and chart trace names. Fields of the comparison
flight (the twin: fixed gain, or adaptive with its own estimator) carry the ``twin_`` prefix,
whatever it flies, so the names stay one schema; the meaning strings say which control it flies.
The time column is shared.
"""

from __future__ import annotations

import functools
from dataclasses import dataclass

from .params import CHANNELS

CHANNEL_UNITS: dict[str, str] = {"roll": "rad", "pitch": "rad", "yaw": "rad", "alt": "m"}
INPUT_UNIT = "rad/s"

FAULT_NAN = 1
FAULT_SATURATION = 2
FAULT_GROUND = 4
FAULT_ATTITUDE = 8
FAULT_BAND = 16
FAULT_BITS: dict[str, int] = {
    "nan": FAULT_NAN,
    "saturation": FAULT_SATURATION,
    "ground": FAULT_GROUND,
    "attitude": FAULT_ATTITUDE,
    "band": FAULT_BAND,
}


#: The fields each channel has: (key, name template, unit template, meaning template). The key
#: names the field in the engine's frame (:data:`sim_core.layout.FRAME_CH`).
CHANNEL_FIELDS: tuple[tuple[str, str, str, str], ...] = (
    ("y", "{ch}", "{unit}", "true {ch}"),
    ("ref", "{ch}_ref", "{unit}", "{ch} reference (eqs. 25-28)"),
    ("meas", "{ch}_meas", "{unit}", "measured {ch}, with sensor noise"),
    ("u", "u_{ch}", "{input}", "{ch} channel input: rotor-speed deviation, u = Gc M"),
    ("a1", "a1_{ch}", "1", "identified a1 of the {ch} ARX model (eq. 14)"),
    ("a2", "a2_{ch}", "1", "identified a2 of the {ch} ARX model (eq. 14)"),
    ("b1", "b1_{ch}", "{unit}/({input})", "identified b1 of the {ch} ARX model"),
    ("b2", "b2_{ch}", "{unit}/({input})", "identified b2 of the {ch} ARX model"),
    ("b1_model", "b1_model_{ch}", "{unit}/({input})",
     "linearised-model b1 = K T^2/2 of {ch} at the current mass (eqs. 3-6, 22)"),
    ("M", "M_{ch}", "({input})/{unit}/s^2", "adaptive gain M of {ch} in use"),
    ("M_ideal", "M_ideal_{ch}", "({input})/{unit}/s^2",
     "ideal gain M* = 1/K of {ch} at the true current mass"),
    ("trace_P", "trace_P_{ch}", "1",
     "trace of the {ch} estimator's covariance (normalised parameters)"),
    ("residual", "residual_{ch}", "{unit}", "a-priori residual of the {ch} estimator"),
    ("band_hit", "band_hit_{ch}", "bool",
     "1 when the safety band, not the estimate, sets M of {ch}"),
    ("frozen", "frozen_{ch}", "bool",
     "1 when {ch} identification is frozen (saturation, ground contact, rotors far from "
     "the trim)"),
)
CHANNEL_FIELD_KEYS: tuple[str, ...] = tuple(f[0] for f in CHANNEL_FIELDS)


def channel_field_name(key: str, channel: str) -> str:
    """The telemetry name of channel field ``key`` (e.g. ``ref``) of ``channel``."""
    return next(t for k, t, _, _ in CHANNEL_FIELDS if k == key).format(ch=channel)


@dataclass(frozen=True)
class Field:
    """One telemetry signal."""

    name: str
    unit: str
    meaning: str


def _flight_fields() -> list[Field]:
    out = [
        Field("mass_kg", "kg", "total mass carried, m = m0 + rho h (eq. 24)"),
        Field("tether_length_m", "m", "straight-line tether length from the anchor"),
        Field("tether_density_kg_per_m", "kg/m", "tether linear density rho"),
        Field("tether_force_N", "N", "tether weight pulling the quad toward the anchor"),
    ]
    for ch in CHANNELS:
        unit = CHANNEL_UNITS[ch]
        for _key, template, field_unit, meaning in CHANNEL_FIELDS:
            out.append(Field(template.format(ch=ch),
                             field_unit.format(unit=unit, input=INPUT_UNIT),
                             meaning.format(ch=ch)))
    out += [Field(f"omega_{i}_radps", "rad/s", f"rotor {i} speed") for i in range(1, 5)]
    out += [
        Field("x_m", "m", "position x, world frame (x north, y west, z up)"),
        Field("y_m", "m", "position y, world frame"),
        Field("z_m", "m", "position z (height), world frame"),
        Field("vx_mps", "m/s", "velocity x, world frame"),
        Field("vy_mps", "m/s", "velocity y, world frame"),
        Field("vz_mps", "m/s", "velocity z, world frame"),
        Field("wind_x_mps", "m/s", "wind velocity x (mean + turbulence + gust), world frame"),
        Field("wind_y_mps", "m/s", "wind velocity y, world frame"),
        Field("wind_z_mps", "m/s", "wind velocity z, world frame"),
        Field("fault", "bits",
              "fault flags: 1 NaN state, 2 motor saturation, 4 ground, 8 attitude, 16 M band"),
    ]
    return out


FLIGHT_FIELDS: tuple[Field, ...] = tuple(_flight_fields())
TIME_FIELD = Field("t_s", "s", "simulated time")
TWIN_PREFIX = "twin_"


@functools.lru_cache(maxsize=32)
def schema(twin: bool = True, twin_label: str = "fixed gain") -> tuple[Field, ...]:
    """All fields of a frame, in column order; the twin's come last with the ``twin_`` prefix.

    ``twin_label`` says what the twin flies ("fixed gain", "adaptive, kalman, known-a"); it goes
    into the meaning strings only, never into the names.
    """
    out = (TIME_FIELD, *FLIGHT_FIELDS)
    if twin:
        out += tuple(
            Field(TWIN_PREFIX + f.name, f.unit, f"twin ({twin_label}): {f.meaning}")
            for f in FLIGHT_FIELDS
        )
    return out


@functools.lru_cache(maxsize=2)
def field_names(twin: bool = True) -> tuple[str, ...]:
    """Column names in frame order."""
    return tuple(f.name for f in schema(twin))


def schema_dicts(twin: bool = True, twin_label: str = "fixed gain") -> list[dict[str, str]]:
    """The schema as plain dictionaries, for JSON."""
    return [{"name": f.name, "unit": f.unit, "meaning": f.meaning}
            for f in schema(twin, twin_label)]


FLIGHT_NAMES: tuple[str, ...] = tuple(f.name for f in FLIGHT_FIELDS)
#: Offset of each flight field in a frame's flight block: the engine fills frames by these names.
FLIGHT_INDEX: dict[str, int] = {name: i for i, name in enumerate(FLIGHT_NAMES)}
