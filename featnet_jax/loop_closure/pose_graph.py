"""Pose graph optimisation with GTSAM: odometry edges, loop edges under a robust kernel.

Conventions:

* Poses ``P (N, 4, 4)`` float64: scan (sensor) frame -> world, metres.
* An :class:`Edge` ``(i, j, transform, sigmas, kind)`` measures ``transform = inv(P_i) @ P_j``
  (4, 4): it maps scan ``j``'s points into scan ``i``'s frame, GTSAM's
  ``BetweenFactorPose3(i, j, transform)`` (``P_i.between(P_j)``).
* ``sigmas (6,)``: the standard deviations of the edge's error in GTSAM's Pose3 tangent order,
  **rotation first**: ``(rx, ry, rz)`` radians about the scan-``i``-side axes, then ``(tx, ty,
  tz)`` metres (``gtsam.Pose3.Logmap`` of a pure translation is ``[0, 0, 0, tx, ty, tz]``; a
  g2o file, translation first, is converted by ``gtsam.writeG2o``/``readG2o``).

:func:`optimise` puts a tight prior on pose 0 (the first scan stays where it is), a Gaussian
``BetweenFactorPose3`` on every odometry edge and one under a robust kernel
(``gtsam.noiseModel.Robust``, Cauchy or Huber M-estimator on the whitened error norm) on every
loop edge: a second line of defence behind the loop verification, so that a wrong loop edge that
got through is down-weighted instead of bending the whole trajectory. Levenberg-Marquardt solves
it (under Cauchy after a Huber pass: Cauchy alone stays at drifted odometry, see
:func:`optimise`); :class:`GraphResult` reports each loop edge's whitened residual and robust
weight afterwards. The kernel works on whitened residuals, so the sigmas must be honest: odometry
sigmas far tighter than the drift make every loop edge look wrong (all weights ~0).
"""
from __future__ import annotations

import os
from pathlib import Path
from typing import NamedTuple, Sequence

import numpy as np

#: Odometry drift defaults of :func:`odometry_edges`: translation sigma 2 % of the step, rotation
#: sigma 0.02 deg per metre travelled (typical scan-matching Lidar odometry drifts 0.5-2 %).
DRIFT_PER_M = 0.02
YAW_DRIFT_DEG_PER_M = 0.02
#: Smallest sigmas of an odometry edge, rotation (rad x y z) then translation (m x y z): the
#: scan matcher's own noise, also for a scan that has not moved.
FLOOR_SIGMAS = (0.002, 0.002, 0.002, 0.02, 0.02, 0.02)
#: Sigmas of the prior that pins pose 0 (rotation rad, then translation m).
PRIOR_SIGMAS = (1e-6,) * 6
ROBUST_KERNELS = ("cauchy", "huber", "none")
EDGE_KINDS = ("odometry", "loop")


class Edge(NamedTuple):
    """A relative-pose measurement between scans ``i`` and ``j``.

    Attributes:
      i, j: scan indices.
      transform: (4, 4) float64, maps scan ``j``'s points into scan ``i``'s frame (the measured
        ``inv(P_i) @ P_j``), metres.
      sigmas: (6,) float64 standard deviations, rotation (rad; x, y, z) then translation (m;
        x, y, z): GTSAM's Pose3 tangent order.
      kind: ``"odometry"`` (Gaussian) or ``"loop"`` (under the robust kernel).
    """

    i: int
    j: int
    transform: np.ndarray
    sigmas: np.ndarray
    kind: str


