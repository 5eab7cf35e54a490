"""The lumped-mass cable: the tether as point masses joined by spring-dampers that only pull.

Frame: world NED (x north, y east, z down), the ground at z = 0, so a node above the ground has
z <= 0. Node 0 is the winch at the anchor (ax, ay, 0), fixed. Node ``n_nodes`` is the attachment
at the quad: its position and velocity come from the quad at every call. Nodes 1 .. n_nodes - 1
are point masses. The line is MoorDyn's lumped-mass line (FloatingArrayDesign/MoorDyn,
source/Line.cpp) in air instead of water:

- ``n_nodes`` segments of equal unstretched length l0 = L / n_nodes for the paid-out length L;
  the interior nodes weigh rho l0, the two end nodes rho l0 / 2;
- axial tension T = EA (l - l0) / l0 + c dl/dt with c = zeta sqrt(EA rho) (MoorDyn's
  BA = zeta l0 sqrt(EA rho), zeta the damping ratio of the segments' odd-even axial mode), and
  T = 0 whenever that is negative: a segment pulls but never pushes, and damps only while taut;
- gravity on every node;
- the drag of each segment in the relative wind, split along the segment's direction:
  normal 0.5 rho_air Cd_n d l0 |v_n| v_n, tangential 0.5 rho_air Cd_t pi d l0 |v_t| v_t
  (MoorDyn's wetted-area convention), half to each end node;
- ground contact: a node cannot go below z = 0 (an inelastic projection of its velocity), and
  the impulse that stops it bounds the Coulomb friction impulse on its horizontal velocity, so a
  node resting on the ground sticks until the horizontal force exceeds mu times its weight;
- a winch at the anchor: the paid-out length tracks (1 + slack) times the straight distance from
  the anchor to the attachment, at least ``min_length_m``, rate-limited by the winch speed; the
  length comes out of (goes into) the anchor, so the nodes slide along the cable to their
  material points (:func:`winch_resample`).

Integration (docs/cable.md has the analysis): symplectic Euler substeps in which the segment
tensions are implicit (backward Euler on the axial spring-dampers, :func:`solve_tensions`), so
the stiff axial mode sets no limit on the step. The transverse (wave) motion, the drag, the
contact and the winch are explicit; :func:`stable_substeps` raises the substep count to what
their limits need.

The attachment is either kinematic (moved along the quad's velocity over the call) or dynamic:
given the mass the caller integrates the quad's translation with and the acceleration of all the
other forces on it, the quad's point mass is integrated inside the substeps, which keeps a light
quad on a heavy, stiff cable stable at the flight's step. :func:`cable_step` returns the mean
force on the quad over the call (the impulse divided by the step), which the caller holds over
its own integration of the quad.

Every function that runs in the step is compiled (numba, no Python objects) and writes into
arrays the caller owns; :func:`cable_work` allocates the scratch rows once.
"""

from __future__ import annotations

import math
from collections.abc import Mapping

import numpy as np

from ._jit import jit
from .layout import CABLE_PARAMS, CP, Layout

#: Defaults of :data:`CABLE_PARAMS` and their sources (docs/cable.md discusses each).
CABLE_DEFAULTS: dict[str, float] = {
    "density_kg_per_m": 0.2,  # the paper's eq. 24
    "diameter_m": 0.008,  # an estimate: a 0.2 kg/m power tether, mean density 4000 kg/m^3
    "Cd_normal": 1.2,  # circular cylinder in cross flow, Re 1e3-1e5 (Hoerner)
    "Cd_tangential": 0.008,  # skin friction 0.074 Re_L^-0.2 on the wetted area pi d l0
    "EA_N": 1.0e5,  # about 1 mm^2 of aramid strength member, E about 100 GPa
    "damping_ratio": 0.8,  # MoorDyn's recommended -0.8 .. -1 for the segment mode
    "air_density_kg_per_m3": 1.225,  # ISA sea level
    "g_mps2": 9.81,
    "friction_coeff": 0.5,  # an estimate: a jacketed cable on grass or concrete
    "winch_speed_mps": 3.0,  # an estimate for a ground station; the paper's climb needs 0.16
    "winch_slack": 0.05,
    "min_length_m": 0.5,
    "anchor_x_m": 0.0,
    "anchor_y_m": 0.0,
}

