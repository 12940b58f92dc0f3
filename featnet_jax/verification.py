"""Evidence that sees aliasing: checks of a RANSAC registration beyond its inlier count (issue 26).

A repeated structure (columns, racking, parking bays, facades, tree trunks) lets RANSAC agree on
a wrong transform with many inliers: one period of the repetition away from the truth. The
inlier count against the pair's chance consensus (:mod:`featnet_jax.acceptance`) cannot see it.
:func:`verify` measures, on one registration, what can:

- **the best distinct mode**: RANSAC again on the putative matches that the best model does not
  explain (residual above :data:`DISTINCT_RESIDUAL` metres under it), so that a second mode of
  the consensus (a repetition) shows as a second large inlier count;
- **the spread of the inliers**: the spatial extent of the best model's inlier keypoints (one
  row of columns against the whole cloud), as the minor axis of their horizontal spread, metres;
- **the dense clouds**: a short point-to-plane ICP (Open3D, :func:`featnet_jax.refinement.icp_refine`)
  of the prepared clouds from RANSAC's estimate; the share of source points within
  :data:`FITNESS_DISTANCE` of the target before and after, and how far ICP moved the estimate
  (RANSAC and the dense clouds agree when it barely moves);
- **the keypoints under ICP's transform**: how many putative matches ICP's transform explains,
  so that ICP's answer, when it moved far, is judged by the same keypoint evidence;
- **free space**, when both clouds' viewpoints are known (:mod:`featnet_jax.free_space`): the
  share of each cloud that the answer (refined by the dense check's ICP) puts in space the other
  sensor saw through, and the same under the best distinct mode's transform.

The rule that combines them is calibrated on data (:mod:`featnet_jax.acceptance`,
``benchmarks/trust_calibration.py``). Everything here is NumPy / Open3D on the host except the
RANSAC of the distinct mode (:func:`featnet_jax.registration.ransac`, jitted; the same shapes as
the pair's RANSAC, so one compilation).
"""
from __future__ import annotations

import time
from typing import NamedTuple

import jax
import numpy as np

from featnet_jax.config import RansacConfig
from featnet_jax.features import Features
from featnet_jax.free_space import free_space_check
from featnet_jax.geometry import rre_deg, rte
from featnet_jax.refinement import IcpResult, icp_check
from featnet_jax.registration import ransac

#: A putative match counts for the best distinct mode only if the best model's residual on it
#: exceeds this (metres): twice the inlier threshold, so that the distinct mode is not the best
#: model's own fringe.
DISTINCT_RESIDUAL = 2.0
#: Stream folded into the pair's RANSAC key for the distinct mode's RANSAC.
_DISTINCT_STREAM = 2
#: Distance (metres) within which a source point counts as explained by the target in the dense
#: check, and ICP's correspondence distance: the RANSAC inlier threshold.
FITNESS_DISTANCE = 1.0
#: ICP iterations of the dense check (Open3D point-to-plane; converges in fewer from a correct
#: estimate).
CHECK_ICP_ITERATIONS = 30


class Verification(NamedTuple):
    """The checks of one registration (:func:`verify`), all in the clouds' local frames.

    Attributes:
      second_inliers: inliers of the best distinct mode (RANSAC on the matches whose residual
        under the best model exceeds :data:`DISTINCT_RESIDUAL`), counted among those matches.
      second_transform: (4, 4) float64, that mode's transform.
      inlier_spread: metres, the minor-axis standard deviation of the best model's inlier source
        keypoints in x-y (0 with fewer than 3 inliers).
      keypoint_spread: metres, the same of all valid source keypoints (the scene's own width:
        a corridor is narrow whatever the answer).
      fitness_ransac: share of source points within :data:`FITNESS_DISTANCE` of the target under
        RANSAC's transform.
      fitness_icp: the same under ICP's transform.
      rmse_ransac, rmse_icp: metres, the inlier RMSE of the two.
      icp_transform: (4, 4) float64, the dense check's ICP from RANSAC's estimate.
      icp_shift_m, icp_shift_deg: how far ICP moved RANSAC's estimate (metres, degrees).
      icp_inliers: putative matches within the RANSAC threshold under ICP's transform.
      timing_s: seconds of ``distinct_mode``, ``dense_check`` (and ``free_space``).
      free_space_icp: :func:`featnet_jax.free_space.free_space_check`'s ``violation`` under
        ``icp_transform``; NaN when a viewpoint is unknown.
      free_space_second: the same under ``second_transform``.
    """

    second_inliers: int
    second_transform: np.ndarray
    inlier_spread: float
    keypoint_spread: float
    fitness_ransac: float
    fitness_icp: float
    rmse_ransac: float
    rmse_icp: float
    icp_transform: np.ndarray
    icp_shift_m: float
    icp_shift_deg: float
    icp_inliers: int
    timing_s: dict
    free_space_icp: float = float("nan")
    free_space_second: float = float("nan")

    def to_dict(self) -> dict:
        """JSON-able fields (transforms as nested lists)."""
        out = self._asdict()
        out["second_transform"] = np.asarray(self.second_transform).tolist()
        out["icp_transform"] = np.asarray(self.icp_transform).tolist()
        out["timing_s"] = dict(self.timing_s)
        return out


