"""Loop closure over a whole drive: features once per scan, candidates from the trajectory,
trusted registrations only, a pose graph, the corrected trajectory.

:func:`close_loops` runs the stages in order, each resumable from the run's folder:

1. features of every scan (:func:`~featnet_jax.loop_closure.tasks.describe_scan`) into
   ``OUT/features/`` (skipped when cached);
2. candidates (:func:`~featnet_jax.loop_closure.candidates.propose`): pairs near each other by
   the trajectory, its drift allowed for, at least ``min_gap`` apart;
3. each candidate registered from the cache with the trust rule and checked against the
   trajectory's prior (:func:`~featnet_jax.loop_closure.tasks.register_pair`); every record,
   trusted or not, appended to ``OUT/loop_edges.jsonl`` as it is done (a rerun registers only
   the missing ones);
   with orientations, each trusted edge is then voted on by the trusted edges near it
   (:mod:`~featnet_jax.loop_closure.consistency`: refused when most of them disagree with it
   through the odometry between them; an aliased answer repeated along a street);
4. with orientations in the trajectory: the pose graph (:mod:`~featnet_jax.loop_closure.
   pose_graph`: odometry edges, the trusted loop edges under a robust kernel), optimised with
   GTSAM, written as ``OUT/graph.g2o`` and the trajectory in the input's format;
5. ``OUT/summary.json`` and ``OUT/trajectory.png``; with a ground truth also APE / RPE of the
   input trajectory and of the optimised one (evo), each loop edge's error and the revisits
   closed (:func:`revisit_statistics`).
"""
from __future__ import annotations

import dataclasses
import hashlib
import json
import os
import time
from pathlib import Path
from typing import Any, Sequence

import numpy as np

from featnet_jax import acceptance
from featnet_jax.config import RansacConfig
from featnet_jax.errors import UserError
from featnet_jax.evaluation.metrics import SUCCESS_RRE, SUCCESS_RTE
from featnet_jax.io import SUPPORTED_EXTENSIONS
from featnet_jax.loop_closure import candidates as cand
from featnet_jax.loop_closure import consistency, metrics, pose_graph, scan_cache
from featnet_jax.loop_closure.engine import run_tasks
from featnet_jax.loop_closure.tasks import (ModelSpec, PairTask, PriorGate, ScanTask,
                                            describe_scan, model, register_pair)
from featnet_jax.preparation import PREPARATION_REVISION, Preparation
from featnet_jax.pretrained import model_digest
from featnet_jax.trajectories import Trajectory, relative, write_trajectory

#: The run folder's files.
EDGES_FILE = "loop_edges.jsonl"
#: What the edges of :data:`EDGES_FILE` depend on beside the features (written first).
EDGES_SETTINGS_FILE = "loop_edges.settings.json"
SUMMARY_FILE = "summary.json"
GRAPH_FILE = "graph.g2o"
PLOT_FILE = "trajectory.png"
#: Optimised trajectory file name per format.
TRAJECTORY_FILES = {"kitti": "poses_optimised.txt", "tum": "poses_optimised.tum",
                    "csv": "poses_optimised.csv"}
#: Loop edges are registered in chunks of this many; each chunk's records are appended to
#: :data:`EDGES_FILE` before the next starts (what a kill can lose).
EDGE_CHUNK = 16
#: Sigmas of a trusted loop edge in the graph, rotation (rad) then translation (m): the
#: registration's accuracy after ICP (RTE ~0.1 m, RRE ~0.3 deg on the synthetic pairs).
LOOP_SIGMAS = (0.01, 0.01, 0.01, 0.2, 0.2, 0.2)
#: A true revisit: two scans within this distance by the ground truth, metres (the issue's 10 m).
REVISIT_RADIUS_M = 10.0
#: RPE over this distance travelled, metres.
RPE_DELTA_M = 10.0


