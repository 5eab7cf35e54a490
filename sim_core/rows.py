"""A flight's rows: its parameters and initial state as the engine (:mod:`sim_core.engine`)
holds them, derived from a :class:`SimConfig`.

This module derives a flight's parameter rows (every constant that follows from the parameters
alone, by the names of :mod:`sim_core.layout`), builds its initial state, and rebuilds the
estimator's state when its method or structure changes mid-run. The batch (:mod:`sim_core.batch`)
and the live simulation (:mod:`sim_core.simulation`, a batch of two) build their rows here, so one
derivation serves both.
"""

from __future__ import annotations

import functools
import logging
import math
from typing import Any, NamedTuple

import numpy as np

from . import engine
from .cable import cable_init, cable_params_row
from .controller import pid_coefficients
from .estimator import efra_steady_p, prefilter_coefficients
from .layout import (
    DRYDEN,
    FLIGHT_CODES,
    FLIGHT_FLAGS,
    FLIGHT_PARAMS,
    FLIGHT_STATE,
    ME,
    MEMBER_PARAMS,
    MEMBER_STATE,
)
from .linear_plant import model_b1
from .params import ESTIMATORS, EstimatorParams, SimConfig
from .quadrotor import gain_coefficients, linear_gains
from .wind import (
    ALT_BUCKET_M,
    ALT_TOLERANCE_M,
    FT_M,
    H_MAX_FT,
    H_MIN_FT,
    _coefficients,
    airspeed_for_turbulence,
)

log = logging.getLogger(__name__)

#: Normalised initial estimates: arx4 (-a1, -a2, b1/b0, b2/b0) = (2, -1, 1, 1); known-a (1, 1).
THETA0_ARX4 = np.array([2.0, -1.0, 1.0, 1.0])
THETA0_KNOWN_A = np.array([1.0, 1.0])

def log_compile_once() -> None:
    """Say so when the engine is about to be compiled or loaded (the first call of a process)."""
    if not engine.fly_block.signatures:
        log.info("engine: preparing the compiled kernel (the first run after an install "
                 "compiles it, about a minute; later runs load it from numba's cache)")


def n_params(config: SimConfig) -> int:
    """Parameters per channel of the configured model structure: 4 (arx4) or 2 (known-a)."""
    return 4 if config.estimator.model_structure == "arx4" else 2


def hold_steps(cutoff_radps: float, T_s: float) -> int:
    """Steps a channel stays frozen after saturation or ground contact.

    Samples touched by either break the linear model; with the prefilter their effect lingers for
    a few filter time constants.
    """
    return 2 + (math.ceil(4.0 / (cutoff_radps * T_s)) if cutoff_radps > 0 else 0)


def estimator_key(config: SimConfig) -> tuple[Any, ...]:
    """The settings an estimator's state is built for; a change rebuilds the state."""
    e = config.estimator
    return (e.estimator, e.model_structure, e.window_length, e.prefilter_radps,
            e.nlms_step if e.estimator == "nlms" else None)


def nominal_M(config: SimConfig) -> np.ndarray:
    """(4,) 1/K per channel at the tetherless mass m0: the fixed-gain flight's M."""
    quad = config.quad
    return 1.0 / linear_gains(quad.mass0_kg, quad, gain_coefficients(quad))


def normalisation(config: SimConfig) -> np.ndarray:
    """(4,) b0 per channel: the model's b1 at the tetherless mass, by which b is normalised.

    The regression runs on (-a1, -a2, b1/b0, b2/b0), so that one P0, Q or EFRA bound fits every
    channel (b is ~1e-4 in rad, ~2e-6 in m).
    """
    return model_b1(1.0 / nominal_M(config), config.sample_time_s)


def noise_amplitudes(config: SimConfig) -> np.ndarray:
    """(4,) the uniform sensor noise's amplitude per channel: +-noise_deg in rad on the angles,
    +-noise_alt_m on the altitude."""
    return np.array([math.radians(config.noise_deg)] * 3 + [config.noise_alt_m])


