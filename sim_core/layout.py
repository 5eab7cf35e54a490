"""The engine's rows, declared once: ordered named fields with sizes.

Every array the compiled engine reads or writes by offset is declared here as a :class:`Layout`:
a flight's parameters and state, a member's environment, the metric accumulators and the
recorded frame. Everything else is derived from these declarations: the offsets the compiled
code reads (``FP.rho``, a namedtuple of ints that numba freezes as constants), the sizes, the
packers that build a row from named values and the named views that read one back. Adding a
parameter is one line here and the code that uses it.

The recorded frame's slots are telemetry's flight fields themselves (:data:`FRAME`), in
:data:`sim_core.telemetry.FLIGHT_FIELDS` order; :data:`FRAME_CH` gives, per channel field, the
slot of each channel.
"""

from __future__ import annotations

from collections import namedtuple
from collections.abc import Mapping, Sequence
from typing import Any

import numpy as np

from .params import CHANNELS, SPEC
from .telemetry import CHANNEL_FIELD_KEYS, FLIGHT_NAMES, channel_field_name


class Layout:
    """Ordered named fields of one row, each of a given size.

    Parameters
    ----------
    name : str
        What the row is, for error messages.
    fields : sequence of (str, int)
        Field names (identifiers) and sizes, in row order.

    Attributes
    ----------
    at : namedtuple of int
        The offset of each field, by name (numba reads it as a tuple of constants).
    sizes : namedtuple of int
        The size of each field.
    size : int
        The row's length.
    """

    def __init__(self, name: str, fields: Sequence[tuple[str, int]]) -> None:
        names = [f for f, _ in fields]
        if len(set(names)) != len(names):
            raise ValueError(f"{name}: a field is declared twice")
        offsets, o = [], 0
        for _, size in fields:
            offsets.append(o)
            o += size
        self.name = name
        self.fields: tuple[tuple[str, int], ...] = tuple(fields)
        self.at = namedtuple(f"{name}_offsets", names)(*offsets)
        self.sizes = namedtuple(f"{name}_sizes", names)(*(s for _, s in fields))
        self.size = o

    def __repr__(self) -> str:
        return f"Layout({self.name!r}, {len(self.fields)} fields, {self.size} slots)"

    def slice(self, field: str) -> slice:
        """The slots of ``field``."""
        o = getattr(self.at, field)
        return slice(o, o + getattr(self.sizes, field))

    def view(self, row: np.ndarray, field: str) -> np.ndarray:
        """The slots of ``field`` in ``row`` (..., size) as a view (last axis)."""
        return row[..., self.slice(field)]

    def pack(self, values: Mapping[str, Any], *, dtype: Any = float) -> np.ndarray:
        """A row from named values; fields not given are 0.

        Raises
        ------
        KeyError
            For a name that is not a field of this layout.
        ValueError
            For a value whose size is not its field's.
        """
        row = np.zeros(self.size, dtype=dtype)
        for field, value in values.items():
            if field not in self.at._fields:
                raise KeyError(f"{self.name}: no field {field!r}")
            s = self.slice(field)
            v = np.asarray(value, dtype=dtype).ravel()
            if v.size not in (1, s.stop - s.start):
                raise ValueError(f"{self.name}.{field}: takes {s.stop - s.start} values")
            row[s] = v
        return row

    def unpack(self, row: np.ndarray) -> dict[str, Any]:
        """The named values of ``row``: floats for fields of size 1, arrays otherwise."""
        out: dict[str, Any] = {}
        for field, size in self.fields:
            v = row[self.slice(field)]
            out[field] = v[0].item() if size == 1 else v.copy()
        return out


def _flat(*groups: Sequence[tuple[str, int]]) -> list[tuple[str, int]]:
    return [f for g in groups for f in g]


#: Standard normals the wind filter draws per step: 1 for the first-order u filter, 2 each for
#: v and w (:mod:`sim_core.wind`).
DRAWS_PER_STEP = 5

#: The live draws' row: each stream's columns in a block of rows (see :func:`live_step`).
LIVE_DRAWS = Layout("live_draws", [("noise", 4), ("normals", DRAWS_PER_STEP), ("dither", 4)])
#: The live draws' cursor: each stream's next row, the steps the dither's sign still holds, and
#: its period in steps.
LIVE_CURSOR = Layout("live_cursor", [("noise", 1), ("normals", 1), ("dither", 1),
                                     ("dither_left", 1), ("dither_period", 1)])
#: The live draws' settings and state: the noise's amplitudes, the dither's, its present signs.
LIVE_SETTINGS = Layout("live_settings", [("noise_scale", 4), ("dither_amps", 4),
                                         ("dither_sign", 4)])

