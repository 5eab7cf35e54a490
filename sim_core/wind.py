"""Wind on the quad: the Dryden turbulence filters behind the engine's wind (mean, turbulence, gust).

World frame: x north, y west, z up. :attr:`WindParams.dir_rad` is the heading the wind blows
*toward*, measured from +x toward +y, so the mean wind is ``speed * (cos dir, sin dir, 0)``.

Turbulence follows the MIL-F-8785C / MIL-HDBK-1797 low-altitude Dryden model. Its three components
are filtered white noise in wind axes: ``u`` along the mean-wind heading, ``v`` 90 degrees to its
left (a +90 degree rotation about z) and ``w`` up. The shaping filters are discretised *exactly*
(state transition by the matrix exponential, process noise by Van Loan's method), so the stationary
standard deviation of every component equals the requested sigma at any sample time. Scaling the
white noise by a dt-dependent guess instead, as some simulators do, gets it wrong by orders of
magnitude.

This module derives the filters' coefficients from the parameters, and its compiled
:func:`wind_step` is the engine's wind: the mean wind, the filters and the gust.
Random stream: every step draws exactly :data:`sim_core.layout.DRAWS_PER_STEP` standard
normals, in the order (u, v1, v2, w1, w2), whatever the turbulence level. Switching the level
therefore never shifts the stream, and a run is reproducible from its seed alone.
"""

from __future__ import annotations

import math
from typing import NamedTuple

import numpy as np

from ._jit import jit, jit_inline
from .layout import DR, ME, MP
from .params import TURBULENCE_LEVELS, WindParams

FT_M = 0.3048
"""One foot in metres; MIL-F-8785C states its low-altitude model in feet."""

KT_MPS = 1852.0 / 3600.0
"""One knot in m/s."""

W20_KT: dict[str, float] = {"none": 0.0, "light": 15.0, "moderate": 30.0, "severe": 45.0}
"""Wind speed at 20 ft (6 m) per turbulence level, knots (MIL-F-8785C figure 10 / MIL-HDBK-1797)."""

H_MIN_FT = 10.0
H_MAX_FT = 1000.0
"""The low-altitude model is defined from 10 ft to 1000 ft; altitudes outside are clamped."""

ALT_TOLERANCE_M = 0.5
"""Turbulence coefficients are recomputed only once the altitude moves this far from the altitude
they were computed at (the scale lengths change by well under 1 % per 0.5 m above the 3 m clamp)."""

ALT_BUCKET_M = 0.5
"""Coefficients are computed at the altitude rounded to this grid, so a climb and the descent back
use the same coefficients."""

V_FLOOR_MPS = 0.1
"""Lowest airspeed used for the frozen-turbulence time scale L/V, even if ``min_airspeed_mps`` is
set to zero: V = 0 would make L/V infinite."""

_SQRT3 = math.sqrt(3.0)


# --------------------------------------------------------------------------------------------------
# Pure helpers
# --------------------------------------------------------------------------------------------------


def dryden_scales(altitude_m: float, level: str) -> tuple[float, float, float, float, float, float]:
    """Turbulence intensities and scale lengths of the MIL-F-8785C low-altitude Dryden model.

    Parameters
    ----------
    altitude_m : float
        Height above ground, m. Clamped to the model's range of 10 ft to 1000 ft (3.048 m to
        304.8 m).
    level : str
        One of :data:`~sim_core.params.TURBULENCE_LEVELS`: ``"none"``, ``"light"`` (W20 = 15 kt),
        ``"moderate"`` (30 kt) or ``"severe"`` (45 kt).

    Returns
    -------
    sigma_u, sigma_v, sigma_w : float
        Standard deviations of the longitudinal, lateral and vertical components, m/s. All zero for
        ``"none"``.
    L_u, L_v, L_w : float
        Scale lengths, m. They depend on altitude only, so they are valid for ``"none"`` too.

    Raises
    ------
    ValueError
        If ``level`` is not a known turbulence level.

    Notes
    -----
    With h in feet, ``L_w = h``, ``L_u = L_v = h / (0.177 + 0.000823 h)^1.2``,
    ``sigma_w = 0.1 W20`` and ``sigma_u = sigma_v = sigma_w / (0.177 + 0.000823 h)^0.4``.
    """
    if level not in W20_KT:
        raise ValueError(
            f"turbulence: must be one of {', '.join(TURBULENCE_LEVELS)}, got {level!r}"
        )
    h_ft = min(max(altitude_m / FT_M, H_MIN_FT), H_MAX_FT)
    k = 0.177 + 0.000823 * h_ft
    L_w = h_ft * FT_M
    L_u = h_ft / k**1.2 * FT_M
    sigma_w = 0.1 * W20_KT[level] * KT_MPS
    sigma_u = sigma_w / k**0.4
    return sigma_u, sigma_u, sigma_w, L_u, L_u, L_w


