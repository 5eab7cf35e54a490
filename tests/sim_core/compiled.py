"""The engine's compiled steps, called from Python with the plain references' signatures.

:func:`quad_dynamics` and :func:`mix_with_priority` take what ``reference_models``' plain models
take and call :func:`sim_core.quadrotor.derivative` and :func:`sim_core.quadrotor.mix`
themselves, so a test can hold the compiled code to a closed form directly.
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np
from reference_models import PlantConstants, plant_constants, static_plant_constants, with_wind

from sim_core.layout import FLIGHT_PARAMS, PLANT_INPUT
from sim_core.quadrotor import derivative, mix

_FIELDS = ("m0_kg", "g_mps2", "thrust_coeff", "torque_coeff", "arm_m", "Ixx", "Iyy", "Izz", "Ir",
           "rho_kg_per_m")


def flight_params_of(p: PlantConstants) -> np.ndarray:
    """The flight-parameter row that :func:`sim_core.quadrotor.derivative` reads for ``p``."""
    values = dict(zip(_FIELDS, p[:10], strict=True))
    # PlantConstants holds the anchor north and east; the row holds it in the world frame (x north,
    # y west).
    values |= {"anchor_x_m": p.anchor_n_m, "anchor_y_m": -p.anchor_e_m,
               "half_rho_cda": p.half_rho_air_cda, "rotor_drag_xy": p.k_d,
               "rotor_drag_z": p.k_z, "flap_coeff": p.k_flap,
               "attach_m": (p.attach_x_m, p.attach_y_m, p.attach_z_m)}
    return FLIGHT_PARAMS.pack(values)


def plant_input_of(p: PlantConstants) -> np.ndarray:
    """The plant-input row (:data:`sim_core.layout.PLANT_INPUT`) that ``derivative`` holds."""
    return PLANT_INPUT.pack({
        "wind_ned_mps": (p.wind_n_mps, p.wind_e_mps, p.wind_d_mps),
        "cable_force_ned_N": (p.cable_n_N, p.cable_e_N, p.cable_d_N),
        "cable": float(p.cable), "mass_kg": p.cable_mass_kg})


def quad_dynamics(t: float, x: Sequence[float], omega_radps: Sequence[float],
                  p: PlantConstants) -> list[float]:
    """xdot of the compiled dynamics, ``f(t, x, u, p)``; ValueError where it has none."""
    out = np.empty(12)
    if not derivative(np.array(x, dtype=float), 0, np.array(omega_radps, dtype=float),
                      flight_params_of(p), plant_input_of(p), out, 0):
        raise ValueError("x: the attitude is infinite or the pitch is +-90 degrees")
    return out.tolist()


def mix_with_priority(omega_trim: float, u: np.ndarray, lo: float,
                      hi: float) -> tuple[np.ndarray, np.ndarray]:
    """The compiled mixer: rotor speeds, and the inputs they realise (``u`` itself where
    nothing had to give)."""
    u_in = np.ascontiguousarray(u, dtype=float)
    omega, applied = np.empty(4), np.empty(4)
    if mix(float(omega_trim), u_in, float(lo), float(hi), omega, applied):
        return omega, applied
    return omega, u


__all__ = ["PlantConstants", "flight_params_of", "mix_with_priority", "plant_constants",
           "plant_input_of", "quad_dynamics", "static_plant_constants", "with_wind"]
