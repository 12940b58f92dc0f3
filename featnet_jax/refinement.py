"""ICP refinement of a RANSAC estimate (Open3D point-to-plane, float64), kept only when it
helps: the optional last stage of :func:`featnet_jax.pipeline.register` (``register --icp``).

:func:`icp_refine` refines a transform, :func:`icp_fitness` scores one the same way, and
:func:`icp_decision` keeps ICP's result only when its fitness is not below RANSAC's and it moved
RANSAC's estimate by at most :data:`ICP_MAX_TRANSLATION_CHANGE` m and
:data:`ICP_MAX_ROTATION_CHANGE_DEG` deg.
"""
from __future__ import annotations

from typing import NamedTuple

import numpy as np

from featnet_jax.geometry import rre_deg, rte

#: ICP's default correspondence distance (and that of its scoring), metres.
ICP_MAX_DISTANCE = 1.0
#: Open3D ICP: iteration cap, and the radius (metres) and neighbour cap of the target normals.
ICP_MAX_ITERATIONS = 50
ICP_NORMAL_RADIUS = 1.0
ICP_NORMAL_MAX_NN = 50
#: ICP's refinement is kept only if it moves RANSAC's estimate by at most this much (metres,
#: degrees): an estimate the calibrated rule accepts is within the paper's success bounds
#: (2 m, 5 deg) of the truth, so a refinement moving further has wandered off.
ICP_MAX_TRANSLATION_CHANGE = 2.0
ICP_MAX_ROTATION_CHANGE_DEG = 5.0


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


def _open3d_pair(src: np.ndarray, tgt: np.ndarray, normal_radius: float):
    """Open3D clouds of ``src`` and ``tgt`` (float64), the target with normals."""
    import open3d as o3d  # lazy: Open3D takes a while to import and only --icp needs it

    s = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(np.asarray(src, np.float64)))
    t = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(np.asarray(tgt, np.float64)))
    t.estimate_normals(o3d.geometry.KDTreeSearchParamHybrid(radius=normal_radius,
                                                            max_nn=ICP_NORMAL_MAX_NN))
    return o3d.pipelines.registration, s, t


def icp_refine(src: np.ndarray, tgt: np.ndarray, T_init: np.ndarray,
               max_distance: float = ICP_MAX_DISTANCE, normal_radius: float = ICP_NORMAL_RADIUS,
               max_iterations: int = ICP_MAX_ITERATIONS) -> IcpResult:
    """Open3D point-to-plane ICP (float64) of ``src (N1, 3)`` onto ``tgt (N2, 3)`` (metres, one
    frame each, best near their origins) from ``T_init (4, 4)``, correspondences within
    ``max_distance`` metres, at most ``max_iterations``; target normals from neighbours within
    ``normal_radius`` metres."""
    return icp_check(src, tgt, T_init, max_distance, normal_radius, max_iterations)[1]


def icp_check(src: np.ndarray, tgt: np.ndarray, T_init: np.ndarray,
              max_distance: float = ICP_MAX_DISTANCE, normal_radius: float = ICP_NORMAL_RADIUS,
              max_iterations: int = ICP_MAX_ITERATIONS) -> tuple[IcpResult, IcpResult]:
    """``T_init`` scored as :func:`icp_fitness` does and refined as :func:`icp_refine` does,
    with the Open3D clouds and target normals built once: ``(before, after)``."""
    reg, s, t = _open3d_pair(src, tgt, normal_radius)
    T_init = np.asarray(T_init, np.float64)
    b = reg.evaluate_registration(s, t, max_distance, T_init)
    r = reg.registration_icp(s, t, max_distance, T_init,
                             reg.TransformationEstimationPointToPlane(),
                             reg.ICPConvergenceCriteria(max_iteration=max_iterations))
    return (IcpResult(T_init, float(b.fitness), float(b.inlier_rmse)),
            IcpResult(np.asarray(r.transformation, np.float64), float(r.fitness),
                      float(r.inlier_rmse)))


def icp_fitness(src: np.ndarray, tgt: np.ndarray, T: np.ndarray,
                max_distance: float = ICP_MAX_DISTANCE) -> IcpResult:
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
