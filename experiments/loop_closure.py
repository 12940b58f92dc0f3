"""Loop closure over a whole drive: find the revisits, close them with trusted 3DFeat-Net
registrations only, and hand back a corrected trajectory.

Each scan's features are computed once and cached in OUTPUT_DIR/features/; candidates are scan
pairs near each other by the trajectory (within --radius metres plus --drift per metre travelled
between them, at least --min_gap apart); each is registered from the cache with the trust rule
(featnet_jax/acceptance.py) and, with orientations in the trajectory, checked against the
trajectory's relative pose; only trusted edges enter the pose graph (GTSAM: odometry edges plus
loop edges under a robust kernel). A killed run resumes with the same command.

Examples:

  # A simulated drive with loops (no download), closed, and scored against its ground truth
  python -m experiments.make_drive --drive=vlp16_street --seed=101 --out=data/drives/vlp16_101
  python -m experiments.loop_closure --scans=data/drives/vlp16_101/velodyne \\
      --poses=data/drives/vlp16_101/odometry.txt --gt=data/drives/vlp16_101/poses.txt \\
      --output_dir=runs/loops/vlp16_101

  # A KITTI odometry sequence: camera-frame poses with the velodyne calibration, times in s
  python -m experiments.loop_closure --scans=KITTI/sequences/00/velodyne \\
      --poses=my_odometry_00.txt --calib=KITTI/sequences/00/calib.txt \\
      --times=KITTI/sequences/00/times.txt --min_gap=30 --output_dir=runs/loops/kitti00

  # GPS/INS positions only (CSV timestamp,x,y,z): candidates and trusted edges, no graph
  python -m experiments.loop_closure --scans=drive/pcd --poses=drive/gps.csv \\
      --output_dir=runs/loops/gps

  # The same work on a Dask cluster (pip install 'dask[distributed]'): a local one, or an
  # existing scheduler whose workers see the same files
  python -m experiments.loop_closure ... --engine=dask --workers=4
  python -m experiments.loop_closure ... --engine=dask --scheduler=tcp://10.0.0.5:8786

Poses: a KITTI pose file (12 numbers per line; --calib for camera-frame poses), a TUM
trajectory (timestamp tx ty tz qx qy qz qw) or a CSV of timestamp,x,y,z[,qw,qx,qy,qz]; one pose
per scan, in the scans' name order. Outputs in OUTPUT_DIR: poses_optimised.<txt|tum|csv> (the
input's format), graph.g2o, loop_edges.jsonl (every candidate with its evidence and, with --gt,
its error), summary.json (counts, timing, APE / RPE with --gt) and trajectory.png.

Exit status: 0 when the run finished; 2 with a one-line message for bad input.
"""
from __future__ import annotations

import json
import warnings

from absl import flags, logging

from experiments._cli import define_model_flags, inference_config_from_flags, run_main
from experiments._preparation import define_preparation_flags, preparation_from_flags
from featnet_jax.config import ransac_config
from featnet_jax.errors import UserError
from featnet_jax.loop_closure import candidates as cand
from featnet_jax.loop_closure.closure import ClosureSettings, close_loops, list_scans
from featnet_jax.loop_closure.engine import ENGINES, dask_client
from featnet_jax.loop_closure.pose_graph import ROBUST_KERNELS
from featnet_jax.loop_closure.tasks import ModelSpec, PriorGate
from featnet_jax.pretrained import load_model
from featnet_jax.trajectories import read_kitti_calib, read_trajectory

FLAGS = flags.FLAGS
flags.DEFINE_string("scans", None, "Folder of scans (any format featnet_jax.io reads: a KITTI "
                    "velodyne/ folder, .pcd, .ply, ...), one per pose, in name order.")
flags.DEFINE_string("poses", None, "The drive's trajectory: KITTI pose file, TUM, or CSV "
                    "timestamp,x,y,z[,qw,qx,qy,qz] (positions alone: candidates only).")
