"""The discrete closed loop of one channel, as the engine flies it: poles, step response, margin.

Every channel is the double integrator K/s^2 sampled by zero-order hold at T (eq. 22) under the
PID-A controller of eq. 23, u = Gc M. The controller was designed for 1/s^2 (eq. 21), so the loop
depends on the plant's gain and the multiplier only through their product, the loop gain ratio

    g = M K = M / M*,

1 for the design (M = M* = 1/K), M/M* for the adaptive flight and M0/M* for the fixed gain (M0 = 1/K
at the tetherless mass). The loop is built with python-control from the engine's own pieces: the
exact ZOH of :func:`sim_core.linear_plant.double_integrator_zoh` and the Tustin state-variable
derivative filter of :func:`sim_core.controller.pid_coefficients`, read in the order the compiled
kernel reads them. The measured output at step k closes the loop through u(k) at once (the kernel
has no computational delay), and the anti-windup limit and motor saturation are left out: this is
the small-signal loop.

The controller, from the kernel's step (states ef, ef' of the filter and the integral I)::

    s(k)  = F s(k-1) + G (e(k-1) + e(k))          s = (ef, ef')
    ef''  = w^2 (e - ef) - 2 zeta w ef'
    I(k)  = I(k-1) + T e(k)
    Gc(k) = Kp e + Ki I + Kd ef' + Ka ef''

The filter's z-transform is (zI - F)^-1 G (z + 1) = G + (zI - F)^-1 (F + I) G, a state-space
system (F, (F + I) G, I, G) that needs no state for e(k-1): the controller has three states.
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from dataclasses import dataclass
from functools import lru_cache
from typing import Any

import control as ct
import numpy as np

from .controller import pid_coefficients
from .linear_plant import double_integrator_zoh
from .params import CHANNELS, PIDAGains, SimConfig
from .quadrotor import gain_coefficients, linear_gains
from .rows import nominal_M

#: Length of the step responses, s: the integral's slow closed-loop pole (about -0.75 1/s at the
#: design) has settled to within 2 % by then.
STEP_DURATION_S: float = 5.0
#: A diverging step response is cut at this magnitude (the loop is reported unstable anyway), so
#: that the numbers stay finite and plot on one axis.
STEP_CLIP: float = 100.0
#: Decimals of the served step responses (a plot needs 4; the full responses would be 2.5 times
#: longer in JSON).
STEP_DECIMALS: int = 6
#: The loops of :func:`control_view`, in the order a page shows them.
LOOPS: tuple[str, ...] = ("designed", "adaptive", "fixed")


@lru_cache(maxsize=8)
def plant(T_s: float) -> ct.TransferFunction:
    """The normalised plant 1/s^2 sampled by ZOH at ``T_s`` (eq. 22): T^2/2 (z + 1)/(z - 1)^2."""
    a1, a2, b1, b2 = double_integrator_zoh(1.0, T_s)
    return ct.tf([b1, b2], [1.0, a1, a2], T_s)


@lru_cache(maxsize=8)
def controller(gains: PIDAGains, T_s: float) -> ct.StateSpace:
    """The PID-A controller Gc(z), from the error e to Gc, as the engine's kernel runs it.

    The states are w(k) = s(k) - G e(k) = F s(k-1) + G e(k-1), the filter's state before the new
    error enters, and v(k) = I(k-1); then s(k) = w(k) + G e(k), I(k) = v(k) + T e(k) and
    Gc(k) = c_f s(k) + Ki I(k) + (Kp + Ka w^2) e(k), with c_f = (-Ka w^2, Kd - 2 zeta w Ka).
    """
    f00, f01, f10, f11, g0, g1, w2, zw2 = pid_coefficients(gains, T_s)
    F = np.array([[f00, f01], [f10, f11]])
    G = np.array([g0, g1])
    c_f = np.array([-gains.Ka * w2, gains.Kd - gains.Ka * zw2])
    A = np.zeros((3, 3))
    A[:2, :2] = F  # w(k+1) = F w(k) + (F + I) G e(k)
    A[2, 2] = 1.0  # v(k+1) = v(k) + T e(k)
    B = np.concatenate([(F + np.eye(2)) @ G, [T_s]])[:, None]
    C = np.concatenate([c_f, [gains.Ki]])[None, :]
    D = np.array([[c_f @ G + gains.Ki * T_s + gains.Kp + gains.Ka * w2]])
    return ct.ss(A, B, C, D, T_s)


def open_loop(gains: PIDAGains, T_s: float, gain_ratio: float = 1.0) -> ct.StateSpace:
    """L(z) = g P(z) Gc(z): the loop broken at the error, scaled by the loop gain ratio g."""
    return gain_ratio * (ct.ss(plant(T_s)) * controller(gains, T_s))


def closed_loop(gains: PIDAGains, T_s: float, gain_ratio: float = 1.0) -> ct.StateSpace:
    """The reference-to-output loop L/(1 + L) at loop gain ratio ``gain_ratio``."""
    return ct.feedback(open_loop(gains, T_s, gain_ratio), 1)


def s_plane(poles_z: np.ndarray, T_s: float) -> np.ndarray:
    """The s-plane equivalents ln(z)/T of discrete poles (principal branch).

    A pole at the origin (infinitely fast) is placed at ln(tiny)/T, so the number stays finite.
    """
    z = np.asarray(poles_z, dtype=complex)
    tiny = np.finfo(float).tiny
    z = np.where(np.abs(z) < tiny, tiny, z)
    return np.log(z) / T_s


@dataclass(frozen=True)
class LoopAnalysis:
    """One closed loop at one loop gain ratio.

    Attributes
    ----------
    gain_ratio : float
        g = M K, the loop gain relative to the design.
    poles_z : numpy.ndarray of complex
        Closed-loop poles in the z-plane.
    poles_s : numpy.ndarray of complex
        Their s-plane equivalents ln(z)/T, 1/s.
    stable : bool
        Whether every pole lies strictly inside the unit circle.
    step_t_s, step_y : numpy.ndarray
        The unit step response of the reference-to-output loop (unit of the channel per unit of
        reference), clipped at +-:data:`STEP_CLIP`.
    """

    gain_ratio: float
    poles_z: np.ndarray
    poles_s: np.ndarray
    stable: bool
    step_t_s: np.ndarray
    step_y: np.ndarray

    def as_dict(self) -> dict[str, Any]:
        """The loop as ``GET /api/control_view`` serves it (plain lists of floats; the step
        response rounded to :data:`STEP_DECIMALS`, the poles in full)."""
        return {
            "gain_ratio": float(self.gain_ratio),
            "poles_z": [[float(p.real), float(p.imag)] for p in self.poles_z],
            "poles_s": [[float(p.real), float(p.imag)] for p in self.poles_s],
            "stable": bool(self.stable),
            "step": {"t_s": np.round(self.step_t_s, 9).tolist(),
                     "y": np.round(self.step_y, STEP_DECIMALS).tolist()},
        }


def analyse(gains: PIDAGains, T_s: float, gain_ratio: float = 1.0,
            duration_s: float = STEP_DURATION_S) -> LoopAnalysis:
    """Poles, stability and step response of the closed loop at ``gain_ratio``.

    Parameters
    ----------
    gains : PIDAGains
        The controller (Table 2 and the derivative filter).
    T_s : float
        Sample time, s.
    gain_ratio : float
        g = M K, finite and >= 0.
    duration_s : float
        Length of the step response, s.

    Raises
    ------
    ValueError
        If ``gain_ratio`` is negative or not finite, or ``duration_s`` is not positive.
    """
    if not (math.isfinite(gain_ratio) and gain_ratio >= 0.0):
        raise ValueError("gain_ratio: must be finite and >= 0")
    if not (math.isfinite(duration_s) and duration_s > 0.0):
        raise ValueError("duration_s: must be positive")
    loop = closed_loop(gains, T_s, gain_ratio)
    poles_z = np.sort_complex(loop.poles())
    n = round(duration_s / T_s)
    t = np.arange(n + 1) * T_s
    y = np.asarray(ct.step_response(loop, t).outputs, dtype=float).ravel()
    y = np.clip(np.nan_to_num(y, nan=STEP_CLIP, posinf=STEP_CLIP, neginf=-STEP_CLIP),
                -STEP_CLIP, STEP_CLIP)
    return LoopAnalysis(float(gain_ratio), poles_z, s_plane(poles_z, T_s),
                        bool(np.all(np.abs(poles_z) < 1.0)), t, y)


def spectral_radius(gains: PIDAGains, T_s: float, gain_ratio: float) -> float:
    """The largest pole magnitude of the closed loop at ``gain_ratio`` (< 1: stable)."""
    return float(np.max(np.abs(closed_loop(gains, T_s, gain_ratio).poles())))


def _crossing(gains: PIDAGains, T_s: float, inside: float, outside: float,
              rtol: float) -> float:
    """Bisect (geometrically) the g between a stable ``inside`` and an unstable ``outside``."""
    while abs(outside - inside) > rtol * inside:
        mid = math.sqrt(inside * outside)
        if spectral_radius(gains, T_s, mid) < 1.0:
            inside = mid
        else:
            outside = mid
    return math.sqrt(inside * outside)


def gain_margins(gains: PIDAGains, T_s: float, rtol: float = 1e-9,
                 g_span: float = 1e6) -> tuple[float, float]:
    """The loop gain ratios at which a closed-loop pole leaves the unit circle.

    The design is stable at g = 1; below ``g_low`` the integral wins (the continuous loop
    (1 + g Ka) s^3 + g Kd s^2 + g Kp s + g Ki needs g (Kd Kp - Ka Ki) > Ki), above ``g_high`` the
    sampled loop with its derivative filter loses phase.

    Parameters
    ----------
    gains, T_s
        As in :func:`analyse`.
    rtol : float
        Relative tolerance of the bisection.
    g_span : float
        Search from 1/g_span to g_span; a margin beyond it is reported as 0 or inf.

    Returns
    -------
    g_low, g_high : float
        The loop is stable for g_low < g < g_high.

    Raises
    ------
    ValueError
        If the design itself (g = 1) is not stable.
    """
    if spectral_radius(gains, T_s, 1.0) >= 1.0:
        raise ValueError("gains: the designed loop (g = 1) is not stable")
    bounds = []
    for factor in (1.0 / 2.0, 2.0):
        g = 1.0
        while spectral_radius(gains, T_s, g * factor) < 1.0:
            g *= factor
            if not 1.0 / g_span <= g <= g_span:
                break
        else:
            bounds.append(_crossing(gains, T_s, g, g * factor, rtol))
            continue
        bounds.append(0.0 if factor < 1.0 else math.inf)
    return bounds[0], bounds[1]


def fixed_gain_ratio(config: SimConfig, mass_kg: float) -> np.ndarray:
    """(4,) the fixed gain's loop gain ratio M0/M* = K(m)/K(m0) per channel at ``mass_kg``."""
    quad = config.quad
    return nominal_M(config) * linear_gains(mass_kg, quad, gain_coefficients(quad))


