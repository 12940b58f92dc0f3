"""Registration of two point clouds, end to end: input -> algorithm -> result.

The stages, each its own small function (paper Sec. 5.3; REFERENCE.md "Inference protocol"):

1. :func:`prepare`: a cloud as the network was trained on it (:class:`Preparation`: optional
   range crop, VoxelGrid 0.2 m, seeded random subset of at most 16,384 points), moved to a
   local frame (a per-cloud origin subtracted in float64) and cast to float32;
2. :func:`extract_features`: 3DFeat-Net keypoints and descriptors of one cloud
   (:func:`featnet_jax.inference.detect_and_describe`);
3. :func:`estimate`: nearest-descriptor matching and RANSAC
   (:func:`featnet_jax.registration.register_features`), then :func:`matched_keypoints` and
   :func:`registration_failure` (the calibrated rule of :mod:`featnet_jax.acceptance`);
4. :func:`icp_refine` (optional): Open3D point-to-plane ICP from the RANSAC estimate, kept only
   when it helps (:func:`icp_decision`).

:func:`register` runs them in order and returns a :class:`PairRegistration` whose transform is
in the caller's frames (float64); :func:`point_attention` gives the detector's attention of
every point (paper Fig. 5). The command lines ``register``, ``extract`` and ``visualize`` and
the package's one-call API (``featnet_jax.register``) enter the library here.
"""
from __future__ import annotations

import dataclasses
import os
import time
from typing import Any, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from featnet_jax.acceptance import Evidence, rejection_reason
from featnet_jax.config import MIN_KEYPOINTS, FeatNetConfig, RansacConfig
from featnet_jax.errors import PointCloudError
from featnet_jax.features import Features, to_numpy
from featnet_jax.geometry import rre_deg, rte
from featnet_jax.inference import detect, detect_and_describe
from featnet_jax.io import clean_points, read_point_cloud
from featnet_jax.registration import RegistrationResult, register_features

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

#: Open3D ICP: iteration cap, and the radius (metres) and neighbour cap of the target normals.
ICP_MAX_ITERATIONS = 50
ICP_NORMAL_RADIUS = 1.0
ICP_NORMAL_MAX_NN = 50
#: ICP's refinement is kept only if it moves RANSAC's estimate by at most this much (metres,
#: degrees): an estimate the calibrated rule accepts is within the paper's success bounds
#: (2 m, 5 deg) of the truth, so a refinement moving further has wandered off.
ICP_MAX_TRANSLATION_CHANGE = 2.0
ICP_MAX_ROTATION_CHANGE_DEG = 5.0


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


class Matches(NamedTuple):
    """The putative matches of a registration (valid source keypoints, in row order).

    Attributes:
      src: (C, 3) float32 source keypoints, metres (source frame).
      tgt: (C, 3) float32 target keypoint of each, nearest in descriptor space (target frame).
      inliers: (C,) bool, residual under the RANSAC transform below the inlier threshold.
    """

    src: np.ndarray
    tgt: np.ndarray
    inliers: np.ndarray


class IcpResult(NamedTuple):
    """Result of :func:`icp_refine` (and of :func:`icp_fitness`, with ``transform`` as given).

    Attributes:
      transform: (4, 4) float64, refined source -> target transform.
      fitness: inlier correspondences / source points (Open3D's ``fitness``).
      inlier_rmse: RMS distance of the inlier correspondences, metres.
    """

    transform: np.ndarray
    fitness: float
    inlier_rmse: float


class IcpOutcome(NamedTuple):
    """ICP's refinement against RANSAC's estimate, both scored alike (:func:`icp_decision`).

    Attributes:
      ransac: RANSAC's transform with its fitness and inlier RMSE (local frame).
      icp: ICP's transform with its fitness and inlier RMSE (local frame).
      kept: ICP's transform replaces RANSAC's.
      reason: why it was kept or not.
    """

    ransac: IcpResult
    icp: IcpResult
    kept: bool
    reason: str


