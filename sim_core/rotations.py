"""Euler angles (roll phi, pitch theta, yaw psi; Z-Y-X order), rotation matrices and quaternions.

The vehicle dynamics use the paper's aerospace frames: world NED (x north, y east, z down) and body
FRD. Telemetry and the 3D view use a z-up world frame (x north, y west, z up), reached by flipping y
and z (:func:`quat_wxyz_zup` does that for attitudes). Quaternions are always (w, x, y, z).
"""

from __future__ import annotations

import math

import numpy as np


def R_world_body(phi: float, theta: float, psi: float) -> np.ndarray:
    """Rotation matrix taking body-frame vectors to the world frame, shape (3, 3).

    Parameters
    ----------
    phi, theta, psi : float
        Roll, pitch and yaw in radians (Z-Y-X Euler sequence).
    """
    cf, sf = math.cos(phi), math.sin(phi)
    ct, st = math.cos(theta), math.sin(theta)
    cp, sp = math.cos(psi), math.sin(psi)
    return np.array(
        [
            [ct * cp, sf * st * cp - cf * sp, cf * st * cp + sf * sp],
            [ct * sp, sf * st * sp + cf * cp, cf * st * sp - sf * cp],
            [-st, sf * ct, cf * ct],
        ]
    )


def euler_rate_matrix(phi: float, theta: float) -> np.ndarray:
    """Matrix W of eq. 2 with (phi_dot, theta_dot, psi_dot) = W (p, q, r), shape (3, 3)."""
    cf, sf = math.cos(phi), math.sin(phi)
    ct, tt = math.cos(theta), math.tan(theta)
    return np.array([[1.0, tt * sf, tt * cf], [0.0, cf, -sf], [0.0, sf / ct, cf / ct]])


def quat_wxyz_from_euler(phi: float, theta: float, psi: float) -> np.ndarray:
    """Unit quaternion (w, x, y, z) of the same rotation as :func:`R_world_body`."""
    cf, sf = math.cos(phi / 2), math.sin(phi / 2)
    ct, st = math.cos(theta / 2), math.sin(theta / 2)
    cp, sp = math.cos(psi / 2), math.sin(psi / 2)
    return np.array(
        [
            cf * ct * cp + sf * st * sp,
            sf * ct * cp - cf * st * sp,
            cf * st * cp + sf * ct * sp,
            cf * ct * sp - sf * st * cp,
        ]
    )


def R_from_quat_wxyz(q: np.ndarray) -> np.ndarray:
    """Rotation matrix of a unit quaternion (w, x, y, z), shape (3, 3)."""
    w, x, y, z = (float(v) for v in q)
    return np.array(
        [
            [1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)],
            [2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)],
            [2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)],
        ]
    )


def quat_wxyz_zup(phi: float, theta: float, psi: float) -> np.ndarray:
    """Attitude (w, x, y, z) of the body in the z-up world frame with a z-up body frame (FLU).

    R_zup = F R_ned F with F = diag(1, -1, -1); for quaternions that flips the signs of y and z.
    """
    q = quat_wxyz_from_euler(phi, theta, psi)
    return np.array([q[0], q[1], -q[2], -q[3]])