def fixed_gain_limit_kg(config: SimConfig, channel: str, g_high: float | None = None,
                        mass_max_kg: float = 1e4) -> float:
    """The total mass above which the fixed gain's ``channel`` loop leaves the unit circle.

    Solves M0/M*(m) = g_high by bisection on the mass (the ratio grows with the mass on roll,
    pitch and yaw, where K follows the hover speed; it falls on altitude, which never crosses);
    inf if it does not cross below ``mass_max_kg``.
    """
    c = CHANNELS.index(channel)
    if g_high is None:
        g_high = gain_margins(config.gains, config.sample_time_s)[1]
    lo, hi = config.quad.mass0_kg, mass_max_kg
    if fixed_gain_ratio(config, hi)[c] < g_high:
        return math.inf
    while hi - lo > 1e-9 * hi:
        mid = 0.5 * (lo + hi)
        if fixed_gain_ratio(config, mid)[c] < g_high:
            lo = mid
        else:
            hi = mid
    return 0.5 * (lo + hi)


def frame_gain_ratios(frame: Mapping[str, float], config: SimConfig) -> dict[str, dict[str, float]]:
    """Per channel the loop gain ratios of a telemetry frame: designed, adaptive and fixed.

    adaptive = M_<ch>/M_ideal_<ch> (the flight's multiplier against M* = 1/K at the frame's mass);
    fixed = M0/M_ideal_<ch> with M0 the fixed gain of ``config`` (:func:`sim_core.rows.nominal_M`).
    """
    M0 = nominal_M(config)
    out: dict[str, dict[str, float]] = {}
    for c, ch in enumerate(CHANNELS):
        M_ideal = float(frame[f"M_ideal_{ch}"])
        out[ch] = {"designed": 1.0, "adaptive": float(frame[f"M_{ch}"]) / M_ideal,
                   "fixed": float(M0[c]) / M_ideal}
    return out