flags.DEFINE_string("calib", None, "KITTI calib.txt (its Tr line): the poses are camera poses.")
flags.DEFINE_string("times", None, "One timestamp (s) per scan (KITTI times.txt), for pose "
                    "files without stamps: --min_gap then counts seconds, else frames.")
flags.DEFINE_string("gt", None, "Ground-truth trajectory of the same scans (same formats): "
                    "APE / RPE (evo), each edge's error, the revisits closed.")
flags.DEFINE_string("output_dir", None, "The run's folder (created; an existing one resumes).")
flags.DEFINE_float("radius", cand.RADIUS_M, "Candidate search radius by the trajectory, metres.")
flags.DEFINE_float("drift", cand.DRIFT_PER_M, "Expected trajectory drift per metre travelled "
                   "(widens the search radius between scans far apart along the drive).")
flags.DEFINE_float("min_gap", cand.MIN_GAP, "Fewest seconds (or frames, without stamps) between "
                   "the two scans of a candidate.")
flags.DEFINE_integer("max_per_scan", cand.MAX_PER_SCAN, "Candidates kept per scan, the nearest "
                     "first (0: all).")
flags.DEFINE_float("gate_m", PriorGate.floor_m, "A loop edge may lie this far from the "
                   "trajectory's relative pose, metres, plus --gate_drift per metre travelled.")
flags.DEFINE_float("gate_drift", PriorGate.drift_per_m, "See --gate_m.")
flags.DEFINE_float("gate_deg", PriorGate.floor_deg, "A loop edge may turn this far from the "
                   "trajectory's relative pose, degrees, plus --gate_yaw_drift per metre.")
flags.DEFINE_float("gate_yaw_drift", PriorGate.yaw_drift_deg_per_m, "See --gate_deg.")
flags.DEFINE_bool("icp", True, "Answer with ICP of the dense clouds when it fits better.")
flags.DEFINE_enum("robust", "cauchy", list(ROBUST_KERNELS), "Kernel on the graph's loop edges.")
flags.DEFINE_integer("seed", 0, "Seeds RANSAC and the scans' random subsets.")
flags.DEFINE_integer("cols", None, "Columns of the float32 .bin scans (default: inferred).")
flags.DEFINE_float("ransac_threshold", 1.0, "RANSAC inlier threshold, metres.")
flags.DEFINE_integer("ransac_max_iterations", 10_000, "RANSAC iteration cap.")
flags.DEFINE_enum("engine", "local", list(ENGINES), "Where the per-scan and per-candidate tasks "
                  "run: this process, or a Dask cluster.")
flags.DEFINE_integer("workers", None, "--engine=dask without --scheduler: worker processes of "
                     "the local cluster (default: the CPU's cores).")
flags.DEFINE_string("scheduler", None, "--engine=dask: address of an existing scheduler.")
define_model_flags()
define_preparation_flags()


def settings_from_flags() -> ClosureSettings:
    """The :class:`ClosureSettings` of the command line."""
    if not FLAGS.radius > 0 or FLAGS.drift < 0 or FLAGS.min_gap < 0 or FLAGS.max_per_scan < 0:
        raise UserError("--radius must be > 0; --drift, --min_gap, --max_per_scan >= 0")
    return ClosureSettings(
        radius_m=FLAGS.radius, drift_per_m=FLAGS.drift, min_gap=FLAGS.min_gap,
        max_per_scan=FLAGS.max_per_scan,
        gate=PriorGate(FLAGS.gate_m, FLAGS.gate_drift, FLAGS.gate_deg, FLAGS.gate_yaw_drift),
        ransac=ransac_config(FLAGS.ransac_threshold, FLAGS.ransac_max_iterations),
        icp=FLAGS.icp, seed=FLAGS.seed, preparation=preparation_from_flags(), cols=FLAGS.cols,
        robust=FLAGS.robust)


