"""ICP refinement of a RANSAC estimate (Open3D point-to-plane, float64): the dense check of
:mod:`featnet_jax.verification` and the answer of ``register --icp``.

:func:`icp_refine` refines a transform, :func:`icp_fitness` scores one the same way, and
:func:`icp_check` does both with the clouds built once. Which of RANSAC's and ICP's transforms
``register --icp`` answers with, and whether it is trusted, is decided by
:func:`featnet_jax.pipeline.decide` with the evidence of :mod:`featnet_jax.acceptance` (no
fixed limit on how far ICP may move).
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
    """ICP's refinement against RANSAC's estimate, both scored alike.

    Attributes:
      ransac: RANSAC's transform with its fitness and inlier RMSE (local frame).
      icp: ICP's transform with its fitness and inlier RMSE (local frame).
      kept: ICP's transform is the answer.
      reason: why it was kept or not (:func:`featnet_jax.pipeline.decide`).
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