@dataclasses.dataclass(frozen=True)
class ClosureSettings:
    """The settings of a loop-closure run (the command line's flags).

    Attributes:
      radius_m, drift_per_m, min_gap, max_per_scan: candidate search
        (:func:`~featnet_jax.loop_closure.candidates.propose`; ``min_gap`` in the stamps' unit:
        seconds, or frames for KITTI pose files without ``--times``).
      gate: the :class:`~featnet_jax.loop_closure.tasks.PriorGate` (with orientations).
      ransac: RANSAC settings; icp: answer with ICP when it fits better; seed: seeds RANSAC and
        the scans' random subsets.
      preparation: how each scan is prepared (as ``register``'s).
      cols: a ``.bin`` file's column count (None: inferred).
      robust, robust_scale: the loop edges' kernel in the graph
        (:func:`~featnet_jax.loop_closure.pose_graph.optimise`).
      odometry_drift_per_m, odometry_yaw_drift_deg_per_m: the odometry edges' sigmas
        (:func:`~featnet_jax.loop_closure.pose_graph.odometry_edges`).
    """

    radius_m: float = cand.RADIUS_M
    drift_per_m: float = cand.DRIFT_PER_M
    min_gap: float = cand.MIN_GAP
    max_per_scan: int = cand.MAX_PER_SCAN
    gate: PriorGate = PriorGate()
    ransac: RansacConfig = RansacConfig()
    icp: bool = True
    seed: int = 0
    preparation: Preparation = Preparation()
    cols: int | None = None
    robust: str = "cauchy"
    robust_scale: float = 1.0
    odometry_drift_per_m: float = pose_graph.DRIFT_PER_M
    odometry_yaw_drift_deg_per_m: float = pose_graph.YAW_DRIFT_DEG_PER_M


def list_scans(folder: str | os.PathLike) -> list[Path]:
    """The point-cloud files of ``folder`` (extensions :mod:`featnet_jax.io` reads), sorted by
    name (KITTI's ``000000.bin`` ...); :class:`UserError` when there is none."""
    folder = Path(folder)
    if not folder.is_dir():
        raise UserError(f"{folder}: no such folder of scans")
    files = sorted(p for p in folder.iterdir()
                   if p.is_file() and p.suffix.lower() in SUPPORTED_EXTENSIONS)
    if not files:
        raise UserError(f"{folder}: no point cloud files (extensions "
                        f"{', '.join(SUPPORTED_EXTENSIONS)})")
    return files


def _read_edges(path: Path) -> dict[tuple[int, int], dict]:
    out = {}
    if path.exists():
        for line in path.read_text().splitlines():
            if line.strip():
                try:
                    r = json.loads(line)
                except json.JSONDecodeError:
                    continue          # a line cut by a kill: registered again
                out[(r["i"], r["j"])] = r
    return out


def _cache_settings(spec: ModelSpec, s: ClosureSettings) -> dict[str, Any]:
    variables, config = model(spec)
    return {"model_sha256": model_digest(variables, config), "config": dataclasses.asdict(config),
            "preparation": dataclasses.asdict(s.preparation),
            "preparation_revision": PREPARATION_REVISION, "seed": s.seed, "cols": s.cols}


def describe_scans(scans: Sequence[Path], cache_dir: Path, spec: ModelSpec, s: ClosureSettings,
                   engine: str = "local", client: Any = None) -> dict[str, float]:
    """Stage 1: every missing scan's features into ``cache_dir``. Returns ``scans``,
    ``computed`` and ``seconds`` (of the computed ones)."""
    scan_cache.check_settings(cache_dir, _cache_settings(spec, s))
    todo = scan_cache.missing(cache_dir, len(scans))
    tasks = [ScanTask(i, os.fspath(scans[i]), os.fspath(cache_dir), spec, s.preparation,
                      s.seed, s.cols) for i in todo]
    t0 = time.perf_counter()
    run_tasks(describe_scan, tasks, engine, client, desc="features", unit="scan")
    return {"scans": len(scans), "computed": len(tasks),
            "seconds": round(time.perf_counter() - t0, 3)}


def _edge_settings(trajectory: Trajectory, s: ClosureSettings) -> dict[str, Any]:
    """What a loop edge's record depends on beside the two scans' features: the registration
    settings, the trajectory (its priors) and the calibrated trust rules (its verdict)."""
    digest = hashlib.sha256(np.ascontiguousarray(trajectory.poses, np.float64).tobytes())
    return json.loads(json.dumps(
        {"gate": dataclasses.asdict(s.gate), "ransac": dataclasses.asdict(s.ransac),
         "icp": s.icp, "seed": s.seed, "orientation": trajectory.orientation,
         "trajectory_sha256": digest.hexdigest(),
         "trust_rules_sha256": acceptance.rules_digest()}))


