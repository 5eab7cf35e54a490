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


# -- the follow camera over the lessons' flights -------------------------------------------------

FOV_RAD = math.radians(75.0)  # viser's default vertical field of view
ASPECTS = (1.0, 1.5)  # the page's 3D box: clamp(420px, 28vw, 620px) wide, 420 px high


def _lesson_flights() -> list[tuple[str, str, int, float]]:
    from sim_core import lessons

    return [(lesson.name, lesson.preset, lesson.seed, lesson.duration_s)
            for lesson in lessons.LESSONS.values()]


def _project(points: np.ndarray, cameras: np.ndarray, targets: np.ndarray) -> tuple[
        np.ndarray, np.ndarray, np.ndarray]:
    """(right, up, depth) of each point seen from its camera looking at its target, +z up: image
    coordinates at unit depth (the oracle, independent of the module's algebra); rows are
    frames."""
    forward = targets - cameras
    forward /= np.linalg.norm(forward, axis=1, keepdims=True)
    right = np.cross(forward, (0.0, 0.0, 1.0))
    right /= np.linalg.norm(right, axis=1, keepdims=True)
    up = np.cross(right, forward)
    rel = points - cameras
    depth = np.einsum("ij,ij->i", rel, forward)
    return (np.einsum("ij,ij->i", rel, right) / depth, np.einsum("ij,ij->i", rel, up) / depth,
            depth)


@pytest.mark.parametrize(("name", "preset", "seed", "duration_s"), _lesson_flights())
def test_the_quad_keeps_five_percent_of_the_view_with_its_tether_and_anchor(
        name: str, preset: str, seed: int, duration_s: float) -> None:
    from app.view3d import INITIAL_CAMERA_M, INITIAL_LOOK_AT_M, QUAD_RADIUS_M
    from app.view_camera import FOLLOW_PERIOD_S, MIN_QUAD_SHARE, drawn_scale
    from sim_core import scenarios
    from sim_core.simulation import Simulation

    config = scenarios.get(preset)
    sim = Simulation(config, seed=seed)
    rows = sim.run(round(duration_s / config.sample_time_s))
    ix = [sim.field_names.index(f) for f in ("x_m", "y_m", "z_m")]
    quad = rows[:, ix]
    n = len(quad)
    anchor = np.array((config.tether.anchor_x_m, config.tether.anchor_y_m, 0.0))
    every = max(1, round(FOLLOW_PERIOD_S / config.sample_time_s))  # the follow pace at speed 1
    tan_v = math.tan(FOV_RAD / 2)
    report = []
    for aspect in ASPECTS:
        chase = ChaseCamera(chase_direction(np.subtract(INITIAL_CAMERA_M, INITIAL_LOOK_AT_M)))
        camera, look_at = np.array(INITIAL_CAMERA_M), np.array(INITIAL_LOOK_AT_M)
        cams, looks, scales = [], [], []
        for q in quad[::every]:  # the camera moves at each update and holds until the next
            camera = chase.aim(q, anchor, camera, look_at, FOV_RAD, aspect,
                               low_pass_gain(every * config.sample_time_s))
            look_at = q.copy()
            cams.append(camera)
            looks.append(look_at)
            scales.append(drawn_scale(chase.distance_m, FOV_RAD, QUAD_RADIUS_M))
        held = np.arange(n) // every
        cams_f, looks_f = np.array(cams)[held], np.array(looks)[held]
        radius = np.array(scales)[held] * QUAD_RADIUS_M
        # the quad's bounding sphere (drawn `scale` times larger) against the view's height:
        # its top and bottom on the image's vertical
        forward = looks_f - cams_f
        forward /= np.linalg.norm(forward, axis=1, keepdims=True)
        up = np.cross(np.cross(forward, (0.0, 0.0, 1.0)), forward)
        up /= np.linalg.norm(up, axis=1, keepdims=True)
        top = _project(quad + radius[:, None] * up, cams_f, looks_f)[1]
        bottom = _project(quad - radius[:, None] * up, cams_f, looks_f)[1]
        share = (top - bottom) / (2 * tan_v)
        worst = int(np.argmin(share))
        assert share[worst] >= MIN_QUAD_SHARE, (name, aspect, worst, share[worst])
        # the quad and the anchor in front of the camera and inside the frustum: the whole
        # straight tether between them is then in view too (the frustum is convex)
        for what, points in (("quad", quad), ("anchor", np.broadcast_to(anchor, quad.shape))):
            x_img, y_img, depth = _project(points, cams_f, looks_f)
            inside = (depth > 0) & (np.abs(y_img) <= tan_v) & (np.abs(x_img) <= aspect * tan_v)
            assert inside.all(), (name, aspect, what, int(np.argmin(inside)))
        report.append(f"aspect {aspect:g}: {share.min():.3f} (drawn up to x{max(scales):.2f})")
    print(f"{name}: smallest quad share of the view's height, " + "; ".join(report))
