"""A raw cloud made like the training clouds, in a local frame (NumPy; the input of
:func:`featnet_jax.pipeline.register`).

:func:`load_points` reads a cloud file in float64; :func:`prepare` then runs the steps of
:class:`Preparation` (paper Sec. 5.1: optional range crop, VoxelGrid 0.2 m, seeded random subset
of at most 16,384 points), moves the cloud to a local frame (a per-cloud origin,
:func:`cloud_origin`, subtracted in float64, then the levelling rotation of
:mod:`featnet_jax.levelling` when the cloud is tilted) and casts it to float32.
:func:`from_local` / :func:`to_local` carry a transform between the local frames and the
caller's.
"""
from __future__ import annotations

import dataclasses
import os
from typing import NamedTuple

import numpy as np

from featnet_jax.config import FeatNetConfig
from featnet_jax.errors import PointCloudError, UserError
from featnet_jax.free_space import seen_from
from featnet_jax.io import clean_points, read_point_cloud
from featnet_jax.levelling import (Levelling, check_gravity, ground_levelling,
                                   levelling_from_gravity, not_levelled)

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
#: ``Preparation.level``: ``"auto"`` levels a cloud whose ground plane is tilted by at least
#: :data:`AUTO_MIN_TILT_DEG`, ``"ground"`` levels by the ground plane whatever its tilt,
#: ``"off"`` never levels (featnet_jax/levelling.py).
LEVEL_MODES = ("auto", "ground", "off")
#: ``Preparation.viewpoint``: ``"auto"`` takes the caller frame's origin as where the sensor
#: stood when the cloud looks like one scan from there (:func:`featnet_jax.free_space.seen_from`:
#: a raw scan in its sensor frame), ``"origin"`` always, ``"none"`` never (no free-space check);
#: or ``(x, y, z)`` metres in the caller's frame.
VIEWPOINT_MODES = ("auto", "origin", "none")
#: ``level="auto"`` levels only from this ground-plane tilt on, degrees. Gravity-aligned real
#: street clouds have ground planes off level by more than 1 deg (the real Oxford example pair,
#: INS frames: 0.8 and 1.9-2.7 deg, road camber and slope; the simulator's terrain: slopes up
#: to 4 %, 2.3 deg), and the network was trained with small rotations of sigma 3.4 deg
#: (datasets/pipeline.py): below this a cloud is as the training clouds were; hand-held and
#: tilted Lidars (~10 deg) are above it.
AUTO_MIN_TILT_DEG = 5.0
#: Revision of what :func:`prepare` makes of the same input and settings; caches of prepared
#: clouds or their features record it, so that a change never reuses stale ones (2: the points
#: in random order always, not only when subsampled).
PREPARATION_REVISION = 2
#: Seed of the fixed pseudo-random order :func:`prepare` gives a cloud it does not subsample.
ORDER_SEED = 20181008