def dither_amplitudes(config: SimConfig) -> np.ndarray:
    """(4,) the PRBS dither's amplitude per channel: amp_rad on the angles, alt_m on the
    altitude."""
    d = config.dither
    return np.array([d.amp_rad, d.amp_rad, d.amp_rad, d.alt_m])


def random_streams(seed: int, wanted: tuple[bool, bool, bool] = (True, True, True)) -> tuple[
        np.random.Generator | None, np.random.Generator | None, np.random.Generator | None]:
    """The sensor noise, wind and dither generators of a flight seeded ``seed``, in that order,
    spawned from one :class:`numpy.random.SeedSequence` (the live lab and a batch member alike).

    ``wanted`` says which to make; the others are None. A stream is the same whichever others
    are made: each is its own child of the seed's sequence. A batch member without turbulence
    or dither thus skips making generators it would not draw from.
    """
    # Child i of SeedSequence(seed).spawn(3), made on its own (as spawn makes it).
    return tuple(np.random.default_rng(np.random.SeedSequence(int(seed), spawn_key=(i,)))
                 if want else None for i, want in enumerate(wanted))


def kalman_covariances(config: SimConfig) -> tuple[np.ndarray, np.ndarray]:
    """The Kalman estimator's Q (n,) and R (4,), as filterpy names them.

    R, the equation-error variance: kalman_r times the (uniform) sensor noise variance, floored
    so a noiseless run does not divide by zero. Q: the parameters' random walk per step, in
    normalised units.
    """
    est = config.estimator
    R = est.kalman_r * np.maximum(noise_amplitudes(config), 1e-5) ** 2 / 3.0
    q = np.array([est.kalman_q_a] * 2 + [est.kalman_q_b] * 2) ** 2 * config.sample_time_s
    return (q if est.model_structure == "arx4" else q[2:]), R


class FlightRows(NamedTuple):
    """One flight's rows (:mod:`sim_core.layout`): parameters ``fp``, ``ip`` and the initial state."""

    fp: np.ndarray
    ip: np.ndarray
    sf: np.ndarray
    theta: np.ndarray  # (4, 4), normalised, first n columns used
    P: np.ndarray  # (4, 4, 4), first n x n used


def M_limits(config: SimConfig) -> tuple[np.ndarray, np.ndarray]:
    """(4,) each, the band M is kept in: the M* = 1/K of the physically possible masses, widened
    by ``M_band``.

    The mass runs from m0 to m0 + rho l_max (the longest tether the winch holds), and no higher
    than the rotors can lift, 4 b omega_max^2 / g. M* falls with the mass on the attitude
    channels (K grows with the hover speed) and rises on the altitude channel (K = 2 b Omega / m).
    """
    q, t = config.quad, config.tether
    lift_kg = 4.0 * q.thrust_coeff_N_s2 * q.omega_max_radps ** 2 / q.g_mps2
    m_max = max(q.mass0_kg, min(q.mass0_kg + t.density_kg_per_m * t.length_max_m, lift_kg))
    coef = gain_coefficients(q)
    ends = np.stack([1.0 / linear_gains(m, q, coef) for m in (q.mass0_kg, m_max)])
    band = config.estimator.M_band
    return ends.min(axis=0) / band, ends.max(axis=0) * band


def cable_row(config: SimConfig) -> np.ndarray:
    """The cable's parameter row (:data:`sim_core.layout.CABLE_PARAMS`) of ``config``, its
    anchor in the cable's NED frame."""
    q, t = config.quad, config.tether
    return cable_params_row({
        "density_kg_per_m": max(t.density_kg_per_m, 1e-6), "diameter_m": t.diameter_m,
        "Cd_normal": t.cd_normal, "Cd_tangential": t.cd_tangential, "EA_N": t.stiffness_N,
        "damping_ratio": t.damping_ratio, "air_density_kg_per_m3": q.air_density_kg_per_m3,
        "g_mps2": q.g_mps2, "friction_coeff": t.friction_coeff,
        "winch_speed_mps": t.winch_speed_mps, "winch_slack": t.winch_slack,
        "anchor_x_m": t.anchor_x_m, "anchor_y_m": -t.anchor_y_m})