class DrydenFilter(NamedTuple):
    """Exact discretisation of one Dryden shaping filter.

    The recursion is ``x[k+1] = phi @ x[k] + chol @ n[k]`` with ``n[k]`` standard normal (one entry
    per state), and the turbulence is ``y[k] = (c @ x[k])[0]``.

    Attributes
    ----------
    phi : numpy.ndarray
        (n, n) state transition ``expm(A dt)``, dimensionless.
    qd : numpy.ndarray
        (n, n) discrete process-noise covariance (Van Loan), dimensionless.
    chol : numpy.ndarray
        (n, n) lower Cholesky factor of ``qd``.
    c : numpy.ndarray
        (1, n) output matrix, m/s per unit state, renormalised so the stationary output variance is
        exactly ``sigma**2``.
    stationary_cov : numpy.ndarray
        (n, n) stationary state covariance from the discrete Lyapunov equation.
    gain_correction : float
        Factor by which ``c`` exceeds the MIL transfer-function gain (sigma-independent). It is
        ``sqrt(pi)`` to rounding: the MIL spectra are one-sided in omega
        (``sigma^2 = integral_0^inf Phi(omega) d omega``) whereas the recursion is driven by
        unit-intensity white noise, for which the MIL gain yields ``sigma^2 / pi``.
    """

    phi: np.ndarray
    qd: np.ndarray
    chol: np.ndarray
    c: np.ndarray
    stationary_cov: np.ndarray
    gain_correction: float


def dryden_discrete(sigma: float, L: float, V: float, dt: float, order: int) -> DrydenFilter:
    """Exactly discretise a Dryden shaping filter driven by continuous white noise.

    Parameters
    ----------
    sigma : float
        Requested standard deviation of the output, m/s (>= 0).
    L : float
        Scale length, m (> 0).
    V : float
        Airspeed that converts the frozen spatial field into time, m/s (> 0).
    dt : float
        Sample time, s (> 0).
    order : int
        1 for the longitudinal filter ``H_u = sigma sqrt(2L/(pi V)) / (1 + (L/V) s)``; 2 for the
        lateral and vertical filter
        ``H = sigma sqrt(L/(pi V)) (1 + sqrt(3) (L/V) s) / (1 + (L/V) s)^2``.

    Returns
    -------
    DrydenFilter
        ``phi``, ``qd``, ``chol``, ``c``, the stationary state covariance and the gain correction.

    Raises
    ------
    ValueError
        If an argument is out of range.

    Notes
    -----
    With ``tau = L / V`` the realisation used is ``A = At / tau``, ``B = bt / sqrt(tau)`` with
    ``At = [[-1]]``, ``bt = [1]`` (order 1) or ``At = [[0, 1], [-1, -2]]``, ``bt = [0, 1]`` and the
    numerator ``[1, sqrt(3)]`` (order 2). The states are dimensionless and their stationary
    covariance (1/2, respectively identity / 4) does not depend on tau, sigma or dt, which is what
    lets the engine change coefficients without disturbing the stationarity of its states.
    ``phi = expm(A dt)``; ``qd`` is obtained from ``expm([[-A, B B^T], [0, A^T]] dt)`` (Van Loan),
    which is the exact covariance of the integrated white noise over one step, so the discrete
    stationary variance equals the continuous one at any dt. It is nevertheless verified through
    :func:`scipy.linalg.solve_discrete_lyapunov` and ``c`` is rescaled by
    ``sigma / sqrt(c Sigma c^T)``; that rescaling is ``sqrt(pi)`` (see
    :attr:`DrydenFilter.gain_correction`) times ``1 + O(1e-12)`` from rounding.
    """
    if order not in (1, 2):
        raise ValueError(f"order: must be 1 or 2, got {order!r}")
    if not (math.isfinite(sigma) and sigma >= 0.0):
        raise ValueError(f"sigma: must be finite and >= 0, got {sigma!r}")
    for name, value in (("L", L), ("V", V), ("dt", dt)):
        if not (math.isfinite(value) and value > 0.0):
            raise ValueError(f"{name}: must be finite and > 0, got {value!r}")
    tau = L / V
    if order == 1:
        A = np.array([[-1.0]]) / tau
        B = np.array([[1.0]]) / math.sqrt(tau)
        # C reproduces the MIL transfer function for sigma = 1; sigma is applied at the end so that
        # sigma = 0 ("none") still yields valid, stationary state dynamics.
        c_mil = math.sqrt(2.0 * L / (math.pi * V)) / math.sqrt(tau) * np.array([[1.0]])
    else:
        A = np.array([[0.0, 1.0], [-1.0, -2.0]]) / tau
        B = np.array([[0.0], [1.0]]) / math.sqrt(tau)
        c_mil = math.sqrt(L / (math.pi * V)) / math.sqrt(tau) * np.array([[1.0, _SQRT3]])
    # scipy.linalg takes a tenth of a second to import: this reference construction loads it when
    # it is first used (the engine flies the closed forms of _coefficients), not with the server.
    from scipy.linalg import expm, solve_discrete_lyapunov

    n = A.shape[0]
    phi = expm(A * dt)
    # Van Loan: the upper-right block of expm(M dt) is expm(-A dt) Qd, so Qd = Phi @ F12.
    M = np.zeros((2 * n, 2 * n))
    M[:n, :n] = -A
    M[:n, n:] = B @ B.T
    M[n:, n:] = A.T
    F = expm(M * dt)
    qd = phi @ F[:n, n:]
    qd = 0.5 * (qd + qd.T)
    chol = np.linalg.cholesky(qd)
    cov = solve_discrete_lyapunov(phi, qd)
    cov = 0.5 * (cov + cov.T)
    raw_var = float((c_mil @ cov @ c_mil.T)[0, 0])
    correction = 1.0 / math.sqrt(raw_var)
    c = (sigma * correction) * c_mil
    return DrydenFilter(phi, qd, chol, c, cov, correction)


