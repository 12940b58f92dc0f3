r"""A 3DFeat-Net training set from your own drive: a folder of scans and their trajectory ->
the Oxford training layout (featnet_jax/datasets/from_drive.py), which experiments.train reads.

Examples:

  # A simulated drive (no download): its noisy GPS positions are enough
  python -m experiments.make_drive --drive=vlp16_street --seed=0 --out=data/drives/vlp16_0
  python -m experiments.make_training_set --scans=data/drives/vlp16_0/velodyne \
      --poses=data/drives/vlp16_0/gps.csv --out=data/train_vlp16_0

  # KITTI odometry: camera-frame poses with the calibration (orientations: poses.txt and
  # validation cluster pairs are written too)
  python -m experiments.make_training_set --scans=KITTI/sequences/00/velodyne \
      --poses=KITTI/poses/00.txt --calib=KITTI/sequences/00/calib.txt --out=data/train_kitti00

  # GPS at its own rate (CSV timestamp,x,y,z): interpolated at the scans' stamps
  python -m experiments.make_training_set --scans=drive/pcd --poses=drive/gps.csv \
      --times=drive/scan_times.txt --out=data/train_mine

  # the same with the GPS track's rough poses in train/poses.txt (level, yaw the direction of
  # travel), for a pose loss with a tolerance as wide as GPS errors
  python -m experiments.make_training_set --scans=data/drives/vlp16_0/velodyne \
      --poses=data/drives/vlp16_0/gps.csv --track_poses --out=data/train_vlp16_0_track

  # then train (the paper's weak loss), or fine-tune the shipped weights on it
  python -m experiments.train --dataset=oxford --data_dir=data/train_vlp16_0 --workdir=runs/mine
  python -m experiments.train --dataset=oxford --data_dir=data/train_vlp16_0 \
      --workdir=runs/mine_ft --init_from=default --set full_steps=500

Scans: every point-cloud file of --scans that featnet_jax.io reads, in name order; poses: a
KITTI pose file (--calib for camera-frame poses), a TUM trajectory or a CSV timestamp,x,y,z
[,qw,qx,qy,qz], one pose per scan (or any number with --times). Positions alone suffice: they
give the weak labels (positives within 5 m, non-negatives within 50 m). Each training cloud is
one scan in its own frame (z should point up), cropped to 30 m about the sensor, VoxelGrid
0.2 m, normals from 9 neighbours; a new one every --spacing m of travel.

Re-running the same command skips a finished set (OUT/COMPLETE) and resumes an interrupted one
(clouds already written are kept); other settings in the same folder are refused.
Exit status: 0 when the set is written; 2 with a one-line message for bad input.
"""
from __future__ import annotations

import numpy as np
from absl import flags

from experiments._cli import run_main
from featnet_jax.datasets import from_drive as fd
from featnet_jax.errors import UserError
from featnet_jax.loop_closure.closure import list_scans
from featnet_jax.trajectories import read_kitti_calib, read_trajectory

FLAGS = flags.FLAGS
flags.DEFINE_string("scans", None, "folder of the scans (any format featnet_jax.io reads), "
                    "one per pose, in name order")
flags.DEFINE_string("poses", None, "the trajectory: KITTI pose file, TUM, or CSV "
                    "timestamp,x,y,z[,qw,qx,qy,qz] (positions alone suffice)")
flags.DEFINE_string("out", None, "output folder of the training set")
flags.DEFINE_string("calib", None, "KITTI calib.txt (its Tr line): the poses are camera poses")
flags.DEFINE_string("times", None, "one timestamp (s) per scan: the trajectory is interpolated "
                    "at them (a TUM / CSV trajectory at another rate than the scans)")
flags.DEFINE_float("spacing", fd.DEFAULT_SPACING_M, "a new training cloud every this many "
                   "metres of horizontal travel (0: every scan); the original's 10 m relies "
                   "on many traversals of one route for its positives")
flags.DEFINE_integer("accumulate", 1, "scans per training cloud: the chosen scan and the ones "
                     "before it, mapped into its frame by the poses (needs orientations)")
flags.DEFINE_float("crop_radius", fd.CROP_RADIUS_M, "ball about the sensor kept, m")
flags.DEFINE_float("voxel", fd.VOXEL_M, "VoxelGrid leaf, m (0: none)")
flags.DEFINE_integer("normals_knn", fd.NORMALS_KNN, "neighbours of the normals")
flags.DEFINE_integer("min_points", fd.MIN_CLOUD_POINTS, "skip clouds with fewer points (after "
                     "the VoxelGrid)")