@dataclasses.dataclass(frozen=True)
class Preparation:
    """How :func:`prepare` makes a cloud like the training clouds (paper Sec. 5.1).

    Attributes:
      max_range: keep points within this distance of the cloud frame's origin (the sensor, for
        a raw scan), metres; 0: no crop.
      voxel_size: VoxelGrid leaf size, metres (points of a voxel averaged); 0: no VoxelGrid.
      num_points: then keep a seeded random subset of at most this many points; 0: all.
      level: one of :data:`LEVEL_MODES`: ``"auto"`` (default) levels a cloud (rotates it so
        that its z axis points up, :func:`featnet_jax.levelling.ground_levelling`) when its
        ground plane is tilted by :data:`AUTO_MIN_TILT_DEG` or more; ``"ground"`` whatever the
        tilt; ``"off"`` never. "auto" is the default because it leaves gravity-aligned clouds
        as they are (the real Oxford pair and the demo pair register exactly as without it:
        their ground planes are within 5 deg of level) and helps tilted ones, at ~0.1 s per
        cloud: the demo pairs of seeds 0-2, each cloud tilted by 6, 10 and 20 deg about its
        own random horizontal axis (seed 1 also by 15 and twice more by 20), gave as many or
        more RANSAC inliers levelled than not in all 12 cases (46 -> 111 for seed 2 at 20
        deg); of the 4 not trusted unlevelled (seed 1, 15-20 deg) 3 registered levelled within
        the paper's bounds (the 4th was trusted levelled, wrongly: RRE 12 deg). Forcing
        ``"ground"`` on the Oxford pair instead changes its result (142 -> 162 inliers, RRE
        0.37 -> 0.65 deg): hence no levelling of small tilts by default.
      gravity: ``(gx, gy, gz)``, the gravity vector in the cloud's own frame (pointing down,
        any length; e.g. from an IMU), or None: the cloud is levelled by it
        (:func:`featnet_jax.levelling.levelling_from_gravity`) instead of by its ground plane;
        only with ``level="auto"``.
      viewpoint: where the sensor stood, for the free-space check of the trust rule: one of
        :data:`VIEWPOINT_MODES` or ``(x, y, z)`` metres in the cloud's own frame. ``"auto"``
        (default): the frame's origin when the cloud looks like one scan seen from it (a raw
        scan; not an accumulated map, whose frame origin saw nothing in particular).
    """

    max_range: float = 0.0
    voxel_size: float = VOXEL_SIZE
    num_points: int = MAX_POINTS
    level: str = "auto"
    gravity: tuple[float, float, float] | None = None
    viewpoint: str | tuple[float, float, float] = "auto"

    def __post_init__(self):
        if self.max_range < 0 or self.voxel_size < 0 or self.num_points < 0:
            raise PointCloudError(f"invalid preparation {self}: max_range, voxel_size and "
                                  f"num_points must be >= 0 (0 turns a step off)")
        if self.level not in LEVEL_MODES:
            raise UserError(f"invalid preparation level={self.level!r}: one of "
                            f"{', '.join(LEVEL_MODES)}")
        if self.gravity is not None:
            g = tuple(float(v) for v in check_gravity(self.gravity, "gravity"))
            object.__setattr__(self, "gravity", g)
            if self.level != "auto":
                raise UserError(f"gravity={g} levels the cloud by the given vector, "
                                f"level={self.level!r} says otherwise: pass one of them")
        if isinstance(self.viewpoint, str):
            if self.viewpoint not in VIEWPOINT_MODES:
                raise UserError(f"invalid preparation viewpoint={self.viewpoint!r}: one of "
                                f"{', '.join(VIEWPOINT_MODES)}, or x,y,z in metres")
        else:
            v = np.asarray(self.viewpoint, np.float64).ravel()
            if v.shape != (3,) or not np.isfinite(v).all():
                raise UserError(f"invalid preparation viewpoint={self.viewpoint!r}: expected "
                                "x,y,z in metres (three finite numbers)")
            object.__setattr__(self, "viewpoint", tuple(float(x) for x in v))


class PreparedCloud(NamedTuple):
    """A cloud as the network takes it (:func:`prepare`).

    Attributes:
      points: (N, 3) float32, metres, in the local frame (``caller frame - origin``).
      origin: (3,) float64, metres: the local frame's origin in the caller's frame.
      steps: ``(step, points after it)`` for every step run, first ``("input", N_raw)``.
      levelling: how the cloud was levelled (:class:`featnet_jax.levelling.Levelling`: its
        ``rotation`` is the one applied, the identity when ``method == "none"``, with the
        reason); None: made without levelling (as ``rotation`` the identity).
      viewpoint: (3,) float64, where the sensor stood in the local frame (metres), or None
        when unknown (``Preparation.viewpoint``).
    """

    points: np.ndarray
    origin: np.ndarray
    steps: tuple[tuple[str, int], ...]
    levelling: Levelling | None = None
    viewpoint: np.ndarray | None = None

    @property
    def rotation(self) -> np.ndarray:
        """(3, 3) float64: the rotation from the caller's frame (shifted by ``origin``) into
        the local frame, ``points = rotation @ (p - origin)``; the identity when not levelled.
        """
        return np.eye(3) if self.levelling is None else self.levelling.rotation

    def to_caller(self, points: np.ndarray) -> np.ndarray:
        """Local-frame points ``(K, 3)`` (e.g. keypoints) in the caller's frame, ``(K, 3)``
        float64 metres."""
        return np.asarray(points, np.float64) @ self.rotation + self.origin


# ------------------------------------------------------------------------------ frames

def from_local(T_local: np.ndarray, origin_src: np.ndarray, origin_tgt: np.ndarray,
               rotation_src: np.ndarray | None = None, rotation_tgt: np.ndarray | None = None
               ) -> np.ndarray:
    """A transform between local frames ``(4, 4)`` as one between the caller's frames:
    ``A_tgt^-1 . T_local . A_src`` with ``A_x = L_x . S_x``, ``S_x`` the shift by
    ``-origin_x`` and ``L_x`` the levelling rotation ``rotation_x (3, 3)`` (None: identity;
    :attr:`PreparedCloud.rotation`), float64."""
    T = np.array(T_local, np.float64)
    if rotation_src is not None or rotation_tgt is not None:
        R_src = np.eye(3) if rotation_src is None else np.asarray(rotation_src, np.float64)
        R_tgt = np.eye(3) if rotation_tgt is None else np.asarray(rotation_tgt, np.float64)
        T[:3, :3] = R_tgt.T @ T[:3, :3] @ R_src
        T[:3, 3] = R_tgt.T @ T[:3, 3]
    T[:3, 3] += np.asarray(origin_tgt, np.float64) - T[:3, :3] @ np.asarray(origin_src,
                                                                            np.float64)
    return T