@dataclasses.dataclass(frozen=True)
class PairRegistration:
    """The result of :func:`register`: the source -> target transform and how it was found.

    Attributes:
      transform: (4, 4) float64, maps source points into the target frame, both in the caller's
        frames (ICP's refinement when it was kept).
      success: a usable model (``failure`` is None).
      failure: why registration failed or is not trusted (too few keypoints, no RANSAC model,
        the calibrated rule of :mod:`featnet_jax.acceptance`), or None.
      num_matches: putative matches (valid source keypoints).
      num_inliers: RANSAC inliers among them.
      iterations: adaptive RANSAC iteration count.
      features_src, features_tgt: NumPy :class:`Features` of the two clouds (local frames).
      matches: the putative matches and their inliers (:class:`Matches`, local frames).
      src, tgt: the clouds as registered (:class:`PreparedCloud`: local float32 points,
        origins, preparation steps).
      timing_s: seconds per stage: ``prepare``, ``features_src`` (includes JIT compilation),
        ``features_tgt``, ``ransac``, and ``icp`` when run.
      config, ransac_config, preparation, seed: the settings used.
      transform_ransac: (4, 4) float64, RANSAC's transform (caller's frames).
      icp: ICP's outcome (both transforms scored, which was kept and why), or None when ICP was
        not run.
    """

    transform: np.ndarray
    success: bool
    failure: str | None
    num_matches: int
    num_inliers: int
    iterations: int
    features_src: Features
    features_tgt: Features
    matches: Matches
    src: PreparedCloud
    tgt: PreparedCloud
    timing_s: dict[str, float]
    config: FeatNetConfig
    ransac_config: RansacConfig
    preparation: Preparation
    seed: int
    transform_ransac: np.ndarray
    icp: IcpOutcome | None = None

    @property
    def points_src(self) -> np.ndarray:
        """(N1, 3) float32 source points as registered, local frame."""
        return self.src.points

    @property
    def points_tgt(self) -> np.ndarray:
        """(N2, 3) float32 target points as registered, local frame."""
        return self.tgt.points

    @property
    def transform_local(self) -> np.ndarray:
        """(4, 4) float64 :attr:`transform` between the local frames (``points_src`` into
        ``points_tgt``)."""
        return to_local(self.transform, self.src.origin, self.tgt.origin)

    @property
    def keypoints_src(self) -> int:
        """Valid keypoints of the source cloud."""
        return int(self.features_src.num_valid)

    @property
    def keypoints_tgt(self) -> int:
        """Valid keypoints of the target cloud."""
        return int(self.features_tgt.num_valid)

    @property
    def evidence(self) -> Evidence:
        """What the success decision was based on."""
        return Evidence(self.num_inliers, self.num_matches, self.iterations,
                        self.ransac_config.max_iterations)

    def to_dict(self) -> dict[str, Any]:
        """A JSON-able summary (what ``register --output`` writes): ``success``,
        ``failure_reason``, ``transform`` (4x4 list, caller's frames), keypoint / match /
        inlier counts, ``inlier_ratio``, ``ransac_iterations``, ``ransac_hit_cap``,
        ``ransac_threshold``, ``preparation`` (each step's point count, the origins),
        ``config`` (the settings), ``ransac`` (its transform), with ICP also ``ransac``'s
        ``fitness`` / ``inlier_rmse`` and ``icp`` (``transform``, ``fitness``,
        ``inlier_rmse``, ``kept``, ``reason``), then ``timing_s``."""
        ev = self.evidence
        out: dict[str, Any] = {
            "success": self.success, "failure_reason": self.failure,
            "transform": np.asarray(self.transform).tolist(),
            "keypoints_src": self.keypoints_src, "keypoints_tgt": self.keypoints_tgt,
            "putative_matches": self.num_matches, "num_inliers": self.num_inliers,
            "inlier_ratio": ev.inlier_ratio, "ransac_iterations": self.iterations,
            "ransac_hit_cap": ev.hit_cap, "ransac_threshold": self.ransac_config.threshold,
            "preparation": {
                "src": dict(self.src.steps), "tgt": dict(self.tgt.steps),
                "origin_src": self.src.origin.tolist(), "origin_tgt": self.tgt.origin.tolist()},
            "config": {"nms_radius": self.config.nms_radius, "beta": self.config.beta,
                       "max_keypoints": self.config.max_keypoints, "seed": self.seed,
                       "ransac_max_iterations": self.ransac_config.max_iterations,
                       **dataclasses.asdict(self.preparation)},
            "ransac": {"transform": np.asarray(self.transform_ransac).tolist()},
        }
        if self.icp is not None:
            o = self.icp
            out["ransac"].update(fitness=o.ransac.fitness, inlier_rmse=o.ransac.inlier_rmse)
            out["icp"] = {"transform": from_local(o.icp.transform, self.src.origin,
                                                  self.tgt.origin).tolist(),
                          "fitness": o.icp.fitness, "inlier_rmse": o.icp.inlier_rmse,
                          "kept": o.kept, "reason": o.reason}
        out["timing_s"] = dict(self.timing_s)
        return out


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