def _with_times(traj, path: str):
    import numpy as np
    try:
        stamps = np.loadtxt(path, ndmin=1, dtype=np.float64)
    except ValueError as e:
        raise UserError(f"{path}: not one number per line ({e})") from None
    if stamps.ndim != 1 or len(stamps) != len(traj.poses) or not np.isfinite(stamps).all():
        raise UserError(f"{path}: {stamps.size} finite timestamps expected one per pose "
                        f"({len(traj.poses)})")
    return traj._replace(stamps=stamps)


def _print_summary(s: dict) -> None:
    def each(key: str) -> str:
        value = s["cost"][key]
        return "" if value is None else f", {value:.2f} s each"

    print(f"{s['scans']} scans ({s['features']['computed']} described now"
          f"{each('seconds_per_scan')}); {s['candidates']} candidates "
          f"({s['registrations']['computed']} registered now{each('seconds_per_candidate')}); "
          f"{s['trusted_loop_edges']} trusted loop edges")
    if s.get("graph"):
        g = s["graph"]
        print(f"pose graph: {g['odometry_edges']} odometry + {g['loop_edges']} loop edges, error "
              f"{g['initial_error']:.1f} -> {g['final_error']:.1f}; "
              f"{g['loop_edges_downweighted']} loop edges down-weighted by the kernel")
    elif s.get("graph_note"):
        print(s["graph_note"])
    if "loop_edges" in s:
        e = s["loop_edges"]
        print(f"against the ground truth: {e['trusted_wrong']} wrong of {e['trusted']} trusted "
              f"edges; revisits closed {e['revisits_closed']} of {e['revisits']} "
              f"({e['revisits_closed_share']:.0%})")
        for name, m in s["ape_rpe"].items():
            print(f"  {name:9s} APE rmse {m['ape_rmse_m']:.2f} m, RPE "
                  f"{m['rpe_trans_rmse_m']:.2f} m / {m['rpe_rot_rmse_deg']:.2f} deg per "
                  f"{m['rpe_delta_m']:g} m")


def main(argv):
    if len(argv) > 1:
        raise flags.Error(f"unexpected arguments: {argv[1:]}")
    warnings.filterwarnings("default")
    logging.set_verbosity(logging.WARNING)
    for name in ("scans", "poses", "output_dir"):
        if not FLAGS[name].value:
            raise UserError(f"--{name} is required (see --help for examples)")
    if FLAGS.engine != "dask" and (FLAGS.workers or FLAGS.scheduler):
        raise UserError("--workers / --scheduler apply to --engine=dask")
    settings = settings_from_flags()
    scans = list_scans(FLAGS.scans)
    calib = read_kitti_calib(FLAGS.calib) if FLAGS.calib else None
    traj = read_trajectory(FLAGS.poses, calib=calib)
    if FLAGS.times:
        traj = _with_times(traj, FLAGS.times)
    gt = read_trajectory(FLAGS.gt, calib=calib if FLAGS.calib else None) if FLAGS.gt else None
    _, config, _ = load_model(FLAGS.checkpoint, FLAGS.weights)
    spec = ModelSpec(FLAGS.checkpoint, FLAGS.weights, inference_config_from_flags(config))
    if FLAGS.engine == "dask":
        with dask_client(FLAGS.scheduler, FLAGS.workers) as client:
            summary = close_loops(scans, traj, FLAGS.output_dir, spec, settings, "dask", client,
                                  gt, calib)
    else:
        summary = close_loops(scans, traj, FLAGS.output_dir, spec, settings, gt=gt, calib=calib)
    _print_summary(summary)
    print(f"outputs in {FLAGS.output_dir}: " + json.dumps(sorted(
        k for k in ("summary.json", "loop_edges.jsonl", "trajectory.png",
                    summary.get("trajectory_file"), "graph.g2o" if summary.get("graph") else None)
        if k)))


if __name__ == "__main__":
    run_main(main, resume="the same command resumes (cached features and edges are kept)")