def to_local(T: np.ndarray, origin_src: np.ndarray, origin_tgt: np.ndarray,
             rotation_src: np.ndarray | None = None, rotation_tgt: np.ndarray | None = None
             ) -> np.ndarray:
    """The inverse of :func:`from_local`: a caller-frame transform between the local frames,
    ``A_tgt . T . A_src^-1``."""
    T_shifted = from_local(T, -np.asarray(origin_src, np.float64),
                           -np.asarray(origin_tgt, np.float64))
    if rotation_src is None and rotation_tgt is None:
        return T_shifted
    R_src = np.eye(3) if rotation_src is None else np.asarray(rotation_src, np.float64)
    R_tgt = np.eye(3) if rotation_tgt is None else np.asarray(rotation_tgt, np.float64)
    return from_local(T_shifted, np.zeros(3), np.zeros(3), R_src.T, R_tgt.T)


# ------------------------------------------------------------------------------ steps

def load_points(path: str | os.PathLike, cols: int | None = None, min_points: int = 1
                ) -> np.ndarray:
    """The points of a cloud file (any format of :func:`featnet_jax.io.read_point_cloud`) in
    float64, as stored: ``(N, 3)`` metres, NaN/Inf rows dropped with a warning
    (:func:`featnet_jax.io.clean_points`), at least ``min_points`` of them and as many distinct
    ones (else a :class:`featnet_jax.errors.PointCloudError` naming the file: ``"scan.bin: its
    20,000 points are copies of 1 distinct point; ..."``)."""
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


def levelling_of(points: np.ndarray, preparation: Preparation = Preparation()) -> Levelling:
    """How :func:`prepare` levels ``points (N, 3)`` (float64 metres, local frame) under
    ``preparation``: by its gravity vector when given; not at all with ``level="off"``; else by
    the ground plane (:func:`featnet_jax.levelling.ground_levelling`), with ``"auto"`` only
    from :data:`AUTO_MIN_TILT_DEG` on (below it ``method="none"``, the estimate's tilt kept)."""
    if preparation.gravity is not None:
        return levelling_from_gravity(preparation.gravity, "gravity")
    if preparation.level == "off":
        return not_levelled("levelling off")
    estimate = ground_levelling(points)
    if (preparation.level == "auto" and estimate.levelled
            and estimate.tilt_deg < AUTO_MIN_TILT_DEG):
        return not_levelled(f"ground plane tilted {estimate.tilt_deg:.2f} deg, below the "
                            f"{AUTO_MIN_TILT_DEG:g} deg that level='auto' levels from",
                            estimate.tilt_deg, estimate.normal, estimate.inlier_share,
                            estimate.height)
    return estimate


def _check_left(name: str, happened: str, before: int, after: int, min_points: int,
                remedy: str) -> None:
    """A :class:`PointCloudError` when a step took a cloud of ``before`` points, enough for the
    network, to ``after``, fewer than ``min_points``: ``"NAME: HAPPENED, fewer than the 64
    points the network needs; REMEDY"``."""
    if after < min_points <= before:
        raise PointCloudError(f"{name}: {happened}, fewer than the {min_points} points the "
                              f"network needs; {remedy}")


def fixed_order(n: int) -> np.ndarray:
    """``(n,)`` int: the pseudo-random order :func:`prepare` gives a cloud of ``n`` points that
    it does not subsample (:data:`ORDER_SEED`); ``prepared[i]`` is row ``fixed_order(n)[i]``."""
    return np.random.default_rng(ORDER_SEED).permutation(n)


def only_reordered(cloud: "PreparedCloud") -> bool:
    """Whether :func:`prepare` kept every point of the input, one row each (no range crop,
    VoxelGrid or subset): its rows are then the input's in :func:`fixed_order`."""
    return all(step in ("input", "voxel_grid_skipped") for step, _ in cloud.steps)


