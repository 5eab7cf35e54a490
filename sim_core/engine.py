"""The engine's rows: a flight's parameters and state as the compiled kernel holds them.

:mod:`sim_core.batch_kernel` steps flights held as rows of arrays (its ``FP_*``, ``IP_*``, ``SF_*``
and ``SI_*`` layouts). This module derives a flight's parameter rows from a :class:`SimConfig`
(every constant that follows from the parameters alone), builds its initial state, and rebuilds
the estimator's state when its method or structure changes mid-run. The batch
(:mod:`sim_core.batch`) and the live simulation (:mod:`sim_core.simulation`, a batch of two) build
their rows here, so one derivation serves both.
"""

from __future__ import annotations

import functools
import logging
import math
from types import ModuleType
from typing import Any, NamedTuple

import numpy as np

from .controller import pid_coefficients
from .estimator import efra_steady_p, prefilter_coefficients
from .linear_plant import model_b1
from .params import CHANNELS, SimConfig
from .quadrotor import gain_coefficients, linear_gains, static_plant_constants
from .telemetry import FLIGHT_INDEX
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

def kernel() -> ModuleType:
    """:mod:`sim_core.batch_kernel`, imported (and compiled or loaded from cache) on first use."""
    from . import batch_kernel

    return batch_kernel


def log_compile_once() -> None:
    """Say so when the kernel is about to be compiled or loaded (the first call of a process)."""
    bk = kernel()
    if not bk.flights_block.signatures:
        log.info("engine: preparing the compiled kernel (the first run after an install "
                 "compiles it, up to about 30 s; later runs load it from numba's cache)")


@functools.lru_cache(maxsize=1)
def slot_to_field() -> np.ndarray:
    """For each slot of a kernel frame, the offset of its field in telemetry's flight block."""
    bk = kernel()
    names = list(bk.FLIGHT_SLOTS)
    for ch in CHANNELS:
        for slot in bk.CH_SLOTS:
            names.append({"y": ch, "ref": f"{ch}_ref", "meas": f"{ch}_meas",
                          "u": f"u_{ch}"}.get(slot, f"{slot}_{ch}"))
    out = np.array([FLIGHT_INDEX[n] for n in names], dtype=np.int64)
    out.setflags(write=False)
    return out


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


def random_streams(seed: int) -> tuple[np.random.Generator, np.random.Generator,
                                       np.random.Generator]:
    """The sensor noise, wind and dither generators of a flight seeded ``seed``, in that order,
    spawned from one :class:`numpy.random.SeedSequence` (the live lab and a batch member alike)."""
    noise_ss, wind_ss, dither_ss = np.random.SeedSequence(int(seed)).spawn(3)
    return (np.random.default_rng(noise_ss), np.random.default_rng(wind_ss),
            np.random.default_rng(dither_ss))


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
    """One flight's rows: parameters ``fp`` (N_FP,), ``ip`` (N_IP,) and the initial state."""

    fp: np.ndarray
    ip: np.ndarray
    sf: np.ndarray
    theta: np.ndarray  # (4, 4), normalised, first n columns used
    P: np.ndarray  # (4, 4, 4), first n x n used


