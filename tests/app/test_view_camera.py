"""The chase camera's geometry against closed forms: direction, framing distance, echoes."""

from __future__ import annotations

import math

import numpy as np
import pytest

from app.view_camera import (
    ECHO_TOLERANCE_M,
    MAX_DISTANCE_M,
    MAX_ELEVATION_RAD,
    MIN_DISTANCE_M,
    MIN_ELEVATION_RAD,
    VISER_CLIENT_START_M,
    ChaseCamera,
    chase_direction,
    chase_distance,
    low_pass_gain,
)


def elevation(u: np.ndarray) -> float:
    return math.atan2(u[2], math.hypot(u[0], u[1]))


def angles_off_axis(point: np.ndarray, camera: np.ndarray, target: np.ndarray) -> tuple[float,
                                                                                         float]:
    """(vertical, horizontal) tangents of ``point`` off the view axis, +z up (the oracle)."""
    forward = (target - camera) / np.linalg.norm(target - camera)
    right = np.cross(forward, (0.0, 0.0, 1.0))
    right /= np.linalg.norm(right)
    up = np.cross(right, forward)
    rel = point - camera
    depth = rel @ forward
    return abs(rel @ up) / depth, abs(rel @ right) / depth


def test_direction_keeps_azimuth_and_clamps_elevation() -> None:
    u = chase_direction(np.array((3.0, -4.0, 1.0)))  # 11 degrees up: raised
    assert math.isclose(np.linalg.norm(u), 1.0)
    assert math.isclose(elevation(u), MIN_ELEVATION_RAD)
    assert math.isclose(math.atan2(u[1], u[0]), math.atan2(-4.0, 3.0))
    steep = chase_direction(np.array((0.1, 0.0, 10.0)))
    assert math.isclose(elevation(steep), MAX_ELEVATION_RAD) and steep[0] > 0
    middle = chase_direction(np.array((1.0, 1.0, math.sqrt(2.0))))  # 45 degrees: kept
    assert np.allclose(middle, (0.5, 0.5, math.sqrt(0.5)))
    down = chase_direction(np.array((0.0, 0.0, 5.0)))  # straight down: a default azimuth
    assert math.isclose(elevation(down), MIN_ELEVATION_RAD) and np.isfinite(down).all()
    assert np.isfinite(chase_direction(np.array((math.nan, 0.0, 1.0)))).all()


@pytest.mark.parametrize("quad", [(0.0, 0.0, 10.0), (-8.0, 3.0, 6.0), (-10.0, 10.0, 25.0)])
@pytest.mark.parametrize("aspect", [4 / 3, 0.6])
def test_distance_puts_the_anchor_on_the_frame_share(quad: tuple[float, float, float],
                                                     aspect: float) -> None:
    target, anchor = np.array(quad), np.zeros(3)
    u = chase_direction(np.array((1.0, -1.0, 0.8)))
    fov = 1.0
    d = chase_distance(target, anchor, u, fov, aspect, share=0.8)
    assert MIN_DISTANCE_M < d < MAX_DISTANCE_M
    tan_v, tan_h = angles_off_axis(anchor, target + d * u, target)
    limit_v = 0.8 * math.tan(fov / 2)
    # The binding side is exactly on the share, the other inside it.
    assert max(tan_v / limit_v, tan_h / (limit_v * aspect)) == pytest.approx(1.0, rel=1e-9)
    closer = target + 0.95 * d * u
    tan_v, tan_h = angles_off_axis(anchor, closer, target)
    assert max(tan_v / limit_v, tan_h / (limit_v * aspect)) > 1.0  # any closer: out


def test_distance_is_clamped() -> None:
    u = chase_direction(np.array((1.0, 0.0, 1.0)))
    near = chase_distance(np.array((0.0, 0.0, 0.5)), np.zeros(3), u, 1.0, 1.5)
    assert near == MIN_DISTANCE_M  # a quad on its anchor: no closer than the minimum
    far = chase_distance(np.array((0.0, 0.0, 5000.0)), np.zeros(3), u, 1.0, 1.5)
    assert far == MAX_DISTANCE_M
    assert chase_distance(np.array((0.0, 0.0, 10.0)), np.zeros(3), u, 0.0, 1.5) == MIN_DISTANCE_M


def test_low_pass_gain() -> None:
    assert low_pass_gain(0.0) == 0.0 and low_pass_gain(-1.0) == 0.0
    assert math.isclose(low_pass_gain(0.5, 0.5), 1.0 - math.exp(-1.0))
    assert low_pass_gain(math.inf) == 1.0


def test_chase_backs_off_at_once_and_closes_in_smoothly() -> None:
    chase = ChaseCamera()
    anchor = np.zeros(3)
    start = np.array((10.0, -10.0, 8.0))
    high, low = np.array((0.0, 0.0, 30.0)), np.array((0.0, 0.0, 8.0))
    p = chase.aim(high, anchor, start, np.zeros(3), 1.0, 4 / 3, gain=0.1)
    u = chase.direction
    d_high = chase_distance(high, anchor, u, 1.0, 4 / 3)
    assert np.allclose(p, high + u * d_high)
    chase.commanded(p)
    assert chase.is_echo(p + ECHO_TOLERANCE_M / 2) and not chase.is_echo(p + 3 * ECHO_TOLERANCE_M)
    # A browser's start-up poses come before it applied our command: not the user's.
    assert not chase.user_moved(np.array((3.0, 3.0, 3.0))) and not chase.caught_up
    assert not chase.user_moved(p)  # our command came back: it has caught up
    assert chase.caught_up
    # The client's own start-up pose, reported late, is still not a drag (seen 1 load in 3).
    assert not chase.user_moved(np.array(VISER_CLIENT_START_M) + ECHO_TOLERANCE_M / 2)
    assert chase.user_moved(np.array(VISER_CLIENT_START_M) + 3 * ECHO_TOLERANCE_M)
    assert chase.user_moved(p + np.array((1.0, 0.0, 0.0)))  # now an unknown pose is a drag
    # Lower quad: less room needed; the distance moves a tenth of the way.
    d_low = chase_distance(low, anchor, u, 1.0, 4 / 3)
    p = chase.aim(low, anchor, p, high, 1.0, 4 / 3, gain=0.1)
    assert math.isclose(chase.distance_m, d_high + 0.1 * (d_low - d_high))
    # Higher again: straight to the distance needed.
    chase.aim(high, anchor, p, low, 1.0, 4 / 3, gain=0.1)
    assert math.isclose(chase.distance_m, d_high)
    assert np.allclose(chase.direction, u)  # the direction is kept while following
    chase.restart()
    assert chase.direction is None and not chase.sent and math.isnan(chase.distance_m)
    assert not chase.caught_up
    given = ChaseCamera(direction=u)  # a fixed start direction, whatever the client reports
    given.aim(high, anchor, np.array((0.0, -5.0, 0.0)), np.zeros(3), 1.0, 4 / 3, gain=0.1)
    assert np.array_equal(given.direction, u)