# ------------------------------------------------------------------------------ stages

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
    frame's origin are dropped; :func:`voxel_grid` with ``preparation.voxel_size`` (skipped when it would keep at least
    :data:`ALREADY_VOXELISED_SHARE` of the points: the cloud is already at that spacing); a random
    subset of ``preparation.num_points`` points (in random order, drawn by ``rng``) when there
    are more; then the cast to float32.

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


def extract_features(variables: Any, points: np.ndarray, config: FeatNetConfig) -> Features:
    """3DFeat-Net keypoints and descriptors of one cloud ``points (N, 3)``, metres.

    Returns NumPy :class:`Features` with ``config.max_keypoints`` rows (computed: blocks).
    """
    return to_numpy(jax.block_until_ready(detect_and_describe(variables, points, config=config)))


def estimate(f_src: Features, f_tgt: Features, ransac_config: RansacConfig, key: jax.Array
             ) -> RegistrationResult:
    """Nearest-descriptor matches of every valid source keypoint and RANSAC on them (paper
    Sec. 5.3: no ratio test, 3-point hypotheses). Returns the computed
    :class:`featnet_jax.registration.RegistrationResult` (``transform`` source -> target)."""
    return jax.block_until_ready(register_features(f_src, f_tgt, key, ransac_config))


def matched_keypoints(f_src: Features, f_tgt: Features, result: RegistrationResult,
                      transform: np.ndarray, threshold: float) -> Matches:
    """The putative matches of ``result`` and their inliers under ``transform (4, 4)`` (residual
    below ``threshold`` metres)."""
    m = np.asarray(f_src.mask, bool)
    a = f_src.keypoints[m]
    b = f_tgt.keypoints[np.asarray(result.tgt_idx)[m]]
    resid = np.linalg.norm(a @ transform[:3, :3].T + transform[:3, 3] - b, axis=1)
    return Matches(a, b, resid < threshold)


def registration_failure(f_src: Features, f_tgt: Features, result: RegistrationResult,
                         max_iterations: int = RansacConfig.max_iterations) -> str | None:
    """Why ``result`` is not a usable registration (too few keypoints, no RANSAC model, or
    evidence below the calibrated rule of :func:`featnet_jax.acceptance.rejection_reason`;
    ``max_iterations``: RANSAC's cap), as a message for the user, or None."""
    k_src, k_tgt = int(f_src.num_valid), int(f_tgt.num_valid)
    if min(k_src, k_tgt) < MIN_KEYPOINTS:
        return (f"too few keypoints (source {k_src}, target {k_tgt}; RANSAC needs at least "
                f"{MIN_KEYPOINTS}): check the clouds, or lower --beta / --nms_radius")
    if not bool(result.success):
        return (f"RANSAC found no model ({int(result.num_inliers)} inliers among "
                f"{int(result.num_matches)} matches): the clouds may not overlap")
    return rejection_reason(Evidence(int(result.num_inliers), int(result.num_matches),
                                     int(result.iterations), max_iterations))