flags.DEFINE_float("positive_radius", fd.POSITIVE_RADIUS_M, "positives: clouds within this "
                   "horizontal distance, m")
flags.DEFINE_float("non_negative_radius", fd.NON_NEGATIVE_RADIUS_M, "non-negatives: clouds "
                   "within this horizontal distance, m (negatives: all farther ones)")
flags.DEFINE_integer("cluster_pairs", fd.DEFAULT_CLUSTER_PAIRS, "validation cluster pairs "
                     "(clusters/), written only when the trajectory has orientations (0: none)")
flags.DEFINE_integer("seed", 0, "seed of the cluster pairs")
flags.DEFINE_integer("cols", None, "columns of .bin scans (3, 4 or 6; default inferred)")
flags.DEFINE_bool("track_poses", False, "positions only: write train/poses.txt with the rough "
                  "poses of the GPS track (level, yaw the direction of travel over "
                  f"{fd.TRACK_HEADING_BASELINE_M:g} m), for a pose loss tolerant of their errors "
                  "(a vehicle's track; not for hand-held or reversing sensors; experimental: "
                  "BUILD_NOTES.md section 11)")
flags.DEFINE_bool("progress", True, "show a progress bar")


def _read_times(path: str) -> np.ndarray:
    try:
        stamps = np.loadtxt(path, ndmin=1, dtype=np.float64, comments="#")
    except (OSError, ValueError) as e:
        raise UserError(f"{path}: not a file of one number per line ({e})") from None
    if stamps.ndim != 1 or not np.isfinite(stamps).all():
        raise UserError(f"{path}: expected one finite timestamp (s) per line")
    return stamps


def main(argv):
    if len(argv) > 1:
        raise flags.Error(f"unexpected arguments: {argv[1:]}")
    missing = [f"--{n}" for n in ("scans", "poses", "out") if not getattr(FLAGS, n)]
    if missing:
        raise UserError(f"{', '.join(missing)} required (see --help)")
    scans = list_scans(FLAGS.scans)
    calib = read_kitti_calib(FLAGS.calib) if FLAGS.calib else None
    traj = read_trajectory(FLAGS.poses, calib=calib)
    times = _read_times(FLAGS.times) if FLAGS.times else None
    s = fd.make_training_set(
        scans, traj, FLAGS.out, times=times, spacing_m=FLAGS.spacing,
        crop_radius=FLAGS.crop_radius, voxel=FLAGS.voxel, normals_knn=FLAGS.normals_knn,
        min_points=FLAGS.min_points, accumulate=FLAGS.accumulate,
        positive_radius=FLAGS.positive_radius, non_negative_radius=FLAGS.non_negative_radius,
        num_cluster_pairs=FLAGS.cluster_pairs, seed=FLAGS.seed, cols=FLAGS.cols,
        progress=FLAGS.progress, source=FLAGS.poses, track_poses=FLAGS.track_poses)
    skipped = sum(s["skipped"].values())
    print(f"{s['clouds']} training clouds from {s['scans']} scans ({s['chosen_scans']} chosen "
          f"every {FLAGS.spacing:g} m"
          + (f", {skipped} skipped: " + "; ".join(f"{n} {r}" for r, n in s["skipped"].items())
             if skipped else "")
          + f"); {s['triplet_anchors']} triplet anchors (clouds with a positive within "
          f"{FLAGS.positive_radius:g} m and a negative beyond {FLAGS.non_negative_radius:g} m), "
          f"{s['positive_pairs']} positive pairs, {s['clouds_without_positive']} clouds without "
          f"a positive; {s['cluster_pairs']} validation cluster pairs"
          + ("" if s["poses_written"] else " (positions only: no poses.txt, no clusters/)")
          + (" (poses.txt: the GPS track's rough poses)" if s.get("pose_source") == "gps_track"
             else "")
          + f" -> {FLAGS.out}" + (" (already written)" if s["finished_before"] else ""))
    # the command line of experiments.train (its flags, so built from names rather than text)
    train = [("dataset", "oxford"), ("data_dir", FLAGS.out), ("workdir", "RUN")]
    if s["cluster_pairs"]:       # validation on the set's own cluster pairs (not a test set)
        train += [("set", "val_source=data"), ("set", "val_skip_pairs=0")]
    print("train: python -m experiments.train " + " ".join(f"--{k}={v}" for k, v in train))


if __name__ == "__main__":
    run_main(main, resume="the same command resumes, keeping the clouds written")
