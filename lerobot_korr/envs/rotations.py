"""Rotation conversions, including the continuous 6D representation of Zhou et al. (CVPR 2019).

Our 6D vector is the rotation matrix's first two columns, stacked: [r11, r21, r31, r12, r22, r32].
"""

from __future__ import annotations

import numpy as np


def rot6d_from_matrix(rot: np.ndarray) -> np.ndarray:
    return np.concatenate([rot[:, 0], rot[:, 1]])


def matrix_from_rot6d(rot6d: np.ndarray) -> np.ndarray:
    """Gram-Schmidt on the two columns; a degenerate input (parallel or zero columns) raises ValueError."""
    a, b = np.asarray(rot6d[:3], dtype=float), np.asarray(rot6d[3:6], dtype=float)
    na = np.linalg.norm(a)
    if na < 1e-8:
        raise ValueError(f"6D rotation has a zero first column: {rot6d}")
    x = a / na
    b = b - x * (x @ b)
    nb = np.linalg.norm(b)
    if nb < 1e-8:
        raise ValueError(f"6D rotation has parallel columns: {rot6d}")
    y = b / nb
    return np.stack([x, y, np.cross(x, y)], axis=1)


def yaw_matrix(yaw: float) -> np.ndarray:
    c, s = np.cos(yaw), np.sin(yaw)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


def yaw_quat(yaw: float) -> np.ndarray:
    return np.array([np.cos(yaw / 2), 0.0, 0.0, np.sin(yaw / 2)])


def quat_yaw(quat: np.ndarray) -> float:
    """Heading of a body's x axis about world z, for a quaternion (w, x, y, z)."""
    w, x, y, z = quat
    return float(np.arctan2(2 * (w * z + x * y), 1 - 2 * (y * y + z * z)))


# The gripper pointing straight down, fingers closing along world y: the arm's home orientation.
GRIPPER_DOWN = np.diag([1.0, -1.0, -1.0])
