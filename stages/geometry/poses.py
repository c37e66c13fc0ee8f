"""Poses as ``cam_from_world`` (X_cam = R X_world + t), the COLMAP / hloc / pycolmap convention.

Text files write the rotation as ``qw qx qy qz`` (COLMAP order); pycolmap's ``Rotation3d.quat`` is xyzw.
These helpers are the only place that converts between the two.
"""
from __future__ import annotations

import numpy as np


def quat_wxyz_to_xyzw(q) -> np.ndarray:
    q = np.asarray(q, np.float64)
    return q[..., [1, 2, 3, 0]]


def quat_xyzw_to_wxyz(q) -> np.ndarray:
    q = np.asarray(q, np.float64)
    return q[..., [3, 0, 1, 2]]


def rotmat_from_wxyz(q) -> np.ndarray:
    """Unit (or not: it is normalized) wxyz quaternion(s) (..., 4) -> rotation matrices (..., 3, 3)."""
    q = np.asarray(q, np.float64)
    q = q / np.linalg.norm(q, axis=-1, keepdims=True)
    w, x, y, z = np.moveaxis(q, -1, 0)
    return np.stack([
        np.stack([1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)], -1),
        np.stack([2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)], -1),
        np.stack([2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)], -1),
    ], -2)


def canonical_wxyz(q) -> np.ndarray:
    """The one sign of a quaternion that text files write: w > 0, or, for a half turn (w = 0), the first
    non-zero component positive (below 1e-12 counts as zero); so that every path to the same rotation prints
    the same numbers."""
    q = np.asarray(q, np.float64)
    big = np.flatnonzero(np.abs(q) > 1e-12)  # w = 1e-72 from one path and 0 from another are both "zero"
    q = -q if len(big) and q[big[0]] < 0 else q.copy()
    if abs(q[0]) <= 1e-12:
        q[0] = 0.0  # a half turn prints w = 0 from every path (a change of at most 2e-12 rad), and w >= 0 holds
    return q + 0.0  # no negative zeros in the text either


def wxyz_from_rotmat(R) -> np.ndarray:
    """Rotation matrix (3, 3) -> unit wxyz quaternion in :func:`canonical_wxyz` form (w >= 0)."""
    import pycolmap

    return canonical_wxyz(quat_xyzw_to_wxyz(pycolmap.Rotation3d(np.asarray(R, np.float64)).quat))


def rigid_from_wxyz_t(q_wxyz, t):
    """``qw qx qy qz``, ``tx ty tz`` -> pycolmap.Rigid3d (cam_from_world)."""
    import pycolmap

    q = np.asarray(q_wxyz, np.float64)
    n = np.linalg.norm(q)
    if not np.isfinite(n) or n < 1e-12:
        raise ValueError(f"quaternion {list(q)} is not a rotation")
    return pycolmap.Rigid3d(pycolmap.Rotation3d(quat_wxyz_to_xyzw(q / n)), np.asarray(t, np.float64))


def wxyz_t_from_rigid(rigid) -> tuple[np.ndarray, np.ndarray]:
    return canonical_wxyz(quat_xyzw_to_wxyz(rigid.rotation.quat)), np.asarray(rigid.translation, np.float64)


def rigid_from_matrix(M) -> "pycolmap.Rigid3d":
    """A (3, 4) or (4, 4) [R | t] matrix -> pycolmap.Rigid3d."""
    import pycolmap

    M = np.asarray(M, np.float64)
    return pycolmap.Rigid3d(pycolmap.Rotation3d(M[:3, :3]), M[:3, 3])


def camera_center(rigid) -> np.ndarray:
    """World position of the camera centre, -R^T t."""
    M = np.asarray(rigid.matrix(), np.float64)
    return -M[:3, :3].T @ M[:3, 3]
