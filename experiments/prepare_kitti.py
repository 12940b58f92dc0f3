r"""Prepare KITTI odometry sequences as 3DFeat-Net test (and optionally training) data.

What the original 3DFeat-Net repository's MATLAB preparation did: keep a scan every
~10 m of trajectory, VoxelGrid 0.2 m, normals (9 nearest neighbours), pairs whose positions are
< 10 m apart, ground truth from the odometry poses converted to the velodyne frame
(``T_velo = Tr^-1 * T_cam * Tr``). Writes the Oxford test layout:

  OUT/test_models/{idx}.bin          float32 x y z nx ny nz (velodyne frame of the scan)
  OUT/test_models/groundtruths.txt   idx1 idx2 t_1 t_2 t_3 q_1 q_2 q_3 q_4 (idx2 -> idx1)
  OUT/test_models/metadata.txt       idx sequence frame x y z

With --write_train also a training layout from the poses (so that you can train or fine-tune on
your own sequences; positives < 5 m, non-negatives < 50 m, scans every --train_spacing m):

  OUT/train/clouds/{idx}.bin, OUT/train/train.txt, OUT/train/poses.txt, OUT/train/metadata.txt

Example:
  python -m experiments.prepare_kitti --kitti_root=/data/kitti/dataset --out=/data/kitti_3dfeat \
      --sequences=8,9,10 --write_train

Then: python -m experiments.evaluate --dataset=kitti --data_dir=/data/kitti_3dfeat ...
The index files are written last, so an interrupted run never looks complete.
"""
from __future__ import annotations

import os
import shutil
from pathlib import Path

import numpy as np
from absl import flags
from tqdm import tqdm

from experiments._cli import run_main
from featnet_jax.datasets.kitti import (KittiRawSequence, list_sequences, near_pairs,
                                        preprocess_scan, select_keyframes)
from featnet_jax.errors import DatasetError
from featnet_jax.geometry import matrix_to_quat, random_yaw_transform
from featnet_jax.io import write_bin

FLAGS = flags.FLAGS
flags.DEFINE_string("kitti_root", None, "KITTI odometry root holding sequences/XX/velodyne, "
                    "sequences/XX/calib.txt and poses/XX.txt.")
flags.DEFINE_string("out", None, "Output folder (test_models/ and, with --write_train, train/).")
flags.DEFINE_list("sequences", None, "Sequences to prepare, e.g. 8,9,10 or 08,09,10 "
                  "(default: every sequence with poses).")
flags.DEFINE_float("spacing", 10.0, "Keep a test scan every this many metres of trajectory.")
flags.DEFINE_float("pair_distance", 10.0, "Test pairs: scans whose positions are closer (m).")
flags.DEFINE_float("voxel_size", 0.2, "VoxelGrid leaf size, metres (0: none).")
flags.DEFINE_integer("normals_knn", 9, "Nearest neighbours for the normals.")
flags.DEFINE_float("normals_radius", 0.0, "Radius for the normals, metres (0: use --normals_knn).")
flags.DEFINE_integer("num_points", 0, "Randomly downsample each test cloud to this many points "
                     "(0: keep all).")
flags.DEFINE_bool("random_rotate", False, "Rotate each test cloud randomly about z (the ground "
                  "truth accounts for it), as the Oxford test set.")
flags.DEFINE_integer("seed", 0, "Seed of --num_points / --random_rotate.")
flags.DEFINE_bool("write_train", False, "Also write a train/ layout from the poses.")
flags.DEFINE_float("train_spacing", 2.0, "Keep a training scan every this many metres.")
flags.DEFINE_float("positive_radius", 5.0, "train.txt positives: closer than this (m).")
flags.DEFINE_float("non_negative_radius", 50.0, "train.txt non-negatives: closer than this (m).")
flags.DEFINE_bool("overwrite", False, "Replace an existing prepared output.")


def _seq_names(root: Path, requested: list[str] | None) -> list[str]:
    if not requested:
        names = list_sequences(root)
        if not names:
            raise DatasetError(f"{root}: no sequence under sequences/ has poses/XX.txt")
        return names
    out = []
    for s in requested:
        s = s.strip()
        if not s.isdigit():
            raise DatasetError(f"--sequences: {s!r} is not a sequence number")
        out.append(f"{int(s):02d}")
    return out


def _write_atomic(path: Path, text: str) -> None:
    tmp = path.with_name(path.name + ".tmp")
    tmp.write_text(text)
    os.replace(tmp, path)