def _open3d_pair(src: np.ndarray, tgt: np.ndarray, normal_radius: float):
    """Open3D clouds of ``src`` and ``tgt`` (float64), the target with normals."""
    import open3d as o3d  # lazy: Open3D takes a while to import and only --icp needs it

    s = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(np.asarray(src, np.float64)))
    t = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(np.asarray(tgt, np.float64)))
    t.estimate_normals(o3d.geometry.KDTreeSearchParamHybrid(radius=normal_radius,
                                                            max_nn=ICP_NORMAL_MAX_NN))
    return o3d.pipelines.registration, s, t


def icp_refine(src: np.ndarray, tgt: np.ndarray, T_init: np.ndarray,
               max_distance: float = 1.0, normal_radius: float = ICP_NORMAL_RADIUS) -> IcpResult:
    """Open3D point-to-plane ICP (float64) of ``src (N1, 3)`` onto ``tgt (N2, 3)`` (metres, one
    frame each, best near their origins) from ``T_init (4, 4)``, correspondences within
    ``max_distance`` metres; target normals from neighbours within ``normal_radius`` metres."""
    reg, s, t = _open3d_pair(src, tgt, normal_radius)
    r = reg.registration_icp(s, t, max_distance, np.asarray(T_init, np.float64),
                             reg.TransformationEstimationPointToPlane(),
                             reg.ICPConvergenceCriteria(max_iteration=ICP_MAX_ITERATIONS))
    return IcpResult(np.asarray(r.transformation, np.float64), float(r.fitness),
                     float(r.inlier_rmse))


def icp_fitness(src: np.ndarray, tgt: np.ndarray, T: np.ndarray, max_distance: float = 1.0
                ) -> IcpResult:
    """``T (4, 4)`` scored as :func:`icp_refine` scores its result: the fraction of ``src``
    points within ``max_distance`` metres of ``tgt`` under ``T`` and their RMS distance."""
    reg, s, t = _open3d_pair(src, tgt, ICP_NORMAL_RADIUS)
    r = reg.evaluate_registration(s, t, max_distance, np.asarray(T, np.float64))
    return IcpResult(np.asarray(T, np.float64), float(r.fitness), float(r.inlier_rmse))


def icp_decision(ransac: IcpResult, icp: IcpResult) -> IcpOutcome:
    """Keep ICP's refinement only when it helps: its fitness is not below RANSAC's (both from
    :func:`icp_fitness` / :func:`icp_refine`, same distance) and it moves RANSAC's estimate by
    at most :data:`ICP_MAX_TRANSLATION_CHANGE` m and :data:`ICP_MAX_ROTATION_CHANGE_DEG` deg
    (transforms between local frames)."""
    dt, dr = rte(icp.transform, ransac.transform), rre_deg(icp.transform, ransac.transform)
    if icp.fitness < ransac.fitness:
        return IcpOutcome(ransac, icp, False, f"ICP fitness {icp.fitness:.3f} below RANSAC's "
                          f"{ransac.fitness:.3f}: RANSAC's transform kept")
    if dt > ICP_MAX_TRANSLATION_CHANGE or dr > ICP_MAX_ROTATION_CHANGE_DEG:
        return IcpOutcome(ransac, icp, False, f"ICP moved RANSAC's estimate by {dt:.2f} m, "
                          f"{dr:.2f} deg (limits {ICP_MAX_TRANSLATION_CHANGE:g} m, "
                          f"{ICP_MAX_ROTATION_CHANGE_DEG:g} deg): RANSAC's transform kept")
    return IcpOutcome(ransac, icp, True, f"ICP fitness {icp.fitness:.3f} >= RANSAC's "
                      f"{ransac.fitness:.3f}, moved {dt:.2f} m, {dr:.2f} deg: ICP's transform "
                      f"kept")