#: Columns of the scratch rows (one row per node or segment) of :func:`cable_step`.
CABLE_WORK = Layout("cable_work", [
    ("length_m", 1), ("unit", 3),  # segment j: stretched length, unit vector node j -> j + 1
    ("tension_N", 1), ("active", 1),  # segment j: tension, whether it is taut in the solve
    ("free_N", 1),  # segment j: its tension at the predicted stretch, before the impulses
    ("dot_self", 1), ("dot_lo", 1), ("dot_hi", 1),  # u*_j . u_j, u*_j . u_{j-1}, u*_j . u_{j+1}
    ("diag", 1), ("lower", 1), ("upper", 1), ("rhs", 1), ("cprime", 1),  # the tridiagonal rows
    ("force_N", 3),  # node i: gravity and drag
    ("vstar", 3),  # node i: velocity after the explicit forces, before the tensions
])
CW = CABLE_WORK.at

#: Fraction of the explicit stability limit a substep may use (the tensions change within a call).
COURANT = 0.5
#: The most substeps one call takes, which bounds a call's cost.
MAX_SUBSTEPS = 400
#: A segment shorter than this has no direction: it carries no tension, its drag is all normal.
TINY_M = 1e-9


def cable_params_row(values: Mapping[str, float] | None = None) -> np.ndarray:
    """A :data:`CABLE_PARAMS` row from :data:`CABLE_DEFAULTS` and ``values``, validated.

    Raises
    ------
    KeyError
        For a name that is not a cable parameter.
    ValueError
        For a value that is not finite, or out of its range; the message names the field.
    """
    merged = {**CABLE_DEFAULTS, **(values or {})}
    if not set(merged) <= set(CABLE_PARAMS.at._fields):
        raise KeyError("cable_params: a name is not a cable parameter")
    positive = ("density_kg_per_m", "diameter_m", "EA_N", "min_length_m")
    for name, value in merged.items():
        v = float(value)
        if not math.isfinite(v):
            raise ValueError(f"cable_params.{name}: must be finite")
        if name in positive and v <= 0.0:
            raise ValueError(f"cable_params.{name}: must be positive")
        if name not in ("anchor_x_m", "anchor_y_m") and v < 0.0:
            raise ValueError(f"cable_params.{name}: must not be negative")
    return CABLE_PARAMS.pack(merged)


def cable_work(n_nodes: int) -> np.ndarray:
    """Scratch rows for :func:`cable_step` of a cable of ``n_nodes`` segments (reusable)."""
    if n_nodes < 2:
        raise ValueError("n_nodes: a cable needs at least 2 segments")
    return np.zeros((n_nodes + 1, CABLE_WORK.size))


@jit
def segment_geometry(pos: np.ndarray, n_nodes: int, work: np.ndarray) -> None:
    """Each segment's stretched length and unit vector (node j toward node j + 1) into ``work``.

    A segment shorter than :data:`TINY_M` gets the zero vector.
    """
    for j in range(n_nodes):
        dx = pos[j + 1, 0] - pos[j, 0]
        dy = pos[j + 1, 1] - pos[j, 1]
        dz = pos[j + 1, 2] - pos[j, 2]
        length = math.sqrt(dx * dx + dy * dy + dz * dz)
        work[j, CW.length_m] = length
        inv = 1.0 / length if length > TINY_M else 0.0
        work[j, CW.unit] = dx * inv
        work[j, CW.unit + 1] = dy * inv
        work[j, CW.unit + 2] = dz * inv


@jit
def segment_drag(ux: float, uy: float, uz: float, l0_m: float, rel_x: float, rel_y: float,
                 rel_z: float, cp: np.ndarray) -> tuple[float, float, float]:
    """The air's drag on one segment (N, NED), normal and tangential (MoorDyn's split).

    Parameters
    ----------
    ux, uy, uz : float
        The segment's unit vector (zero for a segment without a direction: all flow is normal).
    l0_m : float
        The segment's unstretched length.
    rel_x, rel_y, rel_z : float
        The wind relative to the segment (wind minus the mean of its nodes' velocities), m/s.
    cp : numpy.ndarray, shape (CABLE_PARAMS.size,)
    """
    along = rel_x * ux + rel_y * uy + rel_z * uz
    tx, ty, tz = along * ux, along * uy, along * uz
    nx, ny, nz = rel_x - tx, rel_y - ty, rel_z - tz
    q = 0.5 * cp[CP.air_density_kg_per_m3] * cp[CP.diameter_m] * l0_m
    kn = q * cp[CP.Cd_normal] * math.sqrt(nx * nx + ny * ny + nz * nz)
    kt = q * cp[CP.Cd_tangential] * math.pi * abs(along)
    return kn * nx + kt * tx, kn * ny + kt * ty, kn * nz + kt * tz


