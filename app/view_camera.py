"""The 3D view's chase camera: where a viser client's camera goes to keep the quad in view.

The world frame is the simulation's (x north, y west, z up; the NED state is converted before it
reaches the scene), so "up" is +z. A following camera looks at the quad from a fixed direction
(the client's own at the moment following starts, raised to at least :data:`MIN_ELEVATION_RAD`
so that the tether below the quad is seen from above), at the smallest distance that keeps the
tether's anchor inside :data:`FRAME_SHARE` of the view frustum (the quad is at its centre, and
the frustum is convex, so the whole straight tether is then in view too).

The quad itself stays readable: its drawn size is at least :data:`MIN_QUAD_SHARE` of the view's
height. Close in, the airframe drawn :data:`app.view3d.VISUAL_SCALE` times its size is large
enough; when the tether needs the camera far away (the linearised plants drift tens to hundreds of
metres from the anchor), :func:`drawn_scale` enlarges it further, in steps, so that its bounding
sphere keeps :data:`QUAD_SHARE_TARGET` of the height (:func:`sphere_view_share`).

Who moved a camera? Viser reports every camera pose the browser takes, ours included, some time
after we sent it. :class:`ChaseCamera` remembers the positions it commanded: once the browser has
reported one of them (it has caught up with our commands), a reported position that matches none
of them is the user's own (orbit, zoom and pan all move the camera), and following then stops, so
a drag never fights the follow. Before that, the browser's reports are its start-up churn (a real
browser reports a default pose, then another, then the initial camera) and are not the user's.
"""

from __future__ import annotations

import math
from collections import deque

import numpy as np

FOLLOW_PERIOD_S = 1.0 / 12.0
"""Wall-clock seconds between two camera updates of one client (at most 12 a second)."""
FOLLOW_TAU_S = 1.0
"""Time constant (wall-clock seconds) with which the camera closes in when the tether needs less
room: the view zooms in smoothly instead of pumping with each swing (it backs off at once, so the
anchor never leaves the view)."""
MIN_DISTANCE_M = 6.0
"""Closest approach: the airframe (drawn three times its size) fills a good part of the view."""
MAX_DISTANCE_M = 3000.0
"""Farthest: beyond the longest lesson's drift from the anchor (about 460 m in 600 s)."""
MIN_QUAD_SHARE = 0.05
"""The quad's bounding sphere is drawn at least this share of the view's height."""
QUAD_SHARE_TARGET = 0.10
"""What :func:`drawn_scale` aims for: above :data:`MIN_QUAD_SHARE` by a margin that covers the
scale's steps and the distance moving between two camera updates, and large enough that the
airframe's own outline (a flat cross seen from 25 degrees up: about half its bounding sphere's
height) still reads as a quad-rotor."""
SCALE_STEP = 2.0 ** 0.25
"""The drawn scale changes in factors of this (a message per part only when it does)."""
MIN_ELEVATION_RAD = math.radians(25.0)
"""The camera looks down on the quad at least this steeply (the anchor is below it)."""
MAX_ELEVATION_RAD = math.radians(75.0)
"""Not straight down: the image's up direction (world +z projected) stays defined."""
FRAME_SHARE = 0.8
"""The anchor is kept within this share of the half-frustum, away from the view's edges."""
ECHO_TOLERANCE_M = 0.02
"""A reported camera position this close to a commanded one is our own command coming back."""
ECHO_KEEP = 64
"""Commanded positions remembered (about five seconds at 12 a second): a browser busy rendering
on the CPU can report its camera seconds late."""
VISER_CLIENT_START_M = (3.0, 3.0, 3.0)
"""The viser client's own camera position before the server's initial camera reaches it. A
browser may report it at start-up, even after it has echoed one of our poses (about one page
load in three under SwiftShader): that is the client setting up, not the user's move."""
UP_WORLD = np.array((0.0, 0.0, 1.0))
DEFAULT_DIRECTION = np.array((1.0, -1.0, 0.0)) / math.sqrt(2.0)
"""Azimuth used when the client's camera looks straight down (from the south-east, as the
initial camera)."""


