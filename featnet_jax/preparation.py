"""A raw cloud made like the training clouds, in a local frame (NumPy; the input of
:func:`featnet_jax.pipeline.register`).

:func:`load_points` reads a cloud file in float64; :func:`prepare` then runs the steps of
:class:`Preparation` (paper Sec. 5.1: optional range crop, VoxelGrid 0.2 m, seeded random subset
of at most 16,384 points), moves the cloud to a local frame (a per-cloud origin,
:func:`cloud_origin`, subtracted in float64) and casts it to float32. :func:`from_local` /
:func:`to_local` carry a transform between the local frames and the caller's.
"""
from __future__ import annotations

import dataclasses
import os
from typing import NamedTuple

import numpy as np

from featnet_jax.errors import PointCloudError
from featnet_jax.io import clean_points, read_point_cloud

#: VoxelGrid leaf size of the training and test clouds, metres (paper Sec. 5.1: Oxford and
#: KITTI clouds are downsampled with a 0.2 m VoxelGrid filter).
VOXEL_SIZE = 0.2
#: Most points per cloud fed to the network (paper Sec. 5.1: 16,384 points per test cloud).
MAX_POINTS = 16_384
#: The local frame's origin is the cloud's bounding-box centre rounded to a multiple of this
#: (metres): clouds already near their frame's origin (within half of it) are used as given,
#: bit for bit, and georeferenced clouds (UTM: 1e5-1e6 m) come within a few hundred metres of
#: their origin, where float32 keeps ~0.03 mm.
ORIGIN_STEP = 1000.0
#: A cloud whose VoxelGrid would keep at least this share of its points is already at the
#: training spacing (the paper's test clouds were voxelised by the original's own pipeline) and
#: is used as given: averaging it again on a grid of another origin moved its points enough to
#: cost the real Oxford pair 142 -> 80 inliers and 1,921 -> 9,656 RANSAC iterations.
ALREADY_VOXELISED_SHARE = 0.9


@dataclasses.dataclass(frozen=True)
class Preparation:
    """How :func:`prepare` makes a cloud like the training clouds (paper Sec. 5.1).

    Attributes:
      max_range: keep points within this distance of the cloud frame's origin (the sensor, for
        a raw scan), metres; 0: no crop.
      voxel_size: VoxelGrid leaf size, metres (points of a voxel averaged); 0: no VoxelGrid.
      num_points: then keep a seeded random subset of at most this many points; 0: all.
    """

    max_range: float = 0.0
    voxel_size: float = VOXEL_SIZE
    num_points: int = MAX_POINTS

    def __post_init__(self):
        if self.max_range < 0 or self.voxel_size < 0 or self.num_points < 0:
            raise PointCloudError(f"invalid preparation {self}: max_range, voxel_size and "
                                  f"num_points must be >= 0 (0 turns a step off)")


class PreparedCloud(NamedTuple):
    """A cloud as the network takes it (:func:`prepare`).

    Attributes:
      points: (N, 3) float32, metres, in the local frame (``caller frame - origin``).
      origin: (3,) float64, metres: the local frame's origin in the caller's frame.
      steps: ``(step, points after it)`` for every step run, first ``("input", N_raw)``.
    """

    points: np.ndarray
    origin: np.ndarray
    steps: tuple[tuple[str, int], ...]


# ------------------------------------------------------------------------------ frames

def from_local(T_local: np.ndarray, origin_src: np.ndarray, origin_tgt: np.ndarray
               ) -> np.ndarray:
    """A transform between local frames ``(4, 4)`` as one between the caller's frames:
    ``S_tgt^-1 . T_local . S_src`` with ``S_x`` the shift by ``-origin_x`` (float64)."""
    T = np.array(T_local, np.float64)
    T[:3, 3] += np.asarray(origin_tgt, np.float64) - T[:3, :3] @ np.asarray(origin_src,
                                                                            np.float64)
    return T


def to_local(T: np.ndarray, origin_src: np.ndarray, origin_tgt: np.ndarray) -> np.ndarray:
    """The inverse of :func:`from_local`: a caller-frame transform between the local frames."""
    return from_local(T, -np.asarray(origin_src, np.float64), -np.asarray(origin_tgt,
                                                                          np.float64))


# ------------------------------------------------------------------------------ steps