@jit
def node_forces(vel: np.ndarray, n_nodes: int, cp: np.ndarray, l0_m: float,
                wind_ned: np.ndarray, work: np.ndarray) -> None:
    """Gravity and drag on every node (N, NED) into ``work[:, force_N]``; needs the geometry.

    Node masses are rho l0 inside and rho l0 / 2 at the two ends; each segment's drag
    (:func:`segment_drag`) goes half to each of its end nodes.
    """
    m_in = cp[CP.density_kg_per_m] * l0_m
    g = cp[CP.g_mps2]
    for i in range(n_nodes + 1):
        work[i, CW.force_N] = 0.0
        work[i, CW.force_N + 1] = 0.0
        work[i, CW.force_N + 2] = (0.5 if i == 0 or i == n_nodes else 1.0) * m_in * g
    for j in range(n_nodes):
        rx = wind_ned[0] - 0.5 * (vel[j, 0] + vel[j + 1, 0])
        ry = wind_ned[1] - 0.5 * (vel[j, 1] + vel[j + 1, 1])
        rz = wind_ned[2] - 0.5 * (vel[j, 2] + vel[j + 1, 2])
        fx, fy, fz = segment_drag(work[j, CW.unit], work[j, CW.unit + 1], work[j, CW.unit + 2],
                                  l0_m, rx, ry, rz, cp)
        for i in (j, j + 1):
            work[i, CW.force_N] += 0.5 * fx
            work[i, CW.force_N + 1] += 0.5 * fy
            work[i, CW.force_N + 2] += 0.5 * fz


@jit
def _thomas(work: np.ndarray, n_nodes: int) -> None:
    """Solve the tridiagonal rows in ``work`` for the tensions (Thomas; the rows are diagonally
    dominant while a segment turns little within a substep, which keeps it stable)."""
    m = work[0, CW.diag]
    work[0, CW.cprime] = work[0, CW.upper] / m
    work[0, CW.tension_N] = work[0, CW.rhs] / m
    for j in range(1, n_nodes):
        m = work[j, CW.diag] - work[j, CW.lower] * work[j - 1, CW.cprime]
        work[j, CW.cprime] = work[j, CW.upper] / m
        work[j, CW.tension_N] = (work[j, CW.rhs] - work[j, CW.lower] * work[j - 1, CW.tension_N]) / m
    for j in range(n_nodes - 2, -1, -1):
        work[j, CW.tension_N] -= work[j, CW.cprime] * work[j + 1, CW.tension_N]


@jit
def _tension_rows(n_nodes: int, h: float, stiffness: float, damping: float, l0_m: float,
                  work: np.ndarray) -> None:
    """Each segment's free tension (at its predicted end-of-substep stretch, no tension
    impulses) and the direction cosines of its linearisation, into ``work``."""
    for j in range(n_nodes):
        dx = work[j, CW.length_m] * work[j, CW.unit]
        dy = work[j, CW.length_m] * work[j, CW.unit + 1]
        dz = work[j, CW.length_m] * work[j, CW.unit + 2]
        rx = work[j + 1, CW.vstar] - work[j, CW.vstar]
        ry = work[j + 1, CW.vstar + 1] - work[j, CW.vstar + 1]
        rz = work[j + 1, CW.vstar + 2] - work[j, CW.vstar + 2]
        px, py, pz = dx + h * rx, dy + h * ry, dz + h * rz  # the predicted segment
        pred = math.sqrt(px * px + py * py + pz * pz)
        if pred <= TINY_M or work[j, CW.length_m] <= TINY_M:  # no direction: slack
            work[j, CW.free_N] = -1.0
            work[j, CW.dot_self] = work[j, CW.dot_lo] = work[j, CW.dot_hi] = 0.0
            continue
        px, py, pz = px / pred, py / pred, pz / pred
        rate = px * rx + py * ry + pz * rz
        work[j, CW.free_N] = stiffness * (pred - l0_m) + damping * rate
        for col, k in ((CW.dot_self, j), (CW.dot_lo, j - 1), (CW.dot_hi, j + 1)):
            if 0 <= k < n_nodes:
                work[j, col] = (px * work[k, CW.unit] + py * work[k, CW.unit + 1]
                                + pz * work[k, CW.unit + 2])
            else:
                work[j, col] = 0.0


