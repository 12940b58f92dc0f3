"""Trajectory metrics with evo (APE, RPE), an edge's error, and a top-view plot.

* :func:`trajectory_errors`: evo's absolute pose error (translation part, metres) after an
  optional SE(3) Umeyama alignment (rotation and translation, no scale), and its relative pose
  error over ``rpe_delta_m`` metres travelled (translation metres, rotation degrees);
* :func:`edge_error`: one relative-pose edge against the ground truth (the registration
  protocol's RTE / RRE, :mod:`featnet_jax.geometry`);
* :func:`plot_trajectories`: PNG, top view (x, y), loop edges as thin lines.

Poses are ``(N, 4, 4)`` float64, sensor -> world, metres, as everywhere in
:mod:`featnet_jax.loop_closure`. evo is imported lazily (its metrics cost ~0.6 s) and its
logging is silenced while it runs.
"""
from __future__ import annotations

import contextlib
import copy
import io
import logging
import os
from typing import Iterator, Mapping, Sequence

import numpy as np

from featnet_jax.geometry import rre_deg, rte

#: RPE pairs whose travelled distance is within this fraction of ``rpe_delta_m`` (evo's
#: ``rel_delta_tol``).
RPE_DELTA_TOLERANCE = 0.1
#: Line widths of the plot: trajectories, loop edges.
TRAJECTORY_LINE_WIDTH = 1.6
LOOP_LINE_WIDTH = 0.6


@contextlib.contextmanager
def _quiet() -> Iterator[None]:
    """Silence evo's loggers (``evo.*``) and anything it prints while the block runs."""
    log = logging.getLogger("evo")
    level = log.level
    log.setLevel(logging.CRITICAL)
    try:
        with contextlib.redirect_stdout(io.StringIO()):
            yield
    finally:
        log.setLevel(level)


def _check_poses(poses: np.ndarray, name: str) -> np.ndarray:
    p = np.asarray(poses, dtype=np.float64)
    if p.ndim != 3 or p.shape[1:] != (4, 4):
        raise ValueError(f"{name} must be (N, 4, 4) poses, got shape {p.shape}")
    if not np.isfinite(p).all():
        raise ValueError(f"{name} holds NaN/Inf values")
    return p


def _evo_trajectory(poses: np.ndarray, stamps: np.ndarray):
    from evo.core.trajectory import PoseTrajectory3D
    return PoseTrajectory3D(poses_se3=[p.copy() for p in poses], timestamps=stamps.copy())


def trajectory_errors(estimate: np.ndarray, reference: np.ndarray, stamps: np.ndarray,
                      align: bool = True, rpe_delta_m: float = 10.0) -> dict:
    """Absolute and relative trajectory errors of ``estimate`` against ``reference`` (evo).

    APE: evo's ``APE(PoseRelation.translation_part)``, the distance between corresponding
    positions. With ``align``, ``estimate`` is first moved by the SE(3) transform that best fits
    its positions onto the reference's (Umeyama, evo's ``align(correct_scale=False)``: rotation
    and translation, no scale); without it the trajectories are compared in their own frames
    (both should start at the same pose then, e.g. the identity).

    RPE: evo's ``RPE`` with ``delta_unit=Unit.meters``, ``all_pairs=False``, pairs chosen on the
    reference (``pairs_from_reference``): from each pose, the first pose ``rpe_delta_m`` metres
    of path further on (within :data:`RPE_DELTA_TOLERANCE`), consecutive pairs not overlapping;
    the error of ``inv(ref_i^-1 ref_j) est_i^-1 est_j``, its translation (metres) and its rotation
    angle (degrees). RPE does not depend on the alignment. NaN (with ``rpe_pairs`` 0) when the
    reference travels less than ``rpe_delta_m``.

    Args:
      estimate, reference: (N, 4, 4) float64, sensor -> world, metres; pose ``k`` of both at
        ``stamps[k]``.
      stamps: (N,) float64 seconds (or frame indices).
      align: SE(3) alignment before the APE (see above).
      rpe_delta_m: RPE distance, metres of path travelled.
    Returns:
      ``{"ape_rmse_m", "ape_mean_m", "ape_median_m", "ape_max_m", "rpe_trans_rmse_m",
      "rpe_rot_rmse_deg": float, "rpe_pairs": int, "aligned": bool}``.
    Raises:
      ValueError: shapes that are not (N, 4, 4) / (N,), different N, NaN/Inf, fewer than 2 poses
        or a non-positive ``rpe_delta_m``.
    """
    est = _check_poses(estimate, "estimate")
    ref = _check_poses(reference, "reference")
    stamps = np.asarray(stamps, dtype=np.float64).reshape(-1)
    if not (len(est) == len(ref) == len(stamps)):
        raise ValueError(f"trajectory_errors: {len(est)} estimated poses, {len(ref)} reference "
                         f"poses and {len(stamps)} stamps; they must correspond one to one")
    if len(est) < 2:
        raise ValueError("trajectory_errors needs at least 2 poses")
    if not rpe_delta_m > 0:
        raise ValueError(f"rpe_delta_m must be > 0 metres, got {rpe_delta_m}")
    from evo import EvoException
    from evo.core import metrics
    from evo.core.units import Unit

    with _quiet():
        traj_ref = _evo_trajectory(ref, stamps)
        traj_est = _evo_trajectory(est, stamps)
        aligned = copy.deepcopy(traj_est)
        if align:
            try:
                aligned.align(traj_ref, correct_scale=False)
            except EvoException as e:
                raise ValueError(f"trajectory_errors: SE(3) alignment failed ({e}); pass "
                                 "align=False for a trajectory whose positions do not fix one "
                                 "(all on one straight line, or at one place)") from None
        ape = metrics.APE(metrics.PoseRelation.translation_part)
        ape.process_data((traj_ref, aligned))
        stats = ape.get_all_statistics()
        out = {"ape_rmse_m": float(stats["rmse"]), "ape_mean_m": float(stats["mean"]),
               "ape_median_m": float(stats["median"]), "ape_max_m": float(stats["max"])}
        rpe = {}
        for key, relation in (("rpe_trans_rmse_m", metrics.PoseRelation.translation_part),
                              ("rpe_rot_rmse_deg", metrics.PoseRelation.rotation_angle_deg)):
            m = metrics.RPE(relation, delta=rpe_delta_m, delta_unit=Unit.meters,
                            rel_delta_tol=RPE_DELTA_TOLERANCE, all_pairs=False,
                            pairs_from_reference=True)
            try:
                m.process_data((traj_ref, traj_est))
                rpe[key] = (float(m.get_statistic(metrics.StatisticsType.rmse)), len(m.error))
            except EvoException:   # no pair rpe_delta_m apart
                rpe[key] = (float("nan"), 0)
    out["rpe_trans_rmse_m"] = rpe["rpe_trans_rmse_m"][0]
    out["rpe_rot_rmse_deg"] = rpe["rpe_rot_rmse_deg"][0]
    out["rpe_pairs"] = int(rpe["rpe_trans_rmse_m"][1])
    out["aligned"] = bool(align)
    return out