def lay_cable(fp: np.ndarray, ip: np.ndarray, sf: np.ndarray) -> None:
    """Lay a flight's cable out straight from the anchor to the quad's attachment, at rest, and
    set the winch's paid-out length (the cable at the start, or switched on mid-flight)."""
    n = int(ip[FLIGHT_CODES.at.cable_nodes])
    x = FLIGHT_STATE.view(sf, "x")
    quad = np.array(x[:3], dtype=float) if np.isfinite(x[:3]).all() else np.zeros(3)
    pos = FLIGHT_STATE.view(sf, "cable_pos").reshape(-1, 3)
    vel = FLIGHT_STATE.view(sf, "cable_vel").reshape(-1, 3)
    pos[:], vel[:] = 0.0, 0.0
    cp = FLIGHT_PARAMS.view(fp, "cable")
    FLIGHT_STATE.view(sf, "paid_out_m")[:] = cable_init(pos, vel, n, cp, quad)
    FLIGHT_STATE.view(sf, "tether_force_N")[:] = 0.0
    FLIGHT_STATE.view(sf, "cable_tension_N")[:] = 0.0


def tether_geometry(fp: np.ndarray, ip: np.ndarray,
                    sf: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """A flight's tether from the anchor to the quad, world frame (x north, y west, z up), and
    each segment's tension (N): see :meth:`sim_core.simulation.Simulation.tether_nodes`."""
    IP = FLIGHT_CODES.at
    x, y = FLIGHT_STATE.view(sf, "x"), FLIGHT_STATE.view(sf, "y")
    anchor = np.array([fp[FLIGHT_PARAMS.at.anchor_x_m], fp[FLIGHT_PARAMS.at.anchor_y_m], 0.0])
    if ip[IP.tether_model] == 0:
        quad = (anchor + np.array([0.0, 0.0, y[3]]) if ip[IP.plant] == 0
                else np.array([x[0], -x[1], -x[2]]))
        length = float(np.linalg.norm(quad - anchor))
        rho, g = fp[FLIGHT_PARAMS.at.rho_kg_per_m], fp[FLIGHT_PARAMS.at.g_mps2]
        return np.stack([anchor, quad]), np.array([rho * g * length])
    n = int(ip[IP.cable_nodes])
    pos = FLIGHT_STATE.view(sf, "cable_pos").reshape(-1, 3)[:n + 1]
    return pos * [1.0, -1.0, -1.0], FLIGHT_STATE.view(sf, "cable_tension_N")[:n].copy()


def flight_params(config: SimConfig) -> tuple[np.ndarray, np.ndarray]:
    """The parameter rows of a flight of ``config``: every constant of its step.

    Parameters
    ----------
    config : SimConfig
        The flight's parameters. It is adaptive when ``config.estimator.adaptive`` is (a
        fixed-gain twin flies :meth:`SimConfig.twin_config`).

    Returns
    -------
    fp : numpy.ndarray, shape (FLIGHT_PARAMS.size,)
        Float parameters in SI units (:data:`sim_core.layout.FLIGHT_PARAMS`).
    ip : numpy.ndarray of int64, shape (FLIGHT_CODES.size,)
        Integer parameters and codes (:data:`sim_core.layout.FLIGHT_CODES`); ``member`` and
        ``identify`` are left at 0 for the caller.
    """
    q, est, gains, T = config.quad, config.estimator, config.gains, config.sample_time_s
    kalman_Q, kalman_R = kalman_covariances(config)
    pf = prefilter_coefficients(est.prefilter_radps, T)
    pid = pid_coefficients(gains, T)
    fp = FLIGHT_PARAMS.pack({
        "T_s": T, "m0_kg": q.mass0_kg, "g_mps2": q.g_mps2, "thrust_coeff": q.thrust_coeff_N_s2,
        "torque_coeff": q.torque_coeff_N_m_s2, "arm_m": q.arm_length_m, "Ixx": q.Ixx_kg_m2,
        "Iyy": q.Iyy_kg_m2, "Izz": q.Izz_kg_m2, "Ir": q.Ir_kg_m2,
        "rho_kg_per_m": config.tether.density_kg_per_m,
        "anchor_x_m": config.tether.anchor_x_m, "anchor_y_m": config.tether.anchor_y_m,
        "half_rho_cda": 0.5 * q.air_density_kg_per_m3 * q.drag_area_m2,
        "gain_coef": gain_coefficients(q), "M_nom": nominal_M(config),
        "b0": normalisation(config),
        "omega_min_radps": q.omega_min_radps, "omega_max_radps": q.omega_max_radps,
        "forgetting": est.forgetting, "trace_max": est.covariance_trace_max,
        "trace_min": est.covariance_trace_max * 1e-14, "efra_alpha": est.efra_alpha,
        "efra_beta": est.efra_beta, "efra_delta": est.efra_delta, "nlms_step": est.nlms_step,
        "p0": est.p0, "kalman_q": np.pad(kalman_Q, (0, 4 - len(kalman_Q))),
        "kalman_r": kalman_R, "adapt_after_s": est.adapt_after_s,
        "M_slew_per_s": est.M_slew_per_s, "rotor_spread_max": est.rotor_spread_max,
        "M_min": M_limits(config)[0], "M_max": M_limits(config)[1], "pid_F": pid[:4], "pid_G": pid[4:6],
        "pid_w2": pid[6], "pid_2zw": pid[7], "Kp": gains.Kp, "Ki": gains.Ki, "Kd": gains.Kd,
        "Ka": gains.Ka, "integral_limit": gains.integral_limit,
        "prefilter": pf if pf is not None else np.zeros(5),
        "rotor_drag_xy": q.rotor_drag_kg_per_rad, "rotor_drag_z": q.rotor_drag_z_kg_per_rad,
        "flap_coeff": q.flap_coeff_kg_m_per_rad, "motor_tau_s": q.motor_tau_s,
        "attach_m": (config.tether.attach_x_m, config.tether.attach_y_m,
                     config.tether.attach_z_m),
        "cable": cable_row(config),
    })
    ip = FLIGHT_CODES.pack({
        "plant": 0 if config.plant == "linear" else 1,
        "estimator": ESTIMATORS.index(est.estimator), "n_params": n_params(config),
        "gain_source": 0 if est.gain_source == "b1" else 1, "adaptive": int(est.adaptive),
        "prefilter": int(pf is not None), "hold_steps": hold_steps(est.prefilter_radps, T),
        "substeps": config.physics_substeps,
        "window": est.window_length if est.estimator == "window" else 0,
        "tether_model": int(config.plant == "nonlinear" and config.tether.model == "cable"),
        "cable_nodes": config.tether.nodes,
    }, dtype=np.int64)
    return fp, ip


def initial_covariance(est: EstimatorParams) -> float:
    """The diagonal of an estimator's fresh P: p0, EFRA's steady value where that is smaller,
    and NLMS's step (its "P" is the step)."""
    if est.estimator == "efra":
        return min(est.p0, efra_steady_p(est.forgetting, est.efra_beta, est.efra_delta))
    if est.estimator == "nlms":
        return est.nlms_step
    return est.p0


def estimator_state(config: SimConfig, theta_phys: np.ndarray, sf: np.ndarray,
                    theta: np.ndarray, P: np.ndarray) -> None:
    """A fresh estimator state for ``config``, starting from the physical ``theta_phys`` (4, 4).

    ``theta_phys`` is (-a1, -a2, b1, b2) per channel. Writes the normalised estimate to ``theta``
    (4, 4) and the window prior and zero residual to ``sf``, and sets ``P`` (4, 4, 4) to its
    initial value; a channel with a non-finite estimate starts from the double integrator's.
    """
    est = config.estimator
    b0 = normalisation(config)
    n = n_params(config)
    if n == 4:
        theta_n = theta_phys / np.stack([np.ones(4), np.ones(4), b0, b0], axis=1)
    else:
        theta_n = theta_phys[:, 2:] / b0[:, None]
    bad = ~np.isfinite(theta_n).all(axis=1)
    theta_n[bad] = THETA0_ARX4 if n == 4 else THETA0_KNOWN_A
    p_init = initial_covariance(est)
    theta[:] = 0.0
    theta[:, :n] = theta_n
    P[:] = 0.0
    P[:, :n, :n] = np.stack([p_init * np.eye(n) for _ in range(4)])
    prior = np.zeros((4, 4))
    prior[:, :n] = theta_n
    FLIGHT_STATE.view(sf, "prior")[:] = prior.ravel()
    FLIGHT_STATE.view(sf, "residual")[:] = 0.0


def initial_theta(config: SimConfig) -> np.ndarray:
    """The physical estimate a flight starts from: the double integrator at m0, (2, -1, b0, b0)."""
    return np.stack([np.array([2.0, -1.0, b, b]) for b in normalisation(config)])


@functools.lru_cache(maxsize=4096)
def flight_rows(config: SimConfig) -> FlightRows:
    """Parameters and initial state (at rest, M at its nominal value) of a flight of ``config``.

    Cached: the arrays are shared, so copy them before writing.
    """
    fp, ip = flight_params(config)
    sf = FLIGHT_STATE.pack({"M": FLIGHT_PARAMS.view(fp, "M_nom")})
    if ip[FLIGHT_CODES.at.tether_model]:
        lay_cable(fp, ip, sf)
    theta, P = np.zeros((4, 4)), np.zeros((4, 4, 4))
    estimator_state(config, initial_theta(config), sf, theta, P)
    for a in (fp, ip, sf, theta, P):
        a.setflags(write=False)  # shared by every flight of this config
    return FlightRows(fp, ip, sf, theta, P)


class FlightArrays(NamedTuple):
    """The engine's arrays of F flights: parameters, then state (see :func:`stack_flights`)."""

    fp: np.ndarray  # (F, FLIGHT_PARAMS.size)
    ip: np.ndarray  # (F, FLIGHT_CODES.size)
    sf: np.ndarray  # (F, FLIGHT_STATE.size)
    si: np.ndarray  # (F, FLIGHT_FLAGS.size)
    theta: np.ndarray  # (F, 4, 4)
    P: np.ndarray  # (F, 4, 4, 4)
    bx: np.ndarray  # (F, 4, L, 4) window buffers
    by: np.ndarray  # (F, 4, L)


def stack_flights(configs: list[SimConfig], *, identify: bool | None = None) -> FlightArrays:
    """Fresh arrays of flights of ``configs`` (one row each), at rest, for the kernel.

    Parameters
    ----------
    configs : list of SimConfig
        One per flight.
    identify : bool, optional
        Whether every flight runs its estimator; by default only the adaptive ones do (a
        fixed-gain flight's estimates feed no metric).
    """
    IP = FLIGHT_CODES.at
    made: dict[int, FlightRows] = {}  # a batch repeats its member configs: each made once
    for c in configs:
        if id(c) not in made:
            made[id(c)] = flight_rows(c)
    rows = [made[id(c)] for c in configs]
    ip = np.stack([r.ip for r in rows]) if rows else np.zeros((0, FLIGHT_CODES.size), np.int64)
    ip[:, IP.identify] = ip[:, IP.adaptive] if identify is None else int(identify)
    L = max(1, *(int(r.ip[IP.window]) for r in rows)) if rows else 1
    F = len(rows)
    return FlightArrays(
        fp=np.stack([r.fp for r in rows]), ip=ip, sf=np.stack([r.sf for r in rows]),
        si=np.zeros((F, FLIGHT_FLAGS.size), dtype=np.int64), theta=np.stack([r.theta for r in rows]),
        P=np.stack([r.P for r in rows]), bx=np.zeros((F, 4, L, 4)), by=np.zeros((F, 4, L)))


def environment_state(members: int) -> np.ndarray:
    """The environment's state (members, N_ME) at t = 0: filters at rest, no coefficients yet."""
    me = np.zeros((members, MEMBER_STATE.size))
    me[:, ME.alt_ref_m] = np.nan  # forces the first coefficient computation
    return me


@functools.lru_cache(maxsize=64)
def wind_table(level: str, airspeed_mps: float, dt_s: float) -> np.ndarray:
    """Dryden coefficients at every altitude bucket the wind model can use, (buckets,
    DRYDEN.size)."""
    n = round(H_MAX_FT * FT_M / ALT_BUCKET_M) + 1
    return np.array([_coefficients(level, b * ALT_BUCKET_M, airspeed_mps, dt_s)
                     for b in range(n)])


def member_params(config: SimConfig, tables: dict[tuple[str, float, float], int], *,
                  filter_always: bool = False) -> np.ndarray:
    """Environment parameters (MEMBER_PARAMS.size,) of one member; registers its wind table in
    ``tables``.

    Without turbulence a batch member's Dryden filter need not run. ``filter_always`` runs it
    (with a zero output) all the same, as the live wind does, so that turbulence switched on
    mid-flight starts stationary.
    """
    r, w = config.refs, config.wind
    c, s = math.cos(w.dir_rad), math.sin(w.dir_rad)
    values: dict[str, float] = {
        "T_s": config.sample_time_s,
        **{name: getattr(r, name) for name in (
            "roll_amp_rad", "roll_freq_radps", "roll_phase_rad", "roll_offset_rad",
            "pitch_amp_rad", "pitch_freq_radps", "pitch_phase_rad", "pitch_offset_rad",
            "yaw_amp_rad", "yaw_freq_radps", "yaw_phase_rad", "yaw_setpoint_rad",
            "alt_target_m", "alt_climb_time_s")},
        "wind_x_mps": w.speed_mps * c, "wind_y_mps": w.speed_mps * s, "wind_cos": c,
        "wind_sin": s, "gust_amplitude_mps": w.gust_amplitude_mps,
        "gust_start_s": w.gust_start_s, "gust_length_s": w.gust_length_s,
        "h_min_m": H_MIN_FT * FT_M, "h_max_m": H_MAX_FT * FT_M,
        "alt_tolerance_m": ALT_TOLERANCE_M, "alt_bucket_m": ALT_BUCKET_M,
    }
    if w.turbulence != "none" or filter_always:
        key = (w.turbulence, airspeed_for_turbulence(w), config.sample_time_s)
        values["turbulence"] = 1.0
        values["table"] = tables.setdefault(key, len(tables))
    mp = MEMBER_PARAMS.pack(values)
    return mp


def wind_tables(tables: dict[tuple[str, float, float], int]) -> np.ndarray:
    """The registered tables stacked in their index order, (tables, buckets, DRYDEN.size)."""
    if not tables:
        return np.zeros((1, 1, DRYDEN.size))
    return np.stack([wind_table(*key) for key in tables])  # indices were given in this order


__all__ = [
    "FlightArrays",
    "FlightRows",
    "M_limits",
    "cable_row",
    "dither_amplitudes",
    "environment_state",
    "estimator_key",
    "estimator_state",
    "flight_params",
    "flight_rows",
    "hold_steps",
    "initial_covariance",
    "initial_theta",
    "kalman_covariances",
    "lay_cable",
    "log_compile_once",
    "member_params",
    "n_params",
    "noise_amplitudes",
    "nominal_M",
    "normalisation",
    "random_streams",
    "stack_flights",
    "tether_geometry",
    "wind_tables",
]