def matched_pairs(f_src: Features, f_tgt: Features, tgt_idx: np.ndarray
                  ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The putative matches of a registration with static shapes: ``(src (M, 3), dst (M, 3),
    valid (M,) bool)`` float32, row ``i`` source keypoint ``i`` and its nearest-descriptor target
    keypoint ``tgt_idx[i]``; ``valid``: a valid source keypoint and a target with keypoints."""
    src = np.asarray(f_src.keypoints, np.float32)
    dst = np.asarray(f_tgt.keypoints, np.float32)[np.asarray(tgt_idx)]
    valid = np.asarray(f_src.mask, bool) & bool(np.any(f_tgt.mask))
    return src, dst, valid


def residuals(src: np.ndarray, dst: np.ndarray, T: np.ndarray) -> np.ndarray:
    """``|T src_i - dst_i|`` for ``src, dst (M, 3)``, ``T (4, 4)``: ``(M,)`` float64 metres."""
    T = np.asarray(T, np.float64)
    return np.linalg.norm(np.asarray(src, np.float64) @ T[:3, :3].T + T[:3, 3] - dst, axis=1)


def inlier_spread(points: np.ndarray) -> float:
    """Minor-axis standard deviation (metres) of ``points (K, 3)`` in x-y: near 0 for one row
    of columns, several metres for inliers over the whole cloud; 0 for fewer than 3 points."""
    if len(points) < 3:
        return 0.0
    xy = np.asarray(points, np.float64)[:, :2]
    cov = np.cov(xy.T)
    return float(np.sqrt(max(np.linalg.eigvalsh(cov)[0], 0.0)))


def distinct_mode(src: np.ndarray, dst: np.ndarray, valid: np.ndarray, T_best: np.ndarray,
                  key: jax.Array, config: RansacConfig = RansacConfig()
                  ) -> tuple[int, np.ndarray]:
    """The best distinct mode of the consensus: RANSAC (``config``, key folded from ``key``) on
    the valid matches whose residual under ``T_best (4, 4)`` exceeds :data:`DISTINCT_RESIDUAL`
    metres. Returns ``(inliers among them, transform (4, 4) float64)``; ``(0, identity)`` with
    fewer than 3 such matches."""
    rest = valid & (residuals(src, dst, T_best) > DISTINCT_RESIDUAL)
    if int(rest.sum()) < 3:
        return 0, np.eye(4)
    r = ransac(src, dst, jax.random.fold_in(key, _DISTINCT_STREAM), rest, config)
    return int(r.num_inliers), np.asarray(r.transform, np.float64)


def verify(f_src: Features, f_tgt: Features, tgt_idx: np.ndarray, T_ransac: np.ndarray,
           points_src: np.ndarray, points_tgt: np.ndarray, key: jax.Array,
           config: RansacConfig = RansacConfig(),
           icp_init: tuple[IcpResult, IcpResult] | None = None,
           viewpoints: tuple[np.ndarray | None, np.ndarray | None] | None = None
           ) -> Verification:
    """The checks of one registration (see the module docstring).

    Args:
      f_src, f_tgt: NumPy :class:`Features` of the two clouds (local frames).
      tgt_idx: (M_src,) int, the target keypoint matched to each source keypoint
        (:class:`featnet_jax.registration.RegistrationResult`'s ``tgt_idx``).
      T_ransac: (4, 4) RANSAC's transform, source -> target local frame.
      points_src, points_tgt: (N1, 3), (N2, 3) the prepared clouds, metres (local frames).
      key: the pair's RANSAC key.
      config: the pair's RANSAC settings (threshold, cap).
      icp_init: ``(before, after)`` of a dense check already made
        (:func:`featnet_jax.refinement.icp_check` from RANSAC's estimate with
        :data:`FITNESS_DISTANCE`), reused instead of running ICP again.
      viewpoints: ``(source, target)`` sensor positions (3,) in the clouds' local frames, or
        None (either None: no free-space check).
    Returns:
      :class:`Verification`.
    """
    T_ransac = np.asarray(T_ransac, np.float64)
    t0 = time.perf_counter()
    src, dst, valid = matched_pairs(f_src, f_tgt, tgt_idx)
    res = residuals(src, dst, T_ransac)
    inl = valid & (res < config.threshold)
    second, T2 = distinct_mode(src, dst, valid, T_ransac, key, config)
    spread = inlier_spread(src[inl])
    scene_spread = inlier_spread(src[valid])
    t1 = time.perf_counter()
    if icp_init is None:
        before, after = icp_check(points_src, points_tgt, T_ransac, FITNESS_DISTANCE,
                                  max_iterations=CHECK_ICP_ITERATIONS)
    else:
        before, after = icp_init
    T_icp = after.transform
    icp_inl = int(np.sum(valid & (residuals(src, dst, T_icp) < config.threshold)))
    t2 = time.perf_counter()
    timing = {"distinct_mode": t1 - t0, "dense_check": t2 - t1}
    fs_icp = fs_second = float("nan")
    vs, vt = viewpoints if viewpoints is not None else (None, None)
    if vs is not None and vt is not None:
        fs_icp = free_space_check(points_src, vs, points_tgt, vt, T_icp).violation
        fs_second = free_space_check(points_src, vs, points_tgt, vt, T2).violation
        timing["free_space"] = time.perf_counter() - t2
    return Verification(
        second_inliers=second, second_transform=T2, inlier_spread=spread,
        keypoint_spread=scene_spread,
        fitness_ransac=before.fitness, fitness_icp=after.fitness,
        rmse_ransac=before.inlier_rmse, rmse_icp=after.inlier_rmse,
        icp_transform=T_icp, icp_shift_m=rte(T_icp, T_ransac),
        icp_shift_deg=rre_deg(T_icp, T_ransac), icp_inliers=icp_inl,
        timing_s=timing, free_space_icp=fs_icp, free_space_second=fs_second)