def prepare(points: np.ndarray, rng: np.random.Generator,
            preparation: Preparation = Preparation(), name: str = "cloud",
            min_points: int = FeatNetConfig.min_points) -> PreparedCloud:
    """A cloud as the network was trained on it (paper Sec. 5.1), in a local frame.

    Steps (each one off when its setting is 0): the origin of :func:`cloud_origin` is
    subtracted in float64; points farther than ``preparation.max_range`` from the caller
    frame's origin are dropped; :func:`voxel_grid` with ``preparation.voxel_size`` (skipped
    when it would keep at least :data:`ALREADY_VOXELISED_SHARE` of the points: the cloud is
    already at that spacing); the levelling of :func:`levelling_of` (a rotation about the
    local origin, float64; its estimate draws from its own seeded generator, not ``rng``); a
    random subset of ``preparation.num_points`` points in random order (drawn by ``rng``) when
    there are more, else the points in a fixed pseudo-random order (:data:`ORDER_SEED`: the same
    for every cloud of that size, so that a moved copy of a cloud is prepared alike); then the
    cast to float32.

    Args:
      points: (N, 3) float32 or float64, metres, in the caller's frame.
      rng: generator of the random subset.
      preparation: the settings. name: the cloud's name in messages.
      min_points: the fewest points the network takes (``FeatNetConfig.min_points``).
    Returns:
      :class:`PreparedCloud`; its ``points`` are ``rotation @ (points - origin)`` (cast) in
      random order, just ``points - origin`` permuted when no step changes the cloud.
    Raises:
      PointCloudError: no point is left after the range crop, or the range crop, the
        VoxelGrid or the random subset leaves fewer than ``min_points`` of a cloud that had as
        many (naming the cloud and the flag to change), before the network would refuse it.
    """
    p = np.asarray(points)
    steps = [("input", len(p))]
    if preparation.max_range:
        p = p[np.linalg.norm(np.asarray(p, np.float64), axis=1) <= preparation.max_range]
        steps.append(("range_crop", len(p)))
        if not len(p):
            raise PointCloudError(f"{name}: no point within --max_range="
                                  f"{preparation.max_range:g} m of the frame's origin")
        _check_left(name, f"--max_range={preparation.max_range:g} m keeps {len(p)} of its "
                    f"{steps[0][1]:,} points", steps[0][1], len(p), min_points,
                    "pass a larger --max_range (0: no crop)")
    origin = cloud_origin(p)
    local = p - origin if origin.any() else p
    if preparation.voxel_size:
        grid = voxel_grid(local, preparation.voxel_size)
        if len(grid) < ALREADY_VOXELISED_SHARE * len(local):
            _check_left(name, f"its {len(local):,} points lie in {len(grid)} voxel"
                        f"{'' if len(grid) == 1 else 's'} of the {preparation.voxel_size:g} m "
                        f"VoxelGrid (averaged: {len(grid)} point{'' if len(grid) == 1 else 's'})",
                        len(local), len(grid), min_points,
                        "pass a smaller --voxel_size (0 turns it off)")
            local = grid
            steps.append(("voxel_grid", len(local)))
        else:
            steps.append(("voxel_grid_skipped", len(local)))
    levelling = levelling_of(np.asarray(local, np.float64), preparation)
    if levelling.levelled:
        local = np.asarray(local, np.float64) @ levelling.rotation.T
    if preparation.num_points and len(local) > preparation.num_points:
        _check_left(name, f"--num_points={preparation.num_points} keeps that many of its "
                    f"{len(local):,} points", len(local), preparation.num_points, min_points,
                    "pass a larger --num_points (0: all points)")
        local = local[rng.permutation(len(local))[:preparation.num_points]]
        steps.append(("random_subset", len(local)))
    else:
        # random order whatever the count: the ball query keeps the first ``nsample`` in-radius
        # points in index order, so a spatially sorted cloud (the VoxelGrid's voxel order, a
        # scan's ring order) would give every ball a one-sided sample of its neighbourhood.
        # A fixed permutation per size, so that a moved copy of a cloud is prepared alike.
        local = local[fixed_order(len(local))]
    points = np.ascontiguousarray(local, np.float32)
    return PreparedCloud(points, origin, tuple(steps), levelling,
                         local_viewpoint(points, origin, levelling, preparation.viewpoint))


def local_viewpoint(points: np.ndarray, origin: np.ndarray, levelling: Levelling | None,
                    viewpoint: str | tuple[float, float, float]) -> np.ndarray | None:
    """Where the sensor of the prepared ``points (N, 3)`` (local frame) stood, in the local
    frame (``rotation @ (v - origin)``), per ``Preparation.viewpoint``; None when unknown."""
    if isinstance(viewpoint, str) and viewpoint == "none":
        return None
    v = np.zeros(3) if isinstance(viewpoint, str) else np.asarray(viewpoint, np.float64)
    R = np.eye(3) if levelling is None else levelling.rotation
    local = R @ (v - np.asarray(origin, np.float64))
    if viewpoint == "auto" and not seen_from(points, local):
        return None
    return local