def check_edge_settings(edges_path: Path, settings: dict[str, Any]) -> None:
    """Record ``settings`` beside ``edges_path`` (:data:`EDGES_SETTINGS_FILE`), or check that the
    edges already there were registered with the same ones (:class:`UserError` naming the
    first difference: delete the edges file to register them again, the features are kept)."""
    diff = scan_cache.settings_difference(edges_path.with_name(EDGES_SETTINGS_FILE), settings,
                                          overwrite=not edges_path.exists())
    if diff:
        raise UserError(f"{edges_path}: loop edges registered with other settings ({diff}); "
                        "delete that file to register them again (the cached features are "
                        "kept), or use another --output_dir")


def register_candidates(found: Sequence[cand.Candidate], trajectory: Trajectory, cache_dir: Path,
                        edges_path: Path, spec: ModelSpec, s: ClosureSettings,
                        engine: str = "local", client: Any = None) -> tuple[list[dict], dict]:
    """Stage 3: register every candidate not yet in ``edges_path`` (appending each chunk's
    records), then return all records in candidate order and ``{"computed", "seconds"}``."""
    check_edge_settings(edges_path, _edge_settings(trajectory, s))
    done = _read_edges(edges_path)
    todo = [c for c in found if (c.i, c.j) not in done]
    tasks = [PairTask(c.i, c.j, os.fspath(cache_dir), spec,
                      tuple(map(tuple, relative(trajectory.poses, c.i, c.j)))
                      if trajectory.orientation else None,
                      c.travelled_m, s.gate, s.ransac, s.icp, s.seed) for c in todo]
    t0 = time.perf_counter()
    for k in range(0, len(tasks), EDGE_CHUNK):
        chunk = tasks[k:k + EDGE_CHUNK]
        records = run_tasks(register_pair, chunk, engine, client,
                            desc=f"loop candidates {k + 1}-{k + len(chunk)} of {len(tasks)}",
                            unit="pair")
        with open(edges_path, "a") as f:
            for c, r in zip(todo[k:k + EDGE_CHUNK], records):
                r.update(distance_m=round(c.distance_m, 3), radius_m=round(c.radius_m, 3))
                f.write(json.dumps(r) + "\n")
                done[(r["i"], r["j"])] = r
    return ([done[(c.i, c.j)] for c in found],
            {"computed": len(tasks), "seconds": round(time.perf_counter() - t0, 3)})


def check_consistency(records: Sequence[dict], odometry: np.ndarray) -> int:
    """Stage 3b: the registration's verdict of each record (``registration_trusted`` /
    ``registration_failure``, kept as registered) voted on by its nearby trusted edges
    (:func:`~featnet_jax.loop_closure.consistency.votes` over ``odometry (N, 4, 4)``): each
    record's ``trusted`` and ``failure`` become the final verdict, ``consistency`` the vote.
    Returns the edges refused by the vote."""
    for r in records:
        r.setdefault("registration_trusted", r["trusted"])
        r.setdefault("registration_failure", r["failure"])
        r["trusted"], r["failure"] = r["registration_trusted"], r["registration_failure"]
        r.pop("consistency", None)
    kept = [r for r in records if r["trusted"]]
    ballots = consistency.votes([(r["i"], r["j"], np.asarray(r["transform"])) for r in kept],
                                odometry)
    for r, v in zip(kept, ballots):
        r["consistency"] = {"agree": v.agree, "disagree": v.disagree}
        if v.refused:
            r["trusted"] = False
            r["failure"] = (f"disagrees with {v.disagree} of the {v.agree + v.disagree} trusted "
                            f"loop edges within {consistency.WINDOW} frames (the odometry "
                            "between them)")
    return sum(v.refused for v in ballots)