def edge_error(transform: np.ndarray, gt_i: np.ndarray, gt_j: np.ndarray) -> tuple[float, float]:
    """The error of an edge's ``transform`` (scan ``j`` -> scan ``i``) against the ground truth.

    The reference is ``inv(gt_i) @ gt_j``; the error is the registration protocol's RTE
    ``||t - t_ref||`` (metres) and RRE, the angle of ``R_ref^T R`` (degrees)
    (:func:`featnet_jax.geometry.rte`, :func:`featnet_jax.geometry.rre_deg`).

    Args:
      transform: (4, 4) float64, the edge's estimate, metres. gt_i, gt_j: (4, 4) float64
        ground-truth poses of scans i and j, sensor -> world, metres.
    Returns:
      ``(metres, degrees)``.
    """
    gt_i = np.asarray(gt_i, dtype=np.float64)
    gt_j = np.asarray(gt_j, dtype=np.float64)
    ref = np.linalg.inv(gt_i) @ gt_j
    T = np.asarray(transform, dtype=np.float64)
    return rte(T, ref), rre_deg(T, ref)


def plot_trajectories(path: str | os.PathLike, trajectories: Mapping[str, np.ndarray],
                      loop_edges: Sequence[tuple[int, int]] = (),
                      reference_key: str | None = None, title: str = "Trajectories (top view)"
                      ) -> None:
    """Top view (x, y) of trajectories, one line each, with loop edges, written as a PNG.

    Args:
      path: the ``.png`` file (parents made).
      trajectories: name (``"odometry"``, ``"optimised"``, ``"ground truth"``, ...) -> (N, 4, 4)
        poses, sensor -> world, metres (only the positions are drawn; a name with "truth",
        or "gt" / "reference", is drawn black and dashed).
      loop_edges: ``(i, j)`` scan pairs, drawn as thin lines between the two scans' positions
        on ``trajectories[reference_key]``; None: on ``"optimised"`` when given, else the first.
      reference_key: the trajectory the loop edges are drawn on (see above).
      title: the figure's title.
    Raises:
      ValueError: no trajectory, an unknown ``reference_key``, a loop edge outside it.
    """
    if not trajectories:
        raise ValueError("plot_trajectories: no trajectory given")
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    from matplotlib.collections import LineCollection

    xy = {name: _check_poses(p, f"trajectory '{name}'")[:, :2, 3]
          for name, p in trajectories.items()}
    key = reference_key or ("optimised" if "optimised" in xy else next(iter(xy)))
    if key not in xy:
        raise ValueError(f"plot_trajectories: reference_key '{key}' is none of {list(xy)}")
    fig, ax = plt.subplots(figsize=(6.5, 6))
    try:
        for name, p in xy.items():
            truth = "truth" in name.lower() or name.lower() in ("gt", "reference")
            ax.plot(p[:, 0], p[:, 1], lw=TRAJECTORY_LINE_WIDTH, label=name,
                    **({"color": "black", "linestyle": "--"} if truth else {}))
        pairs = np.asarray(list(loop_edges), dtype=int).reshape(-1, 2)
        if len(pairs):
            base = xy[key]
            if pairs.min() < 0 or pairs.max() >= len(base):
                raise ValueError(f"plot_trajectories: a loop edge outside the {len(base)} scans "
                                 f"of '{key}'")
            ax.add_collection(LineCollection(np.stack([base[pairs[:, 0]], base[pairs[:, 1]]], 1),
                                             colors="tab:red", linewidths=LOOP_LINE_WIDTH,
                                             alpha=0.7, label=f"loop edges ({len(pairs)})"))
        ax.set_aspect("equal", adjustable="datalim")
        ax.set_xlabel("x (m)")
        ax.set_ylabel("y (m)")
        ax.set_title(title)
        ax.grid(alpha=0.3)
        ax.legend(loc="best", fontsize=8)
        path = os.fspath(path)
        if os.path.dirname(path):
            os.makedirs(os.path.dirname(path), exist_ok=True)
        fig.savefig(path, dpi=120, bbox_inches="tight")
    finally:
        plt.close(fig)