class GraphResult(NamedTuple):
    """The outcome of :func:`optimise`.

    Attributes:
      poses: (N, 4, 4) float64 optimised poses, sensor -> world, metres.
      initial_error, final_error: the graph's error ``0.5 * sum of squared whitened residuals``
        (robust loss for loop edges) at the initial and optimised poses. Under Cauchy the final
        error can exceed the initial: at odometry that drifted by many of its sigmas, refusing
        every loop edge costs less than closing the loop (Cauchy's loss saturates); the Huber
        warm start of :func:`optimise` finds the closed solution all the same. Such a result
        says the odometry sigmas are too tight for the drift.
      iterations: Levenberg-Marquardt iterations.
      loop_index: (L,) int, the position of each loop edge in the ``edges`` given.
      loop_residual: (L,) float64, each loop edge's whitened residual norm at the optimised poses
        (``||Logmap(measured^-1 inv(P_i) P_j) / sigmas||``; ~sqrt(6) for an edge that fits its
        sigmas, large for an edge the graph refused).
      loop_weight: (L,) float64 in (0, 1], the robust kernel's weight at that residual (1 with
        ``robust="none"``): small for loop edges the kernel down-weighted.
    """

    poses: np.ndarray
    initial_error: float
    final_error: float
    iterations: int
    loop_index: np.ndarray
    loop_residual: np.ndarray
    loop_weight: np.ndarray


def _nearest_rotation(R: np.ndarray) -> np.ndarray:
    u, _, vt = np.linalg.svd(R)
    return u @ np.diag([1.0, 1.0, np.sign(np.linalg.det(u @ vt))]) @ vt


def _pose3(T: np.ndarray):
    """(4, 4) rigid transform -> ``gtsam.Pose3`` (rotation re-orthonormalised)."""
    import gtsam
    T = np.asarray(T, dtype=np.float64)
    return gtsam.Pose3(gtsam.Rot3(_nearest_rotation(T[:3, :3])), T[:3, 3].copy())


def _rigid_inverse(T: np.ndarray) -> np.ndarray:
    out = np.eye(4)
    out[:3, :3] = T[:3, :3].T
    out[:3, 3] = -T[:3, :3].T @ T[:3, 3]
    return out


def odometry_edges(poses: np.ndarray, drift_per_m: float = DRIFT_PER_M,
                   yaw_drift_deg_per_m: float = YAW_DRIFT_DEG_PER_M,
                   floor_sigmas: Sequence[float] = FLOOR_SIGMAS) -> list[Edge]:
    """Edges between consecutive scans of an odometry trajectory.

    Edge ``k`` joins scans ``k`` and ``k + 1`` with ``transform = inv(P_k) @ P_{k+1}``; its
    sigmas grow with the step length ``s`` (metres, the translation's norm): translation
    ``max(floor, drift_per_m * s)``, rotation ``max(floor, radians(yaw_drift_deg_per_m) * s)``,
    per axis.

    Args:
      poses: (N, 4, 4) float64, sensor -> world, metres (e.g. scan-to-scan registration chained).
      drift_per_m: translation sigma per metre of step (0.02: 2 %).
      yaw_drift_deg_per_m: rotation sigma, degrees per metre of step (all three axes).
      floor_sigmas: (6,) smallest sigmas, rotation (rad) then translation (m).
    Returns:
      N - 1 edges of kind ``"odometry"``.
    """
    poses = np.asarray(poses, dtype=np.float64)
    if poses.ndim != 3 or poses.shape[1:] != (4, 4):
        raise ValueError(f"odometry_edges: poses must be (N, 4, 4), got shape {poses.shape}")
    floor = np.asarray(floor_sigmas, dtype=np.float64).reshape(-1)
    if floor.shape != (6,) or not (floor > 0).all():
        raise ValueError(f"odometry_edges: floor_sigmas must be 6 positive numbers (rotation rad, "
                         f"then translation m), got {floor.tolist()}")
    edges = []
    for k in range(len(poses) - 1):
        T = _rigid_inverse(poses[k]) @ poses[k + 1]
        step = float(np.linalg.norm(T[:3, 3]))
        growth = np.r_[np.full(3, np.radians(yaw_drift_deg_per_m) * step),
                       np.full(3, drift_per_m * step)]
        edges.append(Edge(k, k + 1, T, np.maximum(floor, growth), "odometry"))
    return edges


