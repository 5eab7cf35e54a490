"""The rotations: the z-up attitude quaternion is the NED rotation seen through the axis flip
F = diag(1, -1, -1)."""

from __future__ import annotations

import numpy as np
import pytest

from sim_core.rotations import R_from_quat_wxyz, R_world_body, quat_wxyz_zup


@pytest.mark.parametrize("angles", [(0.3, -0.2, 1.1), (-1.0, 0.7, -2.5), (0.05, 0.4, 3.0)])
def test_zup_quaternion_is_the_ned_rotation_seen_through_the_axis_flip(angles: tuple) -> None:
    F = np.diag([1.0, -1.0, -1.0])
    q = quat_wxyz_zup(*angles)
    assert np.linalg.norm(q) == pytest.approx(1.0, rel=1e-12)
    np.testing.assert_allclose(R_from_quat_wxyz(q), F @ R_world_body(*angles) @ F, atol=1e-12)