def loop_edges(records: Sequence[dict]) -> list[pose_graph.Edge]:
    """The trusted records as graph edges (``transform``: scan j into scan i's frame,
    :data:`LOOP_SIGMAS`)."""
    return [pose_graph.Edge(r["i"], r["j"], np.asarray(r["transform"], np.float64),
                            np.asarray(LOOP_SIGMAS), "loop") for r in records if r["trusted"]]


def true_revisits(gt: np.ndarray, stamps: np.ndarray, min_gap: float,
                  radius_m: float = REVISIT_RADIUS_M) -> dict[int, list[int]]:
    """The true revisits of a drive: for each scan ``i``, the earlier scans ``j`` within
    ``radius_m`` metres by the ground truth ``gt (N, 4, 4)`` and at least ``min_gap`` (stamps'
    unit) before it; scans without one are left out."""
    from scipy.spatial import cKDTree
    xyz = np.asarray(gt)[:, :3, 3]
    tree = cKDTree(xyz)
    out = {}
    for i in range(len(xyz)):
        js = sorted(j for j in tree.query_ball_point(xyz[i], radius_m)
                    if j < i and stamps[i] - stamps[j] >= min_gap)
        if js:
            out[i] = js
    return out


def revisit_statistics(records: Sequence[dict], gt: np.ndarray, stamps: np.ndarray,
                       min_gap: float) -> dict[str, Any]:
    """How a run did against the ground truth ``gt (N, 4, 4)``: each record gains
    ``error_m`` / ``error_deg`` (its transform against ``inv(gt_i) @ gt_j``) and ``correct``
    (RTE < 2 m and RRE < 5 deg, the paper's success bounds); returns the counts of trusted
    edges, wrong trusted edges, correct edges not trusted, and the true revisits (scans with an
    earlier scan within :data:`REVISIT_RADIUS_M` m and ``min_gap``) that have a trusted loop
    edge, with that share."""
    for r in records:
        e_m, e_deg = metrics.edge_error(np.asarray(r["transform"]), gt[r["i"]], gt[r["j"]])
        r.update(error_m=round(e_m, 4), error_deg=round(e_deg, 4),
                 correct=bool(e_m < SUCCESS_RTE and e_deg < SUCCESS_RRE))
    revisits = true_revisits(gt, stamps, min_gap)
    closed_scans = {r["i"] for r in records if r["trusted"] and r["correct"]}
    trusted = [r for r in records if r["trusted"]]
    return {"candidates": len(records), "trusted": len(trusted),
            "trusted_wrong": sum(not r["correct"] for r in trusted),
            "correct_not_trusted": sum(r["correct"] and not r["trusted"] for r in records),
            "revisits": len(revisits),
            "revisits_with_candidate": len(set(revisits) & {r["i"] for r in records}),
            "revisits_closed": len(set(revisits) & closed_scans),
            "revisits_closed_share": (len(set(revisits) & closed_scans) / len(revisits)
                                      if revisits else float("nan"))}