def chase_direction(offset_world_m: np.ndarray) -> np.ndarray:
    """Unit vector from the look-at point to the camera: the client's ``offset``, its elevation
    clamped to [:data:`MIN_ELEVATION_RAD`, :data:`MAX_ELEVATION_RAD`]."""
    offset = np.asarray(offset_world_m, dtype=float)
    horizontal = offset[:2]
    norm_h = float(np.hypot(*horizontal))
    if not (np.all(np.isfinite(offset)) and norm_h > 1e-9):
        azimuth = DEFAULT_DIRECTION[:2]
        elevation = MIN_ELEVATION_RAD
    else:
        azimuth = horizontal / norm_h
        elevation = math.atan2(float(offset[2]), norm_h)
    elevation = min(max(elevation, MIN_ELEVATION_RAD), MAX_ELEVATION_RAD)
    return np.array((azimuth[0] * math.cos(elevation), azimuth[1] * math.cos(elevation),
                     math.sin(elevation)))


def chase_distance(target_world_m: np.ndarray, anchor_world_m: np.ndarray,
                   direction: np.ndarray, fov_rad: float, aspect: float,
                   share: float = FRAME_SHARE) -> float:
    """Distance from the target along ``direction`` at which the anchor is just inside the view.

    The camera at ``C = T + d u`` looks at ``T`` with +z as its up direction. For ``w = A - T``,
    the anchor is ``d - w.u`` ahead of the camera and ``w.e_up``, ``w.e_right`` off the view's
    axis (``e_up``: world up projected on the image plane), so it is inside ``share`` of the
    frustum when ``d >= w.u + max(|w.e_up| / tan_v, |w.e_right| / tan_h)``, with
    ``tan_v = share tan(fov/2)`` and ``tan_h = aspect tan_v``. Clamped to
    [:data:`MIN_DISTANCE_M`, :data:`MAX_DISTANCE_M`].

    Parameters
    ----------
    target_world_m, anchor_world_m : array
        The followed point and the tether's anchor, world frame.
    direction : array
        Unit vector from the target to the camera (:func:`chase_direction`).
    fov_rad, aspect : float
        The client's vertical field of view and its width / height.
    share : float
        Share of the half-frustum the anchor may use.
    """
    u = np.asarray(direction, dtype=float)
    w = np.asarray(anchor_world_m, dtype=float) - np.asarray(target_world_m, dtype=float)
    up = UP_WORLD - float(UP_WORLD @ u) * u
    e_up = up / float(np.linalg.norm(up))  # u is never vertical (MAX_ELEVATION_RAD)
    e_right = np.cross(u, e_up)
    tan_v = share * math.tan(0.5 * fov_rad)
    tan_h = tan_v * aspect
    if not (tan_v > 0.0 and tan_h > 0.0 and math.isfinite(tan_v * tan_h)):
        return MIN_DISTANCE_M
    need = float(w @ u) + max(abs(float(w @ e_up)) / tan_v, abs(float(w @ e_right)) / tan_h)
    return min(max(need, MIN_DISTANCE_M), MAX_DISTANCE_M)


def sphere_view_share(radius_m: float, distance_m: float, fov_rad: float) -> float:
    """Share of a perspective view's height taken by a sphere at the centre of the view.

    The sphere's silhouette is a cone of half-angle ``asin(r / D)``; on the image plane at unit
    depth it spans ``2 tan(asin(r / D))`` against the view's ``2 tan(fov / 2)``.
    """
    if not (distance_m > radius_m > 0.0 and 0.0 < fov_rad < math.pi):
        return 1.0 if distance_m <= radius_m else 0.0
    return math.tan(math.asin(radius_m / distance_m)) / math.tan(0.5 * fov_rad)