def flight_params(config: SimConfig) -> tuple[np.ndarray, np.ndarray]:
    """The parameter rows of a flight of ``config``: every constant of its step.

    Parameters
    ----------
    config : SimConfig
        The flight's parameters. It is adaptive when ``config.estimator.adaptive`` is (a
        fixed-gain twin flies :meth:`SimConfig.twin_config`).

    Returns
    -------
    fp : numpy.ndarray, shape (N_FP,)
        Float parameters in SI units, at the ``batch_kernel.FP_*`` offsets.
    ip : numpy.ndarray of int64, shape (N_IP,)
        Integer parameters and codes at the ``IP_*`` offsets; ``IP_MEMBER`` and ``IP_IDENTIFY``
        are left at 0 for the caller.
    """
    bk = kernel()
    q, est, gains, T = config.quad, config.estimator, config.gains, config.sample_time_s
    M_nominal = nominal_M(config)
    kalman_Q, kalman_R = kalman_covariances(config)
    fp = np.zeros(bk.N_FP)
    fp[bk.FP_T] = T
    fp[bk.FP_M0], fp[bk.FP_G], fp[bk.FP_FOUR_B] = q.mass0_kg, q.g_mps2, 4.0 * q.thrust_coeff_N_s2
    fp[bk.FP_RHO] = config.tether.density_kg_per_m
    fp[bk.FP_ANCHOR_X], fp[bk.FP_ANCHOR_Y] = config.tether.anchor_x_m, config.tether.anchor_y_m
    fp[bk.FP_GAIN_COEF:bk.FP_GAIN_COEF + 4] = gain_coefficients(q)
    fp[bk.FP_M_NOM:bk.FP_M_NOM + 4] = M_nominal
    fp[bk.FP_B0:bk.FP_B0 + 4] = normalisation(config)
    fp[bk.FP_OMEGA_MIN], fp[bk.FP_OMEGA_MAX] = q.omega_min_radps, q.omega_max_radps
    fp[bk.FP_DRAG] = 0.5 * q.air_density_kg_per_m3 * q.drag_area_m2
    tether = config.tether
    fp[bk.FP_STATIC:bk.FP_STATIC + 13] = static_plant_constants(
        q, tether.density_kg_per_m, (tether.anchor_x_m, -tether.anchor_y_m))
    fp[bk.FP_FORGET], fp[bk.FP_TMAX] = est.forgetting, est.covariance_trace_max
    fp[bk.FP_TMIN] = est.covariance_trace_max * 1e-14
    fp[bk.FP_TWO] = 2.0
    fp[bk.FP_ALPHA], fp[bk.FP_BETA], fp[bk.FP_DELTA] = est.efra_alpha, est.efra_beta, est.efra_delta
    fp[bk.FP_MU], fp[bk.FP_P0] = est.nlms_step, est.p0
    fp[bk.FP_KQ:bk.FP_KQ + len(kalman_Q)] = kalman_Q
    fp[bk.FP_KR:bk.FP_KR + 4] = kalman_R
    fp[bk.FP_BAND], fp[bk.FP_ADAPT_AFTER] = est.M_band, est.adapt_after_s
    fp[bk.FP_SLEW] = est.M_slew_per_s
    fp[bk.FP_PID:bk.FP_PID + 8] = pid_coefficients(gains, T)
    fp[bk.FP_KP], fp[bk.FP_KI], fp[bk.FP_KD] = gains.Kp, gains.Ki, gains.Kd
    fp[bk.FP_KA], fp[bk.FP_ILIM] = gains.Ka, gains.integral_limit
    pf = prefilter_coefficients(est.prefilter_radps, T)
    if pf is not None:
        fp[bk.FP_PF:bk.FP_PF + 5] = pf
    ip = np.zeros(bk.N_IP, dtype=np.int64)
    ip[bk.IP_PLANT] = 0 if config.plant == "linear" else 1
    ip[bk.IP_KIND] = bk.KINDS.index(est.estimator)
    ip[bk.IP_N] = n_params(config)
    ip[bk.IP_GAIN_SRC] = 0 if est.gain_source == "b1" else 1
    ip[bk.IP_ADAPTIVE] = int(est.adaptive)
    ip[bk.IP_PREFILTER] = int(pf is not None)
    ip[bk.IP_HOLD] = hold_steps(est.prefilter_radps, T)
    ip[bk.IP_NSUB] = config.physics_substeps
    ip[bk.IP_WINDOW] = est.window_length if est.estimator == "window" else 0
    return fp, ip


def estimator_state(config: SimConfig, theta_phys: np.ndarray, sf: np.ndarray,
                    theta: np.ndarray, P: np.ndarray) -> None:
    """A fresh estimator state for ``config``, starting from the physical ``theta_phys`` (4, 4).

    ``theta_phys`` is (-a1, -a2, b1, b2) per channel. Writes the normalised estimate to ``theta``
    (4, 4) and the window prior and zero residual to ``sf``, and sets ``P`` (4, 4, 4) to its
    initial value; a channel with a non-finite estimate starts from the double integrator's.
    """
    bk = kernel()
    est = config.estimator
    b0 = normalisation(config)
    n = n_params(config)
    if n == 4:
        theta_n = theta_phys / np.stack([np.ones(4), np.ones(4), b0, b0], axis=1)
    else:
        theta_n = theta_phys[:, 2:] / b0[:, None]
    bad = ~np.isfinite(theta_n).all(axis=1)
    theta_n[bad] = THETA0_ARX4 if n == 4 else THETA0_KNOWN_A
    if est.estimator == "efra":
        p_init = min(est.p0, efra_steady_p(est.forgetting, est.efra_beta, est.efra_delta))
    elif est.estimator == "nlms":
        p_init = est.nlms_step
    else:
        p_init = est.p0
    theta[:] = 0.0
    theta[:, :n] = theta_n
    P[:] = 0.0
    P[:, :n, :n] = np.stack([p_init * np.eye(n) for _ in range(4)])
    prior = np.zeros((4, 4))
    prior[:, :n] = theta_n
    sf[bk.SF_PRIOR:bk.SF_PRIOR + 16] = prior.ravel()
    sf[bk.SF_RES:bk.SF_RES + 4] = 0.0


def initial_theta(config: SimConfig) -> np.ndarray:
    """The physical estimate a flight starts from: the double integrator at m0, (2, -1, b0, b0)."""
    return np.stack([np.array([2.0, -1.0, b, b]) for b in normalisation(config)])


@functools.lru_cache(maxsize=4096)
def flight_rows(config: SimConfig) -> FlightRows:
    """Parameters and initial state (at rest, M at its nominal value) of a flight of ``config``.

    Cached: the arrays are shared, so copy them before writing.
    """
    bk = kernel()
    fp, ip = flight_params(config)
    sf = np.zeros(bk.N_SF)
    sf[bk.SF_M:bk.SF_M + 4] = fp[bk.FP_M_NOM:bk.FP_M_NOM + 4]
    theta, P = np.zeros((4, 4)), np.zeros((4, 4, 4))
    estimator_state(config, initial_theta(config), sf, theta, P)
    for a in (fp, ip, sf, theta, P):
        a.setflags(write=False)  # shared by every flight of this config
    return FlightRows(fp, ip, sf, theta, P)