#: A cable's float parameters (SI units).
CABLE_PARAMS = Layout("cable_params", [
    ("density_kg_per_m", 1),  # mass per unstretched metre
    ("diameter_m", 1),  # drag diameter
    ("Cd_normal", 1),  # cross-flow drag coefficient, on the projected area d l0
    ("Cd_tangential", 1),  # axial skin-friction coefficient, on the wetted area pi d l0
    ("EA_N", 1),  # axial stiffness
    ("damping_ratio", 1),  # zeta of the segments' odd-even axial mode (MoorDyn's -BA)
    ("air_density_kg_per_m3", 1),
    ("g_mps2", 1),
    ("friction_coeff", 1),  # Coulomb friction of a node on the ground
    ("winch_speed_mps", 1),  # the winch's pay-out and reel-in speed limit
    ("winch_slack", 1),  # paid-out length over the straight anchor-quad distance, minus 1
    ("min_length_m", 1),  # the winch never reels in below this
    ("anchor_x_m", 1), ("anchor_y_m", 1),  # the winch, on the ground (z = 0)
])
#: The most segments a cable may have (the parameter's declared top), which sizes its state.
MAX_CABLE_NODES = int(SPEC["tether_nodes"].hi)

#: A flight's float parameters, every constant of its step in SI units.
FLIGHT_PARAMS = Layout("flight_params", _flat(
    [("T_s", 1), ("m0_kg", 1), ("g_mps2", 1), ("thrust_coeff", 1), ("torque_coeff", 1),
     ("arm_m", 1), ("Ixx", 1), ("Iyy", 1), ("Izz", 1), ("Ir", 1)],
    [("rho_kg_per_m", 1), ("anchor_x_m", 1), ("anchor_y_m", 1)],
    [("half_rho_cda", 1)],  # wind drag: 0.5 rho_air C_d A
    [("gain_coef", 4),  # K / Omega per channel (the altitude one also times m)
     ("M_nom", 4),  # 1/K at m0: the fixed-gain M
     ("b0", 4)],  # the model's b1 at m0, by which b is normalised
    [("omega_min_radps", 1), ("omega_max_radps", 1)],
    # The estimator: its row method's parameters, the trace bound, Kalman Q and R.
    [("forgetting", 1), ("trace_max", 1), ("trace_min", 1), ("efra_alpha", 1),
     ("efra_beta", 1), ("efra_delta", 1), ("nlms_step", 1), ("p0", 1), ("kalman_q", 4),
     ("kalman_r", 4)],
    # The adaptive gain M: the band (the last resort) around the physically possible range.
    [("M_min", 4), ("M_max", 4), ("adapt_after_s", 1), ("M_slew_per_s", 1),
     ("rotor_spread_max", 1)],
    # PID-A (eq. 23): the derivative filter's ZOH (F, G), omega_d^2 and 2 zeta omega_d.
    [("pid_F", 4), ("pid_G", 2), ("pid_w2", 1), ("pid_2zw", 1), ("Kp", 1), ("Ki", 1),
     ("Kd", 1), ("Ka", 1), ("integral_limit", 1)],
    [("prefilter", 5)],  # b0 b1 b2 a1 a2 of the identification prefilter
    # Rotor aerodynamics (RotorPy's H-force and blade flapping) and the motors' lag.
    [("rotor_drag_xy", 1), ("rotor_drag_z", 1), ("flap_coeff", 1), ("motor_tau_s", 1)],
    # The cable: where it is attached (body FRD from the centre of gravity), its parameters.
    [("attach_m", 3), ("cable", CABLE_PARAMS.size)],
))

#: A flight's integer parameters and codes.
FLIGHT_CODES = Layout("flight_codes", [
    ("plant", 1),  # 0 linear, 1 nonlinear
    ("estimator", 1),  # the index of the estimator in params.ESTIMATORS
    ("n_params", 1),  # 4 (arx4) or 2 (known-a)
    ("gain_source", 1),  # 0 b1, 1 (b1 + b2) / 2
    ("adaptive", 1), ("prefilter", 1), ("hold_steps", 1), ("substeps", 1), ("window", 1),
    ("member", 1),  # the row of the flight's environment
    ("identify", 1),  # whether the estimator runs
    ("tether_model", 1),  # 0 straight, 1 cable (nonlinear plant)
    ("cable_nodes", 1),  # the cable's segments
])

#: A flight's float state.
FLIGHT_STATE = Layout("flight_state", [
    ("y", 4), ("ydot", 4),  # linear plant: the four channels' outputs and rates
    ("x", 12),  # nonlinear plant: NED position, NED velocity, roll pitch yaw, body rates
    ("u_lagged", 4),  # linear plant: the channel inputs behind the motors' lag
    ("rotor_radps", 4),  # nonlinear plant: the rotor speeds behind the motors' lag
    ("M", 4),  # the adaptive gain in use
    ("regressors", 16),  # per channel: y(k-1), y(k-2), u(k-1), u(k-2) of the prefiltered data
    ("pf_z1", 8), ("pf_z2", 8),  # the prefilter's states: (y, u) rows, 4 channels each
    ("u_last", 4), ("omega", 4),
    ("integral", 4), ("e_f", 4), ("e_dot", 4), ("e_ddot", 4), ("e_prev", 4),  # PID-A
    ("residual", 4),  # the estimator's a-priori residual
    ("prior", 16),  # the window estimator's prior theta, per channel
    ("paid_out_m", 1),  # the cable's paid-out length
    ("tether_force_N", 3),  # the cable's force on the quad over the last step, NED
    ("cable_pos", 3 * (MAX_CABLE_NODES + 1)),  # the cable's nodes, NED, anchor first
    ("cable_vel", 3 * (MAX_CABLE_NODES + 1)),
    ("cable_tension_N", MAX_CABLE_NODES),  # each segment's tension at the end of the last step
])