def _loop_dict(gains: PIDAGains, T_s: float, g: float, duration_s: float) -> dict[str, Any]:
    if not (math.isfinite(g) and g >= 0.0):
        # A diverged flight's frame (NaN mass or M) has no loop to analyse.
        return {"gain_ratio": None, "poles_z": [], "poles_s": [], "stable": False,
                "step": {"t_s": [], "y": []}}
    return analyse(gains, T_s, g, duration_s).as_dict()


def control_view(frame: Mapping[str, float], config: SimConfig,
                 duration_s: float = STEP_DURATION_S) -> dict[str, Any]:
    """The control view of one frame: per channel the designed, adaptive and fixed loops.

    Parameters
    ----------
    frame : mapping
        At least ``t_s``, ``mass_kg``, ``M_<ch>`` and ``M_ideal_<ch>`` of every channel.
    config : SimConfig
        The flight's parameters (gains, sample time, the fixed gain's m0).
    duration_s : float
        Length of the step responses, s.

    Returns
    -------
    dict
        ``{"t_s", "mass_kg", "sample_time_s", "channels": {ch: {"loops": {loop: {...}}}}}``, each
        loop as :meth:`LoopAnalysis.as_dict` (``gain_ratio`` None, no poles, for a non-finite g).
    """
    gains, T_s = config.gains, config.sample_time_s
    designed = _loop_dict(gains, T_s, 1.0, duration_s)  # the same loop on every channel
    channels = {}
    for ch, ratios in frame_gain_ratios(frame, config).items():
        loops = {"designed": designed}
        for name in LOOPS[1:]:
            loops[name] = _loop_dict(gains, T_s, ratios[name], duration_s)
        channels[ch] = {"loops": loops}
    return {"t_s": float(frame["t_s"]), "mass_kg": float(frame["mass_kg"]),
            "sample_time_s": float(T_s), "channels": channels}


__all__ = [
    "LOOPS", "STEP_CLIP", "STEP_DECIMALS", "STEP_DURATION_S", "LoopAnalysis", "analyse", "closed_loop",
    "control_view", "controller", "fixed_gain_limit_kg", "fixed_gain_ratio", "frame_gain_ratios",
    "gain_margins", "open_loop", "plant", "s_plane", "spectral_radius",
]