def airspeed_for_turbulence(params: WindParams) -> float:
    """Airspeed that sets the frozen-turbulence time scale L/V, m/s.

    ``max(speed_mps, min_airspeed_mps, V_FLOOR_MPS)``: a hovering quad in calm air still sees
    turbulence evolve at ``min_airspeed_mps``.
    """
    return max(params.speed_mps, params.min_airspeed_mps, V_FLOOR_MPS)


# --------------------------------------------------------------------------------------------------
# Stateful wind model
# --------------------------------------------------------------------------------------------------

# Per-filter coefficients as plain floats, because Python float arithmetic on a handful of numbers
# is several times faster than small numpy operations in the per-step hot path.
_Coeffs = tuple[float, ...]


def _tail(x: float, k: int) -> float:
    """1 - e^-x (1 + x + ... + x^k / k!), accurate also where it is tiny (x small)."""
    if x > 1.0:
        return 1.0 - math.exp(-x) * sum(x**j / math.factorial(j) for j in range(k + 1))
    term = x ** (k + 1) / math.factorial(k + 1)
    total = 0.0
    j = k + 1
    while term > 1e-18 * total or total == 0.0:
        total += term
        j += 1
        term *= x / j
        if term == 0.0:
            break
    return math.exp(-x) * total


def _coefficients(level: str, altitude_m: float, V: float, dt: float) -> _Coeffs:
    """Flatten the three filters into the floats that the engine's wind step uses, in closed form.

    Layout: :data:`sim_core.layout.DRYDEN`, u (phi, l, c), then v and w each as (p00, p01, p10,
    p11, l00, l10, l11, c0, c1), where p is ``phi``, l the lower Cholesky factor and c the output
    row.

    In the normalised realisation of :func:`dryden_discrete` everything depends on r = dt V / L
    alone, and exactly: order 1 has phi = e^-r, stationary covariance 1/2 and so
    qd = (1 - e^-2r) / 2, c = sigma sqrt(2); order 2 (a double pole at -1/tau) has
    phi = e^-r [[1 + r, r], [-r, 1 - r]], stationary covariance I/4 (so qd = (I - phi phi^T)/4,
    evaluated below as its integral to keep small r exact), c = sigma [1, sqrt(3)]. These equal
    the expm / Van Loan / Lyapunov construction of
    :func:`dryden_discrete` (a test holds them to it) at a few microseconds per call, so the engine
    needs no coefficient cache as the altitude changes.
    """
    s_u, s_v, s_w, L_u, L_v, L_w = dryden_scales(altitude_m, level)
    r = dt * V / L_u
    out: list[float] = [math.exp(-r), math.sqrt(-0.5 * math.expm1(-2.0 * r)),
                        s_u * math.sqrt(2.0)]
    for sigma, L in ((s_v, L_v), (s_w, L_w)):
        r = dt * V / L
        e = math.exp(-r)
        p00, p01, p10, p11 = e * (1.0 + r), e * r, -e * r, e * (1.0 - r)
        # qd = integral_0^r e^(A s) b b^T e^(A^T s) ds with e^(A s) b = e^-s (s, 1 - s): the
        # moments I_k = integral_0^r s^k e^-2s ds, written without cancellation for small r.
        i0 = _tail(2.0 * r, 0) / 2.0
        i1 = _tail(2.0 * r, 1) / 4.0
        i2 = _tail(2.0 * r, 2) / 4.0
        q00, q10, q11 = i2, i1 - i2, i0 - 2.0 * i1 + i2
        l00 = math.sqrt(q00)
        l10 = q10 / l00
        l11 = math.sqrt(max(q11 - l10 * l10, 0.0))
        out += [p00, p01, p10, p11, l00, l10, l11, sigma, sigma * _SQRT3]
    return tuple(out)