#: What the nonlinear plant's dynamics take besides the state and the rotor speeds, held over a
#: step: the wind, and the cable's force on the quad and the mass it integrates with.
PLANT_INPUT = Layout("plant_input", [
    ("wind_ned_mps", 3), ("cable_force_ned_N", 3), ("cable", 1), ("mass_kg", 1),
])

#: A flight's integer state.
FLIGHT_FLAGS = Layout("flight_flags", [
    ("freeze", 4),  # steps each channel's identification stays frozen
    ("clipped", 4), ("band", 4),
    ("pf_started", 1), ("pid_started", 1),
    ("window_pos", 4),  # the window estimator's write slot per channel
])

#: A member's environment parameters: the references (eqs. 25-28) and the wind.
MEMBER_PARAMS = Layout("member_params", [
    ("T_s", 1),
    ("roll_amp_rad", 1), ("roll_freq_radps", 1), ("roll_phase_rad", 1), ("roll_offset_rad", 1),
    ("pitch_amp_rad", 1), ("pitch_freq_radps", 1), ("pitch_phase_rad", 1),
    ("pitch_offset_rad", 1),
    ("yaw_amp_rad", 1), ("yaw_freq_radps", 1), ("yaw_phase_rad", 1), ("yaw_setpoint_rad", 1),
    ("alt_target_m", 1), ("alt_climb_time_s", 1),
    ("wind_x_mps", 1), ("wind_y_mps", 1), ("wind_cos", 1), ("wind_sin", 1),
    ("gust_amplitude_mps", 1), ("gust_start_s", 1), ("gust_length_s", 1),
    ("turbulence", 1),  # 1 when the Dryden filter runs
    ("table", 1),  # the index of its coefficient table
    ("h_min_m", 1), ("h_max_m", 1), ("alt_tolerance_m", 1), ("alt_bucket_m", 1),
])

#: A member's environment state: the Dryden filter and its altitude bucket.
MEMBER_STATE = Layout("member_state", [
    ("xu", 1), ("xv1", 1), ("xv2", 1), ("xw1", 1), ("xw2", 1), ("alt_ref_m", 1), ("bucket", 1),
])

#: The Dryden filter's coefficients at one altitude (see :func:`sim_core.wind._coefficients`):
#: u is first order, v and w second order in state-space form, each driven by unit normals.
DRYDEN = Layout("dryden", [
    ("u_phi", 1), ("u_l", 1), ("u_c", 1),  # phi, the noise gain, the output gain
    ("v_phi", 4), ("v_l", 3), ("v_c", 2),  # phi (row-major), lower Cholesky l00 l10 l11, c
    ("w_phi", 4), ("w_l", 3), ("w_c", 2),
])

#: A flight's metric accumulators.
ACCUMULATORS = Layout("accumulators", [
    ("sumsq", 4),  # squared tracking error after the transient, per channel
    ("count", 1), ("fault_frames", 1), ("saturated_frames", 1), ("diverged", 1),
    ("mass_kg", 1),
])

#: A recorded frame: telemetry's flight fields, by name.
FRAME = Layout("frame", [(name, 1) for name in FLIGHT_NAMES])

#: Per channel field of telemetry (its key, e.g. ``ref``), the frame slot of each channel.
FRAME_CH = namedtuple("frame_channels", CHANNEL_FIELD_KEYS)(*(
    tuple(getattr(FRAME.at, channel_field_name(key, ch)) for ch in CHANNELS)
    for key in CHANNEL_FIELD_KEYS))

#: The offsets, as the compiled code reads them.
FP, IP, SF, SI = FLIGHT_PARAMS.at, FLIGHT_CODES.at, FLIGHT_STATE.at, FLIGHT_FLAGS.at
MP, ME, AC, DR, FR = (MEMBER_PARAMS.at, MEMBER_STATE.at, ACCUMULATORS.at, DRYDEN.at, FRAME.at)
PI, CP = PLANT_INPUT.at, CABLE_PARAMS.at
LD, LC, LS = LIVE_DRAWS.at, LIVE_CURSOR.at, LIVE_SETTINGS.at

__all__ = [
    "AC",
    "ACCUMULATORS",
    "DR",
    "DRAWS_PER_STEP",
    "DRYDEN",
    "FLIGHT_CODES",
    "FLIGHT_FLAGS",
    "FLIGHT_PARAMS",
    "FLIGHT_STATE",
    "FP",
    "FR",
    "FRAME",
    "FRAME_CH",
    "IP",
    "LC",
    "LD",
    "LIVE_CURSOR",
    "LIVE_DRAWS",
    "LIVE_SETTINGS",
    "LS",
    "ME",
    "MEMBER_PARAMS",
    "MEMBER_STATE",
    "MP",
    "SF",
    "SI",
    "Layout",
]