@jit
def solve_tensions(n_nodes: int, h: float, stiffness: float, damping: float, l0_m: float,
                   w_inner: float, w_end: float, work: np.ndarray) -> None:
    """The segments' tensions of one substep, implicit along the segments (backward Euler).

    The explicit forces give each node a velocity v* and each segment a predicted end d* =
    d + h (v*_{j+1} - v*_j) of length l* and direction u*. The tensions act along the
    directions u_j of the substep's start, v' = v* + h w (T_j u_j - T_{j-1} u_{j-1}), and each
    taut segment's tension is its spring-damper at the end of the substep, linearised about the
    prediction: T_j = k (l* + h u* . (dv' - dv*) - l0) + c u* . dv'. That is a tridiagonal
    system in the T_j (SHAKE's linearisation for a stiff spring instead of a rigid rod). A
    segment is taut where its tension comes out positive: an active set, iterated until no
    segment changes side (at most four passes).

    Parameters
    ----------
    n_nodes : int
        Segments.
    h : float
        The substep, s.
    stiffness, damping : float
        Each segment's k = EA / l0 (N/m) and c (N s/m).
    l0_m : float
        Unstretched segment length.
    w_inner, w_end : float
        Inverse masses of the interior nodes and of the attachment (0 when kinematic), 1/kg.
    work : numpy.ndarray
        Holds the geometry and ``vstar``; gets ``tension_N``.
    """
    beta = h * stiffness + damping
    _tension_rows(n_nodes, h, stiffness, damping, l0_m, work)
    for j in range(n_nodes):  # first guess: taut if stretched now or at the prediction
        taut = work[j, CW.free_N] > 0.0 or (work[j, CW.length_m] > l0_m
                                           and work[j, CW.dot_self] != 0.0)
        work[j, CW.active] = 1.0 if taut else 0.0
        work[j, CW.tension_N] = 0.0
    for _ in range(4):
        for j in range(n_nodes):
            if work[j, CW.active] == 0.0:
                work[j, CW.diag], work[j, CW.lower], work[j, CW.upper] = 1.0, 0.0, 0.0
                work[j, CW.rhs] = 0.0
                continue
            w_lo = 0.0 if j == 0 else w_inner
            w_hi = w_end if j == n_nodes - 1 else w_inner
            hb = h * beta
            work[j, CW.diag] = 1.0 + hb * (w_lo + w_hi) * work[j, CW.dot_self]
            work[j, CW.lower] = -hb * w_lo * work[j, CW.dot_lo]
            work[j, CW.upper] = -hb * w_hi * work[j, CW.dot_hi]
            work[j, CW.rhs] = work[j, CW.free_N]
        _thomas(work, n_nodes)
        changed = False
        for j in range(n_nodes):
            if work[j, CW.active] != 0.0:
                if work[j, CW.tension_N] < 0.0:
                    work[j, CW.active], changed = 0.0, True
            elif work[j, CW.dot_self] != 0.0:  # slack: would its neighbours' pull stretch it?
                w_lo = 0.0 if j == 0 else w_inner
                w_hi = w_end if j == n_nodes - 1 else w_inner
                pull = 0.0
                if j > 0:
                    pull += w_lo * work[j, CW.dot_lo] * work[j - 1, CW.tension_N]
                if j + 1 < n_nodes:
                    pull += w_hi * work[j, CW.dot_hi] * work[j + 1, CW.tension_N]
                if work[j, CW.free_N] + h * beta * pull > 0.0:
                    work[j, CW.active], changed = 1.0, True
        if not changed:
            break
    for j in range(n_nodes):
        if work[j, CW.active] == 0.0 or work[j, CW.tension_N] < 0.0:
            work[j, CW.tension_N] = 0.0