def close_loops(scans: Sequence[Path], trajectory: Trajectory, output_dir: str | os.PathLike,
                spec: ModelSpec = ModelSpec(), settings: ClosureSettings = ClosureSettings(),
                engine: str = "local", client: Any = None, gt: Trajectory | None = None,
                calib: np.ndarray | None = None) -> dict[str, Any]:
    """Run loop closure over a drive (the module's stages) and write its outputs.

    Args:
      scans: the scan files, one per pose of ``trajectory``, in its order.
      trajectory: the drive's :class:`~featnet_jax.trajectories.Trajectory` (odometry, or GPS
        positions: then candidates and edges only, no graph).
      output_dir: the run's folder (created; what is there is resumed).
      spec: the network; settings: :class:`ClosureSettings`.
      engine, client: where the tasks run (:func:`~featnet_jax.loop_closure.engine.run_tasks`).
      gt: a ground-truth trajectory of the same scans, for the errors.
      calib: KITTI ``Tr`` used to write the optimised trajectory back as camera poses.
    Returns:
      the summary (also written to ``OUT/summary.json``).
    """
    out = Path(output_dir)
    n = len(trajectory.poses)
    if len(scans) != n:
        raise UserError(f"{len(scans)} scans but {n} poses in the trajectory: they must pair "
                        "one to one, in order")
    if gt is not None and len(gt.poses) != n:
        raise UserError(f"the ground truth has {len(gt.poses)} poses, the drive {n} scans")
    out.mkdir(parents=True, exist_ok=True)
    s = settings
    t_start = time.perf_counter()
    features = describe_scans(scans, out / scan_cache.FEATURES_DIR, spec, s, engine, client)
    found = cand.propose(trajectory.poses[:, :3, 3], trajectory.stamps, s.radius_m,
                         s.drift_per_m, s.min_gap, s.max_per_scan)
    records, reg_time = register_candidates(found, trajectory, out / scan_cache.FEATURES_DIR,
                                            out / EDGES_FILE, spec, s, engine, client)
    refused = check_consistency(records, trajectory.poses) if trajectory.orientation else 0
    with open(out / EDGES_FILE, "w") as f:     # the records with their final verdict
        f.writelines(json.dumps(r) + "\n" for r in records)
    loops = loop_edges(records)
    summary: dict[str, Any] = {
        "scans": n, "trajectory_format": trajectory.format,
        "orientation": trajectory.orientation, "engine": engine,
        "features": features, "candidates": len(found), "registrations": reg_time,
        "trusted_loop_edges": len(loops), "refused_by_consistency": refused,
        "settings": json.loads(json.dumps(dataclasses.asdict(s), default=str))}
    optimised = None
    if trajectory.orientation:
        odo = pose_graph.odometry_edges(trajectory.poses, s.odometry_drift_per_m,
                                        s.odometry_yaw_drift_deg_per_m)
        t0 = time.perf_counter()
        result = pose_graph.optimise(trajectory.poses, odo + loops, s.robust, s.robust_scale)
        optimised = result.poses
        summary["graph"] = {"odometry_edges": len(odo), "loop_edges": len(loops),
                            "initial_error": result.initial_error,
                            "final_error": result.final_error, "iterations": result.iterations,
                            "loop_edges_downweighted": int(np.sum(result.loop_weight < 0.5)),
                            "seconds": round(time.perf_counter() - t0, 3)}
        pose_graph.write_g2o(out / GRAPH_FILE, optimised, odo + loops)
        write_trajectory(out / TRAJECTORY_FILES[trajectory.format],
                         trajectory._replace(poses=optimised), calib=calib)
        summary["trajectory_file"] = TRAJECTORY_FILES[trajectory.format]
    else:
        summary["graph"] = None
        summary["graph_note"] = ("the trajectory holds positions only: candidates and loop "
                                 "edges written, no odometry to optimise")
    if gt is not None:
        summary["loop_edges"] = revisit_statistics(records, gt.poses, trajectory.stamps,
                                                   s.min_gap)
        curves_to_score = {"input": trajectory.poses}
        if optimised is not None:
            curves_to_score["optimised"] = optimised
        summary["ape_rpe"] = {
            name: {**metrics.trajectory_errors(poses, gt.poses, trajectory.stamps,
                                               rpe_delta_m=RPE_DELTA_M),
                   "rpe_delta_m": RPE_DELTA_M}
            for name, poses in curves_to_score.items()}
        with open(out / EDGES_FILE, "w") as f:     # the records with their errors
            f.writelines(json.dumps(r) + "\n" for r in records)
    curves = {"input": trajectory.poses}
    if optimised is not None:
        curves["optimised"] = optimised
    if gt is not None:
        curves["ground truth"] = gt.poses
    metrics.plot_trajectories(out / PLOT_FILE, curves, [(r["i"], r["j"]) for r in records
                                                        if r["trusted"]])
    summary["seconds"] = round(time.perf_counter() - t_start, 3)
    # per task computed in this run (None when every one came from the caches)
    per_scan = (round(features["seconds"] / features["computed"], 4)
                if features["computed"] else None)
    per_pair = (round(reg_time["seconds"] / reg_time["computed"], 4)
                if reg_time["computed"] else None)
    summary["cost"] = {"seconds_per_scan": per_scan, "seconds_per_candidate": per_pair,
                       "candidates_per_scan": round(len(found) / n, 3)}
    (out / SUMMARY_FILE).write_text(json.dumps(summary, indent=1, default=float))
    return summary