class FlightArrays(NamedTuple):
    """The engine's arrays of F flights: parameters, then state (see :func:`stack_flights`)."""

    fp: np.ndarray  # (F, N_FP)
    ip: np.ndarray  # (F, N_IP)
    sf: np.ndarray  # (F, N_SF)
    si: np.ndarray  # (F, N_SI)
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
    bk = kernel()
    rows = [flight_rows(c) for c in configs]
    ip = np.stack([r.ip for r in rows])
    ip[:, bk.IP_IDENTIFY] = ip[:, bk.IP_ADAPTIVE] if identify is None else int(identify)
    L = max(1, *(int(r.ip[bk.IP_WINDOW]) for r in rows)) if rows else 1
    F = len(rows)
    return FlightArrays(
        fp=np.stack([r.fp for r in rows]), ip=ip, sf=np.stack([r.sf for r in rows]),
        si=np.zeros((F, bk.N_SI), dtype=np.int64), theta=np.stack([r.theta for r in rows]),
        P=np.stack([r.P for r in rows]), bx=np.zeros((F, 4, L, 4)), by=np.zeros((F, 4, L)))


def environment_state(members: int) -> np.ndarray:
    """The environment's state (members, N_ME) at t = 0: filters at rest, no coefficients yet."""
    bk = kernel()
    me = np.zeros((members, bk.N_ME))
    me[:, bk.ME_ALT_REF] = np.nan  # forces the first coefficient computation
    return me


@functools.lru_cache(maxsize=64)
def wind_table(level: str, airspeed_mps: float, dt_s: float) -> np.ndarray:
    """Dryden coefficients at every altitude bucket the wind model can use, (buckets, 21)."""
    n = round(H_MAX_FT * FT_M / ALT_BUCKET_M) + 1
    return np.array([_coefficients(level, b * ALT_BUCKET_M, airspeed_mps, dt_s)
                     for b in range(n)])


def member_params(config: SimConfig, tables: dict[tuple[str, float, float], int], *,
                  filter_always: bool = False) -> np.ndarray:
    """Environment parameters (N_MP,) of one member; registers its wind table in ``tables``.

    Without turbulence a batch member's Dryden filter need not run. ``filter_always`` runs it
    (with a zero output) all the same, as the live wind does, so that turbulence switched on
    mid-flight starts stationary.
    """
    bk = kernel()
    r, w = config.refs, config.wind
    mp = np.zeros(bk.N_MP)
    mp[bk.MP_T] = config.sample_time_s
    mp[bk.MP_REFS:bk.MP_REFS + 14] = (
        r.roll_amp_rad, r.roll_freq_radps, r.roll_phase_rad, r.roll_offset_rad,
        r.pitch_amp_rad, r.pitch_freq_radps, r.pitch_phase_rad, r.pitch_offset_rad,
        r.yaw_amp_rad, r.yaw_freq_radps, r.yaw_phase_rad, r.yaw_setpoint_rad,
        r.alt_target_m, r.alt_climb_time_s)
    c, s = math.cos(w.dir_rad), math.sin(w.dir_rad)
    mp[bk.MP_MX], mp[bk.MP_MY], mp[bk.MP_COS], mp[bk.MP_SIN] = w.speed_mps * c, w.speed_mps * s, c, s
    mp[bk.MP_GUST_A], mp[bk.MP_GUST_START] = w.gust_amplitude_mps, w.gust_start_s
    mp[bk.MP_GUST_LEN] = w.gust_length_s
    if w.turbulence != "none" or filter_always:
        key = (w.turbulence, airspeed_for_turbulence(w), config.sample_time_s)
        mp[bk.MP_TURB] = 1.0
        mp[bk.MP_TABLE] = tables.setdefault(key, len(tables))
    mp[bk.MP_HMIN], mp[bk.MP_HMAX] = H_MIN_FT * FT_M, H_MAX_FT * FT_M
    mp[bk.MP_TOL], mp[bk.MP_BUCKET] = ALT_TOLERANCE_M, ALT_BUCKET_M
    return mp


def wind_tables(tables: dict[tuple[str, float, float], int]) -> np.ndarray:
    """The registered tables stacked in their index order, (tables, buckets, 21)."""
    if not tables:
        return np.zeros((1, 1, 21))
    return np.stack([wind_table(*key) for key in tables])  # indices were given in this order


__all__ = [
    "FlightArrays",
    "FlightRows",
    "dither_amplitudes",
    "environment_state",
    "estimator_key",
    "estimator_state",
    "flight_params",
    "flight_rows",
    "hold_steps",
    "initial_theta",
    "kalman_covariances",
    "kernel",
    "member_params",
    "n_params",
    "noise_amplitudes",
    "nominal_M",
    "normalisation",
    "random_streams",
    "slot_to_field",
    "stack_flights",
    "wind_tables",
]