@jit
def ground_contact(vel: np.ndarray, i: int, z_m: float, h: float, mu: float) -> None:
    """Node i's velocity projected so that it does not go below the ground within the substep.

    The downward velocity the ground removes (the normal impulse per unit mass) bounds the
    friction impulse: a horizontal velocity within mu times it stops (static friction), a larger
    one loses that much (sliding).
    """
    landing = -z_m / h  # the vertical velocity that ends the substep on the ground
    if vel[i, 2] <= landing:
        return
    removed = vel[i, 2] - landing
    vel[i, 2] = landing
    speed = math.sqrt(vel[i, 0] * vel[i, 0] + vel[i, 1] * vel[i, 1])
    budget = mu * removed
    if speed <= budget:
        vel[i, 0], vel[i, 1] = 0.0, 0.0
    else:
        scale = 1.0 - budget / speed
        vel[i, 0] *= scale
        vel[i, 1] *= scale


@jit
def winch_length_m(paid_out_m: float, distance_m: float, cp: np.ndarray, dt_s: float) -> float:
    """The winch rule: the paid-out length moves toward max(min_length, (1 + slack) distance)
    by at most the winch speed times ``dt_s``."""
    target = max(cp[CP.min_length_m], (1.0 + cp[CP.winch_slack]) * distance_m)
    step = cp[CP.winch_speed_mps] * dt_s
    return paid_out_m + min(max(target - paid_out_m, -step), step)


@jit
def winch_resample(pos: np.ndarray, vel: np.ndarray, n_nodes: int, l0_old_m: float,
                   l0_new_m: float) -> None:
    """Move the free nodes to their material points after the winch changed the segments'
    length from ``l0_old_m`` to ``l0_new_m``.

    The winch pays out and reels in at the anchor: the material at the attachment stays, and
    free node i, (n - i) l0 of cable from the attachment, now sits (n - i) (l0_new - l0_old)
    further along the cable toward the anchor (toward the attachment when reeling in). Its new
    position and velocity are interpolated along its segment, so the hanging part keeps its
    shape and its strain: paying out or reeling in does not pull on the quad. The shift is at
    most one segment (:func:`stable_substeps` keeps the winch's travel per substep below l0).
    """
    d = l0_new_m - l0_old_m
    if d == 0.0:
        return
    if d > 0.0:  # toward the anchor: descending, so node i - 1 still holds its old state
        for i in range(n_nodes - 1, 0, -1):
            f = min((n_nodes - i) * d / l0_old_m, 1.0)
            for a in range(3):
                pos[i, a] += f * (pos[i - 1, a] - pos[i, a])
                vel[i, a] += f * (vel[i - 1, a] - vel[i, a])
    else:  # toward the attachment: ascending, so node i + 1 still holds its old state
        for i in range(1, n_nodes):
            f = min(-(n_nodes - i) * d / l0_old_m, 1.0)
            for a in range(3):
                pos[i, a] += f * (pos[i + 1, a] - pos[i, a])
                vel[i, a] += f * (vel[i + 1, a] - vel[i, a])