def load_points(path: str | os.PathLike, cols: int | None = None, min_points: int = 1
                ) -> np.ndarray:
    """The points of a cloud file (any format of :func:`featnet_jax.io.read_point_cloud`) in
    float64, as stored: ``(N, 3)`` metres, NaN/Inf rows dropped with a warning
    (:func:`featnet_jax.io.clean_points`), at least ``min_points`` of them (else a
    :class:`featnet_jax.errors.PointCloudError`)."""
    pc = read_point_cloud(path, cols=cols)
    points, _ = clean_points(pc.points, pc.extra, pc.path, min_points=min_points)
    return np.ascontiguousarray(points, np.float64)


def cloud_origin(points: np.ndarray) -> np.ndarray:
    """The local frame's origin of ``points (N, 3)``: the bounding-box centre rounded to a
    multiple of :data:`ORIGIN_STEP` metres, ``(3,)`` float64 (zero for clouds near their
    frame's origin)."""
    p = np.asarray(points, np.float64)
    centre = 0.5 * (p.min(axis=0) + p.max(axis=0))
    return np.round(centre / ORIGIN_STEP) * ORIGIN_STEP + 0.0      # + 0.0: no -0.0


def voxel_grid(points: np.ndarray, voxel_size: float) -> np.ndarray:
    """VoxelGrid filter: the mean of the points of every occupied ``voxel_size`` (metres) cube
    of a grid anchored at the frame's origin, ``(M, 3)`` float64 in the order of the voxels'
    (x, y, z) indices. O(N log N) (one sort of N integer keys), vectorised."""
    p = np.asarray(points, np.float64)
    ijk = np.floor(p / voxel_size).astype(np.int64)
    ijk -= ijk.min(axis=0)
    dims = ijk.max(axis=0) + 1
    key = (ijk[:, 0] * dims[1] + ijk[:, 1]) * dims[2] + ijk[:, 2]
    _, inverse, counts = np.unique(key, return_inverse=True, return_counts=True)
    sums = np.stack([np.bincount(inverse, weights=p[:, k], minlength=len(counts))
                     for k in range(3)], axis=1)
    return sums / counts[:, None]


def prepare(points: np.ndarray, rng: np.random.Generator,
            preparation: Preparation = Preparation(), name: str = "cloud") -> PreparedCloud:
    """A cloud as the network was trained on it (paper Sec. 5.1), in a local frame.

    Steps (each one off when its setting is 0): the origin of :func:`cloud_origin` is
    subtracted in float64; points farther than ``preparation.max_range`` from the caller
    frame's origin are dropped; :func:`voxel_grid` with ``preparation.voxel_size`` (skipped
    when it would keep at least :data:`ALREADY_VOXELISED_SHARE` of the points: the cloud is
    already at that spacing); a random subset of ``preparation.num_points`` points (in random
    order, drawn by ``rng``) when there are more; then the cast to float32.

    Args:
      points: (N, 3) float32 or float64, metres, in the caller's frame.
      rng: generator of the random subset.
      preparation: the settings. name: the cloud's name in messages.
    Returns:
      :class:`PreparedCloud`; its ``points`` are ``points - origin`` (cast) when no step
      changes the cloud.
    Raises:
      PointCloudError: no point is left after the range crop.
    """
    p = np.asarray(points)
    steps = [("input", len(p))]
    if preparation.max_range:
        p = p[np.linalg.norm(np.asarray(p, np.float64), axis=1) <= preparation.max_range]
        steps.append(("range_crop", len(p)))
        if not len(p):
            raise PointCloudError(f"{name}: no point within --max_range="
                                  f"{preparation.max_range:g} m of the frame's origin")
    origin = cloud_origin(p)
    local = p - origin if origin.any() else p
    if preparation.voxel_size:
        grid = voxel_grid(local, preparation.voxel_size)
        if len(grid) < ALREADY_VOXELISED_SHARE * len(local):
            local = grid
            steps.append(("voxel_grid", len(local)))
        else:
            steps.append(("voxel_grid_skipped", len(local)))
    if preparation.num_points and len(local) > preparation.num_points:
        local = local[rng.permutation(len(local))[:preparation.num_points]]
        steps.append(("random_subset", len(local)))
    return PreparedCloud(np.ascontiguousarray(local, np.float32), origin, tuple(steps))
