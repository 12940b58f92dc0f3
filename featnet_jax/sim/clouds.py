"""Cloud assembly as in the original Oxford preparation (REFERENCE.md "Data formats").

Line scans over 60 m of travel, centred on the mean of their points, cropped to a 30 m ball,
voxel-averaged at 0.2 m, normals from 9 nearest neighbours (oriented towards the sensor), axes
aligned with the world's. All functions are deterministic (no threads in the ordering).
"""
from __future__ import annotations

import numpy as np
import open3d as o3d


def voxel_average(points: np.ndarray, voxel: float, *extra: np.ndarray):
    """Average ``points (N,3)`` (and each ``extra (N,C)``) per ``voxel`` cell; sorted by cell."""
    key = np.floor(points / voxel).astype(np.int64)
    key -= key.min(axis=0)
    span = key.max(axis=0) + 1
    flat = (key[:, 0] * span[1] + key[:, 1]) * span[2] + key[:, 2]
    _, inv, cnt = np.unique(flat, return_inverse=True, return_counts=True)
    out = []
    for a in (points,) + extra:
        s = np.stack([np.bincount(inv, weights=a[:, c], minlength=len(cnt)) for c in range(a.shape[1])], 1)
        out.append(s / cnt[:, None])
    return out


def knn_normals(points: np.ndarray, k: int = 9, viewpoints: np.ndarray | None = None) -> np.ndarray:
    """Unit normals ``(N,3)`` from the ``k`` nearest neighbours (PCA, Open3D), facing ``viewpoints (N,3)``."""
    pc = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(np.asarray(points, dtype=np.float64)))
    pc.estimate_normals(o3d.geometry.KDTreeSearchParamKNN(min(k, len(points))))
    n = np.asarray(pc.normals).copy()
    if viewpoints is not None:
        flip = ((viewpoints - points) * n).sum(1) < 0
        n[flip] *= -1
    return n / np.linalg.norm(n, axis=1, keepdims=True)


def assemble(points: np.ndarray, origins: np.ndarray, radius: float = 30.0, voxel: float = 0.2,
             k: int = 9):
    """World ``points``/sensor ``origins (N,3)`` -> ``(cloud (M,6) float32 local, centre (3,))``.

    The local frame is the world's axes translated to the mean of the points (before the crop).
    """
    centre = points.mean(axis=0)
    p = points - centre
    o = origins - centre
    m = np.linalg.norm(p, axis=1) <= radius
    p, o = voxel_average(p[m], voxel, o[m])
    n = knn_normals(p, k, o)
    return np.c_[p, n].astype(np.float32), centre


def crop_ball(cloud: np.ndarray, centre: np.ndarray, radius: float) -> np.ndarray:
    """Rows of ``cloud (N,>=3)`` within ``radius`` of ``centre (3,)``, re-centred on it."""
    d = np.linalg.norm(cloud[:, :3] - centre, axis=1)
    out = cloud[d <= radius].copy()
    out[:, :3] -= centre
    return out