def prepare(kitti_root, out, sequences=None, *, spacing=10.0, pair_distance=10.0,
            voxel_size=0.2, normals_knn=9, normals_radius=0.0, num_points=0,
            random_rotate=False, seed=0, write_train=False, train_spacing=2.0,
            positive_radius=5.0, non_negative_radius=50.0, overwrite=False,
            progress=True) -> dict:
    """Prepare ``sequences`` of ``kitti_root`` into ``out``; returns counts written."""
    root, out = Path(kitti_root), Path(out)
    if not root.is_dir():
        raise DatasetError(f"{root}: KITTI root not found")
    names = _seq_names(root, sequences)
    seqs = [KittiRawSequence(root, n) for n in names]  # validates poses + calibration first
    test_dir, train_dir = out / "test_models", out / "train"
    targets = [(test_dir, "groundtruths.txt")] + ([(train_dir, "train.txt")] if write_train else [])
    for d, index in targets:
        if (d / index).exists() and not overwrite:
            raise DatasetError(f"{d / index}: already prepared (pass --overwrite to replace)")
    for d, _ in targets:  # complete (with --overwrite) or left incomplete by an interrupted run
        if d.exists():
            shutil.rmtree(d)
    test_dir.mkdir(parents=True)
    rng = np.random.default_rng(seed)
    kw = dict(voxel_size=voxel_size, normals_knn=normals_knn, normals_radius=normals_radius)

    gt_rows = ["\t".join(["idx1", "idx2", "t_1", "t_2", "t_3", "q_1", "q_2", "q_3", "q_4"])]
    meta_rows = ["idx sequence frame x y z"]
    idx = 0
    for seq in seqs:
        V = seq.velo_poses
        keep = select_keyframes(V[:, :3, 3], spacing)
        ids, yaws = [], []
        for f in tqdm(keep, desc=f"test {seq.name}", disable=not progress, unit="scan"):
            cloud = preprocess_scan(seq.load_scan(int(f))[:, :3], source=str(seq.scans[f]), **kw)
            Y = random_yaw_transform(rng) if random_rotate else np.eye(4)
            if num_points and len(cloud) > num_points:
                cloud = cloud[np.sort(rng.choice(len(cloud), num_points, replace=False))]
            cloud = np.concatenate([cloud[:, :3] @ Y[:3, :3].T, cloud[:, 3:] @ Y[:3, :3].T], 1)
            write_bin(test_dir / f"{idx}.bin", cloud)
            x, y, z = V[f, :3, 3]
            meta_rows.append(f"{idx} {seq.name} {int(f)} {x:.4f} {y:.4f} {z:.4f}")
            ids.append(idx)
            yaws.append(Y)
            idx += 1
        for a, b in near_pairs(V[keep, :3, 3], pair_distance) if len(keep) > 1 else []:
            T = yaws[a] @ np.linalg.solve(V[keep[a]], V[keep[b]]) @ yaws[b].T
            q = matrix_to_quat(T[:3, :3])
            gt_rows.append("\t".join([str(ids[a]), str(ids[b])] + [f"{v:.9f}" for v in T[:3, 3]]
                                     + [f"{v:.9f}" for v in q]))
    if len(gt_rows) == 1:
        raise DatasetError(
            f"{root}: no two kept scans of {', '.join(names)} are closer than "
            f"{pair_distance} m; nothing to write (try a larger --pair_distance)")
    _write_atomic(test_dir / "metadata.txt", "\n".join(meta_rows) + "\n")
    _write_atomic(test_dir / "groundtruths.txt", "\n".join(gt_rows) + "\n")
    result = {"test_clouds": idx, "test_pairs": len(gt_rows) - 1}

    if write_train:
        (train_dir / "clouds").mkdir(parents=True)
        lines, pose_rows, meta = [], ["idx r00 r01 r02 t0 r10 r11 r12 t1 r20 r21 r22 t2"], \
            ["idx x y z"]
        offset = 0
        for seq in seqs:
            V = seq.velo_poses
            keep = select_keyframes(V[:, :3, 3], train_spacing)
            pos = V[keep, :3, 3]
            d = np.linalg.norm(pos[:, None] - pos[None], axis=-1)
            for k, f in enumerate(tqdm(keep, desc=f"train {seq.name}", disable=not progress,
                                       unit="scan")):
                i = offset + k
                cloud = preprocess_scan(seq.load_scan(int(f))[:, :3], source=str(seq.scans[f]),
                                        **kw)
                write_bin(train_dir / "clouds" / f"{i}.bin", cloud)
                others = np.arange(len(keep)) != k
                p = offset + np.flatnonzero((d[k] < positive_radius) & others)
                n = offset + np.flatnonzero((d[k] < non_negative_radius) & others)
                lines.append(f"clouds/{i}.bin | {' '.join(map(str, p))} | {' '.join(map(str, n))}")
                pose_rows.append(f"{i} " + " ".join(f"{v:.9f}" for v in V[f, :3].ravel()))
                meta.append(f"{i} {pos[k, 0]:.4f} {pos[k, 1]:.4f} {pos[k, 2]:.4f}")
            offset += len(keep)
        _write_atomic(train_dir / "poses.txt", "\n".join(pose_rows) + "\n")
        _write_atomic(train_dir / "metadata.txt", "\n".join(meta) + "\n")
        _write_atomic(train_dir / "train.txt", "\n".join(lines) + "\n")
        result["train_clouds"] = offset
    return result


def main(argv):
    del argv
    if not FLAGS.kitti_root or not FLAGS.out:
        raise DatasetError("--kitti_root and --out are required (see --help)")
    result = prepare(FLAGS.kitti_root, FLAGS.out, FLAGS.sequences, spacing=FLAGS.spacing,
                     pair_distance=FLAGS.pair_distance, voxel_size=FLAGS.voxel_size,
                     normals_knn=FLAGS.normals_knn, normals_radius=FLAGS.normals_radius,
                     num_points=FLAGS.num_points, random_rotate=FLAGS.random_rotate,
                     seed=FLAGS.seed, write_train=FLAGS.write_train,
                     train_spacing=FLAGS.train_spacing, positive_radius=FLAGS.positive_radius,
                     non_negative_radius=FLAGS.non_negative_radius, overwrite=FLAGS.overwrite)
    print(" ".join(f"{k}={v}" for k, v in result.items()), f"-> {FLAGS.out}")


if __name__ == "__main__":
    run_main(main)
