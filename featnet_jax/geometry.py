"""Rigid-transform helpers (NumPy): quaternions, 4x4 transforms, registration errors.

Conventions: quaternions are (w, x, y, z); a transform ``T (4, 4)`` maps points ``p (N, 3)`` as
``p @ T[:3, :3].T + T[:3, 3]``.
"""
from __future__ import annotations

import numpy as np


def quat_to_matrix(q: np.ndarray) -> np.ndarray:
    """Unit quaternion ``q (4,)`` (w, x, y, z) -> rotation matrix ``(3, 3)``."""
    w, x, y, z = np.asarray(q, dtype=np.float64) / np.linalg.norm(q)
    return np.array([
        [1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
        [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
        [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)],
    ])


def matrix_to_quat(R: np.ndarray) -> np.ndarray:
    """Rotation matrix ``(3, 3)`` -> unit quaternion ``(4,)`` (w, x, y, z), w >= 0."""
    R = np.asarray(R, dtype=np.float64)
    tr = np.trace(R)
    if tr > 0:
        s = np.sqrt(tr + 1.0) * 2
        q = [0.25 * s, (R[2, 1] - R[1, 2]) / s, (R[0, 2] - R[2, 0]) / s, (R[1, 0] - R[0, 1]) / s]
    elif R[0, 0] > R[1, 1] and R[0, 0] > R[2, 2]:
        s = np.sqrt(1.0 + R[0, 0] - R[1, 1] - R[2, 2]) * 2
        q = [(R[2, 1] - R[1, 2]) / s, 0.25 * s, (R[0, 1] + R[1, 0]) / s, (R[0, 2] + R[2, 0]) / s]
    elif R[1, 1] > R[2, 2]:
        s = np.sqrt(1.0 + R[1, 1] - R[0, 0] - R[2, 2]) * 2
        q = [(R[0, 2] - R[2, 0]) / s, (R[0, 1] + R[1, 0]) / s, 0.25 * s, (R[1, 2] + R[2, 1]) / s]
    else:
        s = np.sqrt(1.0 + R[2, 2] - R[0, 0] - R[1, 1]) * 2
        q = [(R[1, 0] - R[0, 1]) / s, (R[0, 2] + R[2, 0]) / s, (R[1, 2] + R[2, 1]) / s, 0.25 * s]
    q = np.array(q)
    q /= np.linalg.norm(q)
    return q if q[0] >= 0 else -q


def make_transform(R: np.ndarray, t: np.ndarray) -> np.ndarray:
    """Rotation ``(3, 3)`` and translation ``(3,)`` -> homogeneous transform ``(4, 4)``."""
    T = np.eye(4)
    T[:3, :3] = R
    T[:3, 3] = t
    return T


def transform_points(T: np.ndarray, points: np.ndarray) -> np.ndarray:
    """Apply ``T (4, 4)`` to ``points (N, 3)``; keeps the points' dtype."""
    T = np.asarray(T)
    out = points @ T[:3, :3].T.astype(points.dtype) + T[:3, 3].astype(points.dtype)
    return out.astype(points.dtype, copy=False)


def rotation_z(angle: float) -> np.ndarray:
    """Rotation matrix ``(3, 3)`` about z by ``angle`` radians (counter-clockwise)."""
    c, s = np.cos(angle), np.sin(angle)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


def random_yaw_transform(rng: np.random.Generator) -> np.ndarray:
    """A ``(4, 4)`` rotation about z by a uniform angle in [0, 2 pi), no translation."""
    return make_transform(rotation_z(rng.uniform(0.0, 2 * np.pi)), np.zeros(3))


def rte(T_est: np.ndarray, T_gt: np.ndarray) -> float:
    """Relative translation error ``||t_est - t_gt||``, metres."""
    return float(np.linalg.norm(np.asarray(T_est)[:3, 3] - np.asarray(T_gt)[:3, 3]))


def rre_deg(T_est: np.ndarray, T_gt: np.ndarray) -> float:
    """Relative rotation error, degrees: the angle of ``R_gt^T R_est``.

    Equal to ``arccos((trace(R_gt^T R_est) - 1) / 2)`` (the paper's definition), computed as
    ``atan2(||axis||, (trace - 1) / 2)`` from the skew part so that small angles stay exact in
    float32 (arccos loses everything below ~0.03 deg).
    """
    R = np.asarray(T_gt, dtype=np.float64)[:3, :3].T @ np.asarray(T_est, dtype=np.float64)[:3, :3]
    cos = (np.trace(R) - 1.0) / 2.0
    sin = 0.5 * np.linalg.norm([R[2, 1] - R[1, 2], R[0, 2] - R[2, 0], R[1, 0] - R[0, 1]])
    return float(np.degrees(np.arctan2(sin, cos)))