# ------------------------------------------------------------------------------ the pipeline

def register(src: np.ndarray, tgt: np.ndarray, variables: Any, config: FeatNetConfig,
             ransac_config: RansacConfig = RansacConfig(), seed: int = 0, icp: bool = False,
             icp_distance: float = 1.0, preparation: Preparation = Preparation()
             ) -> PairRegistration:
    """Register ``src`` into ``tgt``'s frame with 3DFeat-Net keypoints, descriptors and RANSAC.

    Args:
      src, tgt: (N1, 3), (N2, 3) float64 (or float32) points, metres, each in its own frame
        (raw scans, georeferenced clouds: :func:`prepare` makes them like the training clouds).
      variables, config: the network (e.g. :func:`featnet_jax.pretrained.load_default`).
      ransac_config: RANSAC settings (paper: 1 m inlier threshold, at most 10,000 iterations).
      seed: seeds RANSAC (``jax.random.PRNGKey(seed)``) and the random subsets (one generator,
        source first).
      icp: refine a successful RANSAC estimate by point-to-plane ICP (:func:`icp_refine`, local
        frames, float64) with correspondences within ``icp_distance`` metres; kept only when
        :func:`icp_decision` says it helps.
      preparation: :class:`Preparation` (default: VoxelGrid 0.2 m, at most 16,384 points).
    Returns:
      :class:`PairRegistration` (transform in the caller's frames, float64); a failure or an
      untrusted result is reported in it (``success`` False, ``failure``), not raised.
    """
    timing = {}
    t0 = time.perf_counter()
    rng = np.random.default_rng(seed)
    p_src = prepare(src, rng, preparation, "source")
    p_tgt = prepare(tgt, rng, preparation, "target")
    t1 = time.perf_counter()
    f_src = extract_features(variables, p_src.points, config)
    t2 = time.perf_counter()
    f_tgt = extract_features(variables, p_tgt.points, config)
    t3 = time.perf_counter()
    timing["prepare"], timing["features_src"], timing["features_tgt"] = t1 - t0, t2 - t1, t3 - t2
    res = estimate(f_src, f_tgt, ransac_config, jax.random.PRNGKey(seed))
    timing["ransac"] = time.perf_counter() - t3
    T_ransac = np.asarray(res.transform, np.float64)
    matches = matched_keypoints(f_src, f_tgt, res, T_ransac, ransac_config.threshold)
    failure = registration_failure(f_src, f_tgt, res, ransac_config.max_iterations)
    T_local, outcome = T_ransac, None
    if icp and failure is None:
        t4 = time.perf_counter()
        outcome = icp_decision(icp_fitness(p_src.points, p_tgt.points, T_ransac, icp_distance),
                               icp_refine(p_src.points, p_tgt.points, T_ransac, icp_distance))
        if outcome.kept:
            T_local = outcome.icp.transform
        timing["icp"] = time.perf_counter() - t4
    return PairRegistration(
        transform=from_local(T_local, p_src.origin, p_tgt.origin),
        success=failure is None, failure=failure, num_matches=int(res.num_matches),
        num_inliers=int(res.num_inliers), iterations=int(res.iterations),
        features_src=f_src, features_tgt=f_tgt, matches=matches, src=p_src, tgt=p_tgt,
        timing_s=timing, config=config, ransac_config=ransac_config, preparation=preparation,
        seed=seed, transform_ransac=from_local(T_ransac, p_src.origin, p_tgt.origin),
        icp=outcome)


def point_attention(variables: Any, points: np.ndarray, config: FeatNetConfig) -> np.ndarray:
    """Detector attention with every point of ``points (N, 3)`` as a cluster centre (no NMS):
    ``(N,)`` float32, >= 0 (paper Fig. 5)."""
    attention, _ = detect(variables, jnp.asarray(points), config=config)
    return np.asarray(attention, np.float32)