def drawn_scale(distance_m: float, fov_rad: float, radius_m: float,
                share: float = QUAD_SHARE_TARGET) -> float:
    """The factor (1 or more, a power of :data:`SCALE_STEP`) by which to enlarge an airframe of
    bounding radius ``radius_m`` so that it keeps ``share`` of the view's height at
    ``distance_m`` (:func:`sphere_view_share`)."""
    if not (math.isfinite(distance_m) and distance_m > 0.0 and 0.0 < fov_rad < math.pi):
        return 1.0
    # r / D = sin(atan(share tan(fov / 2))): the radius that gives ``share`` at this distance.
    need = distance_m * math.sin(math.atan(share * math.tan(0.5 * fov_rad))) / radius_m
    if need <= 1.0:
        return 1.0
    return SCALE_STEP ** math.ceil(math.log(need) / math.log(SCALE_STEP) - 1e-9)


def _near(a: np.ndarray | tuple[float, ...], b: np.ndarray | tuple[float, ...]) -> bool:
    """Two camera positions within :data:`ECHO_TOLERANCE_M` of each other on every axis."""
    return float(np.max(np.abs(np.asarray(a, dtype=float) - np.asarray(b, dtype=float)))) \
        <= ECHO_TOLERANCE_M


def low_pass_gain(dt_s: float, tau_s: float = FOLLOW_TAU_S) -> float:
    """Share of the remaining gap a first-order low-pass closes in ``dt_s``: 1 - exp(-dt/tau)."""
    if not (dt_s > 0.0):
        return 0.0
    return 1.0 - math.exp(-dt_s / tau_s)


class ChaseCamera:
    """One client's follow state: its chase direction, smoothed distance, commanded positions."""

    def __init__(self, direction: np.ndarray | None = None) -> None:
        #: Unit vector from the quad to the camera; None: taken from the client's camera.
        self.direction = direction
        self.distance_m = math.nan
        self.sent: deque[np.ndarray] = deque(maxlen=ECHO_KEEP)
        #: True once the client reported a position we commanded.
        self.caught_up = False

    def restart(self) -> None:
        """Forget the direction, distance and commands (following switched on, or stopped): the
        next :meth:`aim` starts from the client's camera as it is then."""
        self.direction = None
        self.distance_m = math.nan
        self.sent.clear()
        self.caught_up = False

    def aim(self, target_world_m: np.ndarray, anchor_world_m: np.ndarray,
            position_world_m: np.ndarray, look_at_world_m: np.ndarray, fov_rad: float,
            aspect: float, gain: float) -> np.ndarray:
        """The camera position for this update (the client's camera now at ``position`` looking at
        ``look_at``): the distance backs off to :func:`chase_distance` at once, and closes in on it
        by ``gain`` of the way."""
        if self.direction is None:
            self.direction = chase_direction(np.asarray(position_world_m, dtype=float)
                                             - np.asarray(look_at_world_m, dtype=float))
        want = chase_distance(target_world_m, anchor_world_m, self.direction, fov_rad, aspect)
        if not (math.isfinite(self.distance_m) and want < self.distance_m):
            self.distance_m = want
        else:
            self.distance_m += gain * (want - self.distance_m)
        return np.asarray(target_world_m, dtype=float) + self.direction * self.distance_m

    def commanded(self, position_world_m: np.ndarray) -> None:
        """Remember a position sent to the client."""
        self.sent.append(np.array(position_world_m, dtype=float))

    def is_echo(self, position_world_m: np.ndarray) -> bool:
        """True if a reported position is one we commanded."""
        return any(_near(position_world_m, s) for s in self.sent)

    def user_moved(self, position_world_m: np.ndarray) -> bool:
        """Whether a reported position is the user's own move: not one we commanded, nor the
        client's start-up pose (:data:`VISER_CLIENT_START_M`), reported after the client had
        caught up with our commands."""
        if self.is_echo(position_world_m):
            self.caught_up = True
            return False
        return self.caught_up and not _near(position_world_m, VISER_CLIENT_START_M)