@jit_inline
def dryden_step(cf: np.ndarray, st: np.ndarray, normals: np.ndarray,
                j: int) -> tuple[float, float, float]:
    """The turbulence (u, v, w) of the filters' state, then one step of the filters.

    ``cf`` is one altitude's coefficients (:data:`sim_core.layout.DRYDEN`), ``st`` a member's
    environment state (:data:`sim_core.layout.MEMBER_STATE`, advanced in place), ``normals[j]``
    (5,) the step's unit normal draws (u, v twice, w twice).
    """
    xu, xv1, xv2, xw1, xw2 = st[ME.xu], st[ME.xv1], st[ME.xv2], st[ME.xw1], st[ME.xw2]
    tu = cf[DR.u_c] * xu
    tv = cf[DR.v_c] * xv1 + cf[DR.v_c + 1] * xv2
    tw = cf[DR.w_c] * xw1 + cf[DR.w_c + 1] * xw2
    v, w = DR.v_phi, DR.w_phi
    n0, n1, n2, n3, n4 = (normals[j, 0], normals[j, 1], normals[j, 2], normals[j, 3],
                          normals[j, 4])
    st[ME.xu] = cf[DR.u_phi] * xu + cf[DR.u_l] * n0
    st[ME.xv1] = cf[v] * xv1 + cf[v + 1] * xv2 + cf[DR.v_l] * n1
    st[ME.xv2] = cf[v + 2] * xv1 + cf[v + 3] * xv2 + (cf[DR.v_l + 1] * n1 + cf[DR.v_l + 2] * n2)
    st[ME.xw1] = cf[w] * xw1 + cf[w + 1] * xw2 + cf[DR.w_l] * n3
    st[ME.xw2] = cf[w + 2] * xw1 + cf[w + 3] * xw2 + (cf[DR.w_l + 1] * n3 + cf[DR.w_l + 2] * n4)
    return tu, tv, tw


@jit
def gust_mps(amplitude_mps: float, start_s: float, length_s: float, t_s: float) -> float:
    """The 1-cosine gust's speed at ``t_s``: A/2 (1 - cos(2 pi (t - start) / length)) during
    the gust, 0 outside it."""
    if length_s <= 0.0 or t_s < start_s or t_s > start_s + length_s:
        return 0.0
    return 0.5 * amplitude_mps * (1.0 - math.cos(2.0 * math.pi * (t_s - start_s) / length_s))


@jit_inline
def wind_step(mp: np.ndarray, st: np.ndarray, table: np.ndarray, t_s: float, h_m: float,
              normals: np.ndarray, out: np.ndarray, j: int) -> None:
    """One member's wind at ``t_s`` into ``out[j]`` (3,), world frame (x north, y west, z up).

    The mean wind, the Dryden turbulence at height ``h_m`` (the coefficients of the nearest
    altitude bucket of ``table`` (buckets, DRYDEN.size), changed only when the height leaves the
    current bucket's tolerance) and the gust along the mean wind's direction. ``mp`` and ``st``
    are the member's rows (:data:`sim_core.layout.MEMBER_PARAMS`,
    :data:`sim_core.layout.MEMBER_STATE`), ``normals[j]`` the step's draws.
    """
    c, s = mp[MP.wind_cos], mp[MP.wind_sin]
    turb_x = turb_y = turb_z = 0.0
    if mp[MP.turbulence] != 0.0:
        tol, bucket_m = mp[MP.alt_tolerance_m], mp[MP.alt_bucket_m]
        if not abs(h_m - st[ME.alt_ref_m]) <= tol:  # also when alt_ref is NaN (a reset)
            clamped = min(max(h_m, mp[MP.h_min_m]), mp[MP.h_max_m])
            if not abs(clamped - st[ME.alt_ref_m]) <= tol:
                st[ME.bucket] = np.rint(clamped / bucket_m)
                st[ME.alt_ref_m] = st[ME.bucket] * bucket_m
        tu, tv, turb_z = dryden_step(table[int(st[ME.bucket])], st, normals, j)
        turb_x, turb_y = tu * c - tv * s, tu * s + tv * c
    g = gust_mps(mp[MP.gust_amplitude_mps], mp[MP.gust_start_s], mp[MP.gust_length_s], t_s)
    out[j, 0] = mp[MP.wind_x_mps] + turb_x + g * c
    out[j, 1] = mp[MP.wind_y_mps] + turb_y + g * s
    out[j, 2] = turb_z