@jit
def stable_substeps(n_nodes: int, cp: np.ndarray, paid_out_m: float, vel: np.ndarray,
                    wind_ned: np.ndarray, dt_s: float, n_min: int, work: np.ndarray) -> int:
    """Substeps for ``dt_s`` within the explicit parts' limits, at least ``n_min``; needs the
    geometry and the last solved tensions in ``work``.

    The tensions are implicit, so only the transverse (wave) mode and the drag limit the substep:
    a node of mass m = rho l0 between segments of tension T and length l has the highest
    transverse mode omega = 2 sqrt(T / (m l)), and symplectic Euler needs h omega < 2; the drag's
    rate rho_air Cd_n d |v_rel| / rho must stay below 2 / h; and the winch moves a node along
    the cable by at most its speed times h, which :func:`winch_resample` keeps within a
    segment. Each limit is taken at :data:`COURANT` of its value.

    The tension is the one the transverse mode feels, the solver's of the last substep (kept in
    ``work`` between calls; 0 on a new cable). The segments' present stretch is no measure of it:
    at EA = 1e6 N a tenth of a millimetre of stretch left by the winch's resampling or the
    linearised solve reads as hundreds of newtons where the solver applies a few. A tension that
    rises within the step is covered by the margin of ``n_min`` (see docs/cable.md). A
    non-finite state gets ``n_min``.
    """
    l0 = paid_out_m / n_nodes
    rho = cp[CP.density_kg_per_m]
    worst = 0.0  # the largest T / l
    for j in range(n_nodes):
        length = work[j, CW.length_m]
        if length > TINY_M and work[j, CW.tension_N] > 0.0:
            worst = max(worst, work[j, CW.tension_N] / length)
    rate = 2.0 * math.sqrt(worst / (rho * l0))  # omega of the wave mode
    top = 0.0
    for i in range(n_nodes + 1):
        top = max(top, vel[i, 0] ** 2 + vel[i, 1] ** 2 + vel[i, 2] ** 2)
    wind = math.sqrt(wind_ned[0] ** 2 + wind_ned[1] ** 2 + wind_ned[2] ** 2)
    drag = (cp[CP.air_density_kg_per_m3] * cp[CP.Cd_normal] * cp[CP.diameter_m]
            * (wind + math.sqrt(top)) / rho)
    limit = 2.0 * COURANT / max(rate, drag, 1e-12)  # the largest stable substep
    if cp[CP.winch_speed_mps] > 0.0:  # the winch moves a node at most COURANT of a segment
        limit = min(limit, COURANT * l0 / cp[CP.winch_speed_mps])
    ratio = dt_s / limit
    if not ratio < MAX_SUBSTEPS:  # too many, or NaN (not worth more substeps)
        return MAX_SUBSTEPS if ratio >= MAX_SUBSTEPS else max(n_min, 1)
    return min(max(math.ceil(ratio), n_min, 1), MAX_SUBSTEPS)


@jit
def _substep(pos: np.ndarray, vel: np.ndarray, n_nodes: int, cp: np.ndarray, l0: float,
             wind_ned: np.ndarray, h: float, w_end: float, attach_acc: np.ndarray,
             work: np.ndarray) -> tuple[float, float, float]:
    """One substep of every free node; returns the force on the quad at the attachment (N).

    The geometry is in ``work`` on entry. A kinematic attachment (``w_end`` 0) keeps its
    velocity; a dynamic one (``w_end`` = 1 / its mass) is accelerated by ``attach_acc`` plus the
    cable's force over its mass.
    """
    node_forces(vel, n_nodes, cp, l0, wind_ned, work)
    w_in = 1.0 / (cp[CP.density_kg_per_m] * l0)
    for a in range(3):
        work[0, CW.vstar + a] = 0.0
        for i in range(1, n_nodes):
            work[i, CW.vstar + a] = vel[i, a] + h * w_in * work[i, CW.force_N + a]
        work[n_nodes, CW.vstar + a] = vel[n_nodes, a]
        if w_end > 0.0:
            work[n_nodes, CW.vstar + a] += h * (attach_acc[a] + w_end * work[n_nodes, CW.force_N + a])
    k = cp[CP.EA_N] / l0
    c = cp[CP.damping_ratio] * math.sqrt(cp[CP.EA_N] * cp[CP.density_kg_per_m])
    solve_tensions(n_nodes, h, k, c, l0, w_in, w_end, work)
    last = n_nodes - 1
    t_top = work[last, CW.tension_N]
    fx = work[n_nodes, CW.force_N] - t_top * work[last, CW.unit]
    fy = work[n_nodes, CW.force_N + 1] - t_top * work[last, CW.unit + 1]
    fz = work[n_nodes, CW.force_N + 2] - t_top * work[last, CW.unit + 2]
    mu = cp[CP.friction_coeff]
    for i in range(1, n_nodes):
        t_hi, t_lo = work[i, CW.tension_N], work[i - 1, CW.tension_N]
        for a in range(3):
            vel[i, a] = work[i, CW.vstar + a] + h * w_in * (
                t_hi * work[i, CW.unit + a] - t_lo * work[i - 1, CW.unit + a])
        if pos[i, 2] + h * vel[i, 2] > 0.0:
            ground_contact(vel, i, pos[i, 2], h, mu)
        for a in range(3):
            pos[i, a] += h * vel[i, a]
        pos[i, 2] = min(pos[i, 2], 0.0)
    if w_end > 0.0:
        vel[n_nodes, 0] = work[n_nodes, CW.vstar] - h * w_end * t_top * work[last, CW.unit]
        vel[n_nodes, 1] = work[n_nodes, CW.vstar + 1] - h * w_end * t_top * work[last, CW.unit + 1]
        vel[n_nodes, 2] = work[n_nodes, CW.vstar + 2] - h * w_end * t_top * work[last, CW.unit + 2]
    for a in range(3):
        pos[n_nodes, a] += h * vel[n_nodes, a]
    return fx, fy, fz