def _check_edge(e: Edge, n: int, k: int) -> np.ndarray:
    """The edge's sigmas (6,) after checking indices, kind, transform and sigmas."""
    if not (0 <= e.i < n and 0 <= e.j < n) or e.i == e.j:
        raise ValueError(f"edge {k}: scans ({e.i}, {e.j}) must be two different indices in "
                         f"0..{n - 1}")
    if e.kind not in EDGE_KINDS:
        raise ValueError(f"edge {k}: kind '{e.kind}', expected one of {EDGE_KINDS}")
    T = np.asarray(e.transform, dtype=np.float64)
    if T.shape != (4, 4) or not np.isfinite(T).all():
        raise ValueError(f"edge {k} ({e.i}, {e.j}): transform must be a finite (4, 4) matrix")
    s = np.asarray(e.sigmas, dtype=np.float64).reshape(-1)
    if s.shape != (6,) or not (np.isfinite(s).all() and (s > 0).all()):
        raise ValueError(f"edge {k} ({e.i}, {e.j}): sigmas must be 6 positive numbers (rotation "
                         f"rad x y z, then translation m x y z), got {s.tolist()}")
    return s


def _m_estimator(robust: str, scale: float):
    import gtsam
    if robust not in ROBUST_KERNELS:
        raise ValueError(f"robust kernel '{robust}', expected one of {ROBUST_KERNELS}")
    if robust == "none":
        return None
    if not scale > 0:
        raise ValueError(f"robust_scale must be > 0 (whitened units), got {scale}")
    if robust == "cauchy":
        return gtsam.noiseModel.mEstimator.Cauchy.Create(scale)
    return gtsam.noiseModel.mEstimator.Huber.Create(scale)


def _values(poses: np.ndarray):
    import gtsam
    values = gtsam.Values()
    for k, T in enumerate(poses):
        values.insert(k, _pose3(T))
    return values


def _graph(initial: np.ndarray, edges: Sequence[Edge], mest) -> tuple[object, list]:
    """The factor graph: the prior on pose 0, a BetweenFactorPose3 per edge (loop edges under
    ``mest`` when not None); and ``(position in edges, factor, sigmas)`` of the loop edges."""
    import gtsam
    graph = gtsam.NonlinearFactorGraph()
    graph.add(gtsam.PriorFactorPose3(0, _pose3(initial[0]),
                                     gtsam.noiseModel.Diagonal.Sigmas(np.asarray(PRIOR_SIGMAS))))
    loops = []
    for k, e in enumerate(edges):
        sigmas = _check_edge(e, len(initial), k)
        noise = gtsam.noiseModel.Diagonal.Sigmas(sigmas)
        if e.kind == "loop" and mest is not None:
            noise = gtsam.noiseModel.Robust.Create(mest, noise)
        factor = gtsam.BetweenFactorPose3(int(e.i), int(e.j), _pose3(e.transform), noise)
        graph.add(factor)
        if e.kind == "loop":
            loops.append((k, factor, sigmas))
    return graph, loops


def _levenberg_marquardt(graph, values, max_iterations: int):
    """``(optimised Values, iterations)`` of GTSAM's Levenberg-Marquardt from ``values``."""
    import gtsam
    params = gtsam.LevenbergMarquardtParams()
    params.setMaxIterations(int(max_iterations))
    optimizer = gtsam.LevenbergMarquardtOptimizer(graph, values, params)
    return optimizer.optimize(), int(optimizer.iterations())


def optimise(initial: np.ndarray, edges: Sequence[Edge], robust: str = "cauchy",
             robust_scale: float = 1.0, max_iterations: int = 100,
             huber_warm_start: bool = True) -> GraphResult:
    """Optimise a pose graph (GTSAM, Levenberg-Marquardt).

    Cauchy's cost is not convex: from odometry that drifted by many of its own sigmas, a
    *correct* loop edge starts at a whitened residual of hundreds, where Cauchy's weight is
    ~0, and Levenberg-Marquardt stays at the drifted trajectory (a local minimum). With
    ``huber_warm_start`` (the default) ``robust="cauchy"`` therefore first solves the graph
    under Huber's kernel (same scale; convex: it closes loops however far the odometry drifted,
    while a wrong edge pulls with a bounded force), then under Cauchy from that solution, which
    removes what is left of a wrong edge's pull.

    Args:
      initial: (N, 4, 4) float64 initial poses, sensor -> world, metres (the odometry); pose 0
        is held by a tight prior (:data:`PRIOR_SIGMAS`).
      edges: odometry edges (Gaussian) and loop edges (under ``robust``).
      robust: ``"cauchy"``, ``"huber"`` or ``"none"``: the M-estimator on loop edges' whitened
        error norm.
      robust_scale: the kernel's scale ``k``, in whitened units (sigmas): Cauchy's weight is
        ``1 / (1 + (r / k)^2)``, Huber's ``min(1, k / r)``.
      max_iterations: Levenberg-Marquardt's iteration limit (per pass).
      huber_warm_start: ``robust="cauchy"`` only: a Huber pass first (see above).
    Returns:
      :class:`GraphResult` (errors of the graph under ``robust``; iterations of both passes).
    Raises:
      ValueError: poses not (N, 4, 4), an edge with bad indices / kind / transform / sigmas, an
        unknown kernel.
    """
    initial = np.asarray(initial, dtype=np.float64)
    if initial.ndim != 3 or initial.shape[1:] != (4, 4) or not len(initial):
        raise ValueError(f"optimise: initial must be (N, 4, 4) with N >= 1, got shape "
                         f"{initial.shape}")
    mest = _m_estimator(robust, robust_scale)
    graph, loops = _graph(initial, edges, mest)
    values = _values(initial)
    start, iterations = values, 0
    if robust == "cauchy" and huber_warm_start and loops:
        warm, _ = _graph(initial, edges, _m_estimator("huber", robust_scale))
        start, iterations = _levenberg_marquardt(warm, values, max_iterations)
    result, more = _levenberg_marquardt(graph, start, max_iterations)
    poses = np.stack([result.atPose3(k).matrix() for k in range(len(initial))])
    residual = np.array([float(np.linalg.norm(f.unwhitenedError(result) / s))
                         for _, f, s in loops])
    weight = np.array([1.0 if mest is None else float(mest.weight(r)) for r in residual])
    return GraphResult(poses, float(graph.error(values)), float(graph.error(result)),
                       iterations + more, np.array([k for k, _, _ in loops], dtype=int),
                       residual.reshape(-1), weight.reshape(-1))


def write_g2o(path: str | os.PathLike, poses: np.ndarray, edges: Sequence[Edge]) -> None:
    """Write the pose graph as a g2o file (``gtsam.writeG2o``: ``VERTEX_SE3:QUAT`` per pose,
    ``EDGE_SE3:QUAT`` per edge with its information matrix ``diag(1 / sigmas^2)``; parents made).

    g2o holds neither the prior on pose 0 nor the robust kernel (``gtsam.readG2o`` takes a
    kernel as an argument); every edge is written with its Gaussian sigmas.

    Args:
      path: the ``.g2o`` file. poses: (N, 4, 4) float64, sensor -> world, metres.
      edges: the graph's edges (:class:`Edge`, sigmas rotation first).
    """
    import gtsam
    poses = np.asarray(poses, dtype=np.float64)
    if poses.ndim != 3 or poses.shape[1:] != (4, 4):
        raise ValueError(f"write_g2o: poses must be (N, 4, 4), got shape {poses.shape}")
    graph = gtsam.NonlinearFactorGraph()
    for k, e in enumerate(edges):
        sigmas = _check_edge(e, len(poses), k)
        graph.add(gtsam.BetweenFactorPose3(int(e.i), int(e.j), _pose3(e.transform),
                                           gtsam.noiseModel.Diagonal.Sigmas(sigmas)))
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    gtsam.writeG2o(graph, _values(poses), os.fspath(path))