@jit
def cable_step(pos: np.ndarray, vel: np.ndarray, n_nodes: int, cp: np.ndarray,
               quad_pos: np.ndarray, quad_vel: np.ndarray, wind_ned: np.ndarray, dt_s: float,
               n_sub: int, paid_out_m: float, attach_mass_kg: float, attach_acc: np.ndarray,
               work: np.ndarray) -> tuple[float, float, float, float, float, int]:
    """Advance the cable by ``dt_s`` and return its mean force on the quad over the step.

    Parameters
    ----------
    pos, vel : numpy.ndarray, shape (>= n_nodes + 1, 3)
        Node positions (m) and velocities (m/s), NED, updated in place; node 0 is the anchor,
        node ``n_nodes`` the attachment.
    n_nodes : int
        Segments (>= 2).
    cp : numpy.ndarray, shape (CABLE_PARAMS.size,)
    quad_pos, quad_vel : numpy.ndarray, shape (3,)
        The attachment's position (m) and velocity (m/s) at the start of the step, NED.
    wind_ned : numpy.ndarray, shape (3,)
        The wind velocity (m/s), uniform along the cable.
    dt_s : float
        The step.
    n_sub : int
        The fewest substeps; :func:`stable_substeps` may take more.
    paid_out_m : float
        The paid-out (unstretched) length at the start of the step.
    attach_mass_kg : float
        0 for a kinematic attachment (it moves along ``quad_vel``); otherwise the mass the caller
        integrates the quad's translation with (:func:`attached_mass_kg`), and the attachment is
        integrated with it inside the substeps.
    attach_acc : numpy.ndarray, shape (3,)
        With a dynamic attachment, every other force on the quad (thrust, the weight m0 g, the
        quad's drag) over ``attach_mass_kg``, m/s^2, NED, held over the step; the weight of the
        half segment is the cable's.
    work : numpy.ndarray
        Scratch from :func:`cable_work`.

    Returns
    -------
    fx, fy, fz : float
        The mean force of the cable on the quad over the step (N, NED): the top segment's
        tension and the weight and drag of the half segment lumped at the attachment.
    tension_N : float
        Its magnitude.
    paid_out_m : float
        The paid-out length at the end of the step.
    substeps : int
        The substeps taken.
    """
    ax, ay = cp[CP.anchor_x_m], cp[CP.anchor_y_m]
    pos[0, 0], pos[0, 1], pos[0, 2] = ax, ay, 0.0
    for a in range(3):
        vel[0, a] = 0.0
        pos[n_nodes, a] = quad_pos[a]
        vel[n_nodes, a] = quad_vel[a]
    w_end = 1.0 / attach_mass_kg if attach_mass_kg > 0.0 else 0.0
    segment_geometry(pos, n_nodes, work)
    n = stable_substeps(n_nodes, cp, paid_out_m, vel, wind_ned, dt_s, n_sub, work)
    h = dt_s / n
    sx = sy = sz = 0.0
    length = paid_out_m
    for s in range(n):
        if s > 0:
            segment_geometry(pos, n_nodes, work)
        fx, fy, fz = _substep(pos, vel, n_nodes, cp, length / n_nodes, wind_ned, h, w_end,
                              attach_acc, work)
        sx += fx
        sy += fy
        sz += fz
        dx, dy = pos[n_nodes, 0] - ax, pos[n_nodes, 1] - ay
        distance = math.sqrt(dx * dx + dy * dy + pos[n_nodes, 2] ** 2)
        paid = winch_length_m(length, distance, cp, h)
        winch_resample(pos, vel, n_nodes, length / n_nodes, paid / n_nodes)
        length = paid
    sx, sy, sz = sx / n, sy / n, sz / n
    return sx, sy, sz, math.sqrt(sx * sx + sy * sy + sz * sz), length, n


@jit
def attached_mass_kg(m0_kg: float, n_nodes: int, cp: np.ndarray, paid_out_m: float) -> float:
    """The quad's translational mass with the cable: m0 and the half segment lumped at the
    attachment, rho L / (2 n), whose weight and drag are in :func:`cable_step`'s force."""
    return m0_kg + 0.5 * cp[CP.density_kg_per_m] * paid_out_m / n_nodes


@jit
def cable_init(pos: np.ndarray, vel: np.ndarray, n_nodes: int, cp: np.ndarray,
               quad_pos: np.ndarray) -> float:
    """Lay the cable on the straight line from the anchor to the quad, at rest; returns the
    winch's paid-out length for that distance (slack where it exceeds the distance)."""
    ax, ay = cp[CP.anchor_x_m], cp[CP.anchor_y_m]
    for i in range(n_nodes + 1):
        f = i / n_nodes
        pos[i, 0] = ax + f * (quad_pos[0] - ax)
        pos[i, 1] = ay + f * (quad_pos[1] - ay)
        pos[i, 2] = min(f * quad_pos[2], 0.0)
        vel[i, 0] = vel[i, 1] = vel[i, 2] = 0.0
    dx, dy = quad_pos[0] - ax, quad_pos[1] - ay
    distance = math.sqrt(dx * dx + dy * dy + quad_pos[2] ** 2)
    return max(cp[CP.min_length_m], (1.0 + cp[CP.winch_slack]) * distance)


@jit
def cable_energy(pos: np.ndarray, vel: np.ndarray, n_nodes: int, cp: np.ndarray,
                 paid_out_m: float) -> tuple[float, float, float]:
    """Kinetic, gravitational (zero on the ground) and elastic energy of the free nodes and the
    segments, J; the attachment's kinetic energy is the quad's, not counted here."""
    l0 = paid_out_m / n_nodes
    m_in = cp[CP.density_kg_per_m] * l0
    k = cp[CP.EA_N] / l0
    kinetic = potential = elastic = 0.0
    for i in range(1, n_nodes):
        kinetic += 0.5 * m_in * (vel[i, 0] ** 2 + vel[i, 1] ** 2 + vel[i, 2] ** 2)
        potential -= m_in * cp[CP.g_mps2] * pos[i, 2]
    potential -= 0.5 * m_in * cp[CP.g_mps2] * pos[n_nodes, 2]
    for j in range(n_nodes):
        dx = pos[j + 1, 0] - pos[j, 0]
        dy = pos[j + 1, 1] - pos[j, 1]
        dz = pos[j + 1, 2] - pos[j, 2]
        stretch = math.sqrt(dx * dx + dy * dy + dz * dz) - l0
        if stretch > 0.0:
            elastic += 0.5 * k * stretch * stretch
    return kinetic, potential, elastic


@jit
def attachment_moment_body(fx: float, fy: float, fz: float, phi: float, theta: float,
                           psi: float, rx: float, ry: float, rz: float
                           ) -> tuple[float, float, float]:
    """The moment (N m, body FRD) of a force (N, world NED) applied at ``r_att`` (m, body FRD)
    from the centre of gravity: r_att x (R_world_body^T F), Z-Y-X Euler angles (rad)."""
    cf, sf = math.cos(phi), math.sin(phi)
    ct, st = math.cos(theta), math.sin(theta)
    cs, ss = math.cos(psi), math.sin(psi)
    # F_body = R^T F with R = R_world_body (sim_core.rotations), row by row of R^T.
    bx = ct * cs * fx + ct * ss * fy - st * fz
    by = (sf * st * cs - cf * ss) * fx + (sf * st * ss + cf * cs) * fy + sf * ct * fz
    bz = (cf * st * cs + sf * ss) * fx + (cf * st * ss - sf * cs) * fy + cf * ct * fz
    return ry * bz - rz * by, rz * bx - rx * bz, rx * by - ry * bx


__all__ = ["CABLE_DEFAULTS", "CABLE_PARAMS", "CABLE_WORK", "COURANT", "CP", "CW",
           "MAX_SUBSTEPS", "attached_mass_kg", "attachment_moment_body", "cable_energy", "cable_init",
           "cable_params_row", "cable_step", "cable_work", "ground_contact", "node_forces",
           "segment_drag", "segment_geometry", "solve_tensions", "stable_substeps",
           "winch_length_m", "winch_resample"]
