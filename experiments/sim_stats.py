"""Realism of the simulator: synthetic test clouds beside the real Oxford example clouds.

    python -m experiments.make_synthetic --preset=tiny --out=synth_tiny
    python -m experiments.sim_stats --data=synth_tiny --real_dir=example_data
    python -m experiments.make_sensor_tests --out=data/sensor_tests --pairs=10
    python -m experiments.sim_stats --data_dir=data/sensor_tests       # one row per cell

Prints a markdown table: points per cloud, share of ground points, heights above the ground,
|n_z| distribution, nearest-neighbour spacing, and the success rate of Open3D ISS + FPFH + RANSAC
under the paper protocol (RANSAC 3-point, 1.0 m inlier threshold, <= 10,000 iterations at 99 %
confidence; success when RTE < 2 m and RRE < 5 deg) on synthetic test pairs and on random-yaw
trials of the real example pair: ``oxford_270.bin`` and ``oxford_456.bin`` of the
``example_data/`` folder of the original 3DFeat-Net repository, test case 26 of its Oxford test
set. Without that folder only the synthetic side is shown.

On a folder of per-sensor test sets (``experiments.make_sensor_tests``: cells
``<sensor>/<scene>/test_models/``) the same statistics are printed per cell, one row per (sensor,
scene) under the real pair's row, so that each sensor has its own yardstick.
"""
from __future__ import annotations

import os
import sys

import numpy as np
import open3d as o3d
from absl import flags
from scipy.spatial import cKDTree
from tqdm import tqdm

from experiments._cli import run_main
from featnet_jax.datasets.example import EXAMPLE_INDICES, EXAMPLE_Q, EXAMPLE_T
from featnet_jax.errors import DatasetError, UserError
from featnet_jax.geometry import make_transform, quat_to_matrix, random_yaw_transform, rre_deg, rte
from featnet_jax.sim.sensor_tests import find_cells

FLAGS = flags.FLAGS
flags.DEFINE_string("data", None, "synthetic dataset root (with test_models/), or a folder of "
                    "per-sensor test sets (experiments.make_sensor_tests): one row per cell")
flags.DEFINE_alias("data_dir", "data")
flags.DEFINE_string("real_dir", os.path.join(os.path.dirname(__file__), "..", "..", "shared", "data",
                                             "3dfeatnet_example"),
                    "folder of oxford_270.bin / oxford_456.bin (the original 3DFeat-Net "
                    "repository's example_data/); skipped when absent")
flags.DEFINE_integer("trials", 30, "random-yaw trials of the real pair")
flags.DEFINE_integer("max_pairs", 60, "synthetic test pairs to register (random subset; per cell "
                     "of per-sensor test sets)")
flags.DEFINE_integer("max_clouds", 40, "synthetic clouds for the statistics (per cell)")
flags.DEFINE_integer("seed", 0, "random seed")

# ground truth of the example pair: maps oxford_456 into oxford_270's frame
REAL_T = make_transform(quat_to_matrix(np.array(EXAMPLE_Q)), np.array(EXAMPLE_T))


def read_cloud(path: str) -> np.ndarray:
    a = np.fromfile(path, dtype=np.float32)
    if a.size == 0 or a.size % 6:
        raise DatasetError(f"{path}: not a float32 x y z nx ny nz cloud ({a.size} floats)")
    return a.reshape(-1, 6)


def ground_mask(cloud: np.ndarray, cell: float = 2.0) -> np.ndarray:
    """Ground points: |n_z| > 0.9 and within 0.3 m of the lowest point of their 2 m cell."""
    ij = np.floor(cloud[:, :2] / cell).astype(np.int64)
    _, inv = np.unique(ij, axis=0, return_inverse=True)
    inv = inv.ravel()
    zmin = np.full(inv.max() + 1, np.inf)
    np.minimum.at(zmin, inv, cloud[:, 2])
    return (np.abs(cloud[:, 5]) > 0.9) & (cloud[:, 2] - zmin[inv] < 0.3)


def cloud_stats(cloud: np.ndarray) -> dict:
    g = ground_mask(cloud)
    zg = np.median(cloud[g, 2]) if g.any() else np.percentile(cloud[:, 2], 5)
    h = cloud[:, 2] - zg
    nz = np.abs(cloud[:, 5])
    d, _ = cKDTree(cloud[:, :3]).query(cloud[:, :3], k=2)
    r = np.linalg.norm(cloud[:, :2] - cloud[:, :2].mean(0), axis=1)
    return {"points": len(cloud), "ground": g.mean(), "h50": np.percentile(h, 50), "h75": np.percentile(h, 75),
            "h95": np.percentile(h, 95), "h99": np.percentile(h, 99),
            "nz<0.2": (nz < 0.2).mean(), "0.2-0.8": ((nz >= 0.2) & (nz < 0.8)).mean(), "nz>0.8": (nz >= 0.8).mean(),
            "nn50": np.percentile(d[:, 1], 50), "nn90": np.percentile(d[:, 1], 90), "r_xy50": np.median(r)}


def _pcd(points):
    p = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(np.asarray(points, dtype=np.float64)))
    return p


def iss_fpfh(cloud: np.ndarray):
    """ISS keypoints (salient 0.8 m, NMS 0.5 m) and FPFH descriptors (normals 1 m, FPFH 2 m)."""
    pcd = _pcd(cloud[:, :3])
    pcd.estimate_normals(o3d.geometry.KDTreeSearchParamRadius(1.0))
    kp = o3d.geometry.keypoint.compute_iss_keypoints(pcd, salient_radius=0.8, non_max_radius=0.5,
                                                     gamma_21=0.975, gamma_32=0.975, min_neighbors=5)
    fpfh = o3d.pipelines.registration.compute_fpfh_feature(pcd, o3d.geometry.KDTreeSearchParamRadius(2.0))
    idx = cKDTree(cloud[:, :3]).query(np.asarray(kp.points))[1]
    kp_pcd = _pcd(cloud[idx, :3])
    feat = o3d.pipelines.registration.Feature()
    feat.data = np.asarray(fpfh.data)[:, idx]
    return kp_pcd, feat


def register(src: np.ndarray, dst: np.ndarray) -> np.ndarray:
    """Estimate the transform mapping ``src`` into ``dst`` (ISS + FPFH + RANSAC)."""
    ks, fs = iss_fpfh(src)
    kd, fd = iss_fpfh(dst)
    reg = o3d.pipelines.registration
    res = reg.registration_ransac_based_on_feature_matching(
        ks, kd, fs, fd, False, 1.0, reg.TransformationEstimationPointToPoint(False), 3, [],
        reg.RANSACConvergenceCriteria(10000, 0.99))
    return np.asarray(res.transformation)


def success(T_est, T_gt) -> bool:
    return rte(T_est, T_gt) < 2.0 and rre_deg(T_est, T_gt) < 5.0


def transform_cloud(T, c):
    return np.c_[c[:, :3] @ T[:3, :3].T + T[:3, 3], c[:, 3:] @ T[:3, :3].T].astype(np.float32)


def synthetic_pairs(root: str):
    gt = os.path.join(root, "test_models", "groundtruths.txt")
    if not os.path.exists(gt):
        raise DatasetError(f"{gt}: missing (run experiments.make_synthetic first; or pass the "
                           "folder of experiments.make_sensor_tests, whose cells are read)")
    pairs = []
    with open(gt) as f:
        next(f)
        for line in f:
            v = line.split("\t")
            pairs.append((int(v[0]), int(v[1]), make_transform(quat_to_matrix(np.array(v[5:9], float)),
                                                               np.array(v[2:5], float))))
    return pairs


def overlap(c1, c2, T) -> float:
    d, _ = cKDTree(c1[:, :3]).query(c2[:, :3] @ T[:3, :3].T + T[:3, 3])
    return float((d < 0.3).mean())


#: Row labels of the statistics of :func:`cloud_stats`.
LABELS = {"points": "points per cloud", "ground": "ground share",
          "h50": "height above ground, median (m)", "h75": "height above ground, 75 % (m)",
          "h95": "height above ground, 95 % (m)", "h99": "height above ground, 99 % (m)",
          "nz<0.2": "\\|n_z\\| < 0.2 (walls)", "0.2-0.8": "0.2 <= \\|n_z\\| < 0.8 (clutter)",
          "nz>0.8": "\\|n_z\\| >= 0.8 (ground, roofs)", "nn50": "NN spacing, median (m)",
          "nn90": "NN spacing, 90 % (m)", "r_xy50": "horizontal radius, median (m)"}
SHARES = ("ground", "nz<0.2", "0.2-0.8", "nz>0.8")


def _fmt(key: str, value: float) -> str:
    return ("{:.0f}" if key == "points" else "{:.1%}" if key in SHARES else "{:.2f}").format(value)


def synthetic_summary(root: str, rng: np.random.Generator) -> tuple[list[dict], list[float], float]:
    """``root/test_models/``: the statistics of up to ``--max_clouds`` clouds, the overlap of up
    to ``--max_pairs`` pairs and the ISS + FPFH + RANSAC success rate on them."""
    pairs = synthetic_pairs(root)
    tm = os.path.join(root, "test_models")
    ids = sorted({int(f[:-4]) for f in os.listdir(tm) if f.endswith(".bin")})
    pick = rng.choice(ids, size=min(FLAGS.max_clouds, len(ids)), replace=False)
    stats_rows = [cloud_stats(read_cloud(os.path.join(tm, f"{i}.bin"))) for i in pick]
    sel = rng.choice(len(pairs), size=min(FLAGS.max_pairs, len(pairs)), replace=False)
    ok, ovs = 0, []
    for s in sel:
        i, j, T = pairs[s]
        c1, c2 = read_cloud(os.path.join(tm, f"{i}.bin")), read_cloud(os.path.join(tm, f"{j}.bin"))
        ovs.append(overlap(c1, c2, T))
        ok += success(register(c2, c1), T)
    return stats_rows, ovs, ok / len(sel)


def print_cell_table(real_rows: dict, real_ov: float | None, real_succ: float | None,
                     cells: dict) -> None:
    """One row per cell ``{label: synthetic_summary(...)}`` (the real pair's first when given):
    the means of :func:`cloud_stats` over the cell's clouds, overlap and ISS + FPFH success."""
    keys = list(LABELS)
    print("Per-sensor test sets: means over each cell's clouds; " + "; ".join(
        f"{k}: {LABELS[k]}" for k in keys) + "; overlap: points within 0.3 m under ground "
        "truth; ISS+FPFH: ISS + FPFH + RANSAC success (RTE < 2 m, RRE < 5 deg; the real pair in "
        "random-yaw trials)")
    print("| cell | clouds | " + " | ".join(keys) + " | overlap | pairs (trials) | ISS+FPFH |")
    print("|---|" + "---|" * (len(keys) + 5))
    body = {name: (v, real_ov, FLAGS.trials, real_succ) for name, v in real_rows.items()}
    body.update({name: (st, float(np.mean(ovs)), len(ovs), succ)
                 for name, (st, ovs, succ) in cells.items()})
    for name, (st, ov, n, succ) in body.items():
        vals = [_fmt(k, float(np.mean([s[k] for s in st]))) for k in keys]
        print(f"| {name} | {len(st)} | " + " | ".join(vals)
              + f" | {ov:.0%} | {n} | {succ:.0%} |")


def main(argv):
    del argv
    rng = np.random.default_rng(FLAGS.seed)
    o3d.utility.random.seed(FLAGS.seed)
    o3d.utility.set_verbosity_level(o3d.utility.VerbosityLevel.Error)
    rows = {}
    real_paths = [os.path.join(FLAGS.real_dir, f"oxford_{n}.bin") for n in EXAMPLE_INDICES]
    missing = [p for p in real_paths if not os.path.isfile(p)]
    if missing and not FLAGS.data:
        raise UserError(f"{os.path.normpath(missing[0])}: the real example pair is not there and "
                        "there is no --data; pass --real_dir=FOLDER (the example_data/ folder of "
                        "the original 3DFeat-Net repository) and/or --data=SYNTHETIC_ROOT "
                        "(made by experiments.make_synthetic)")
    if missing:
        print(f"note: {os.path.normpath(missing[0])} not found: the real example pair is "
              "skipped (pass --real_dir)", file=sys.stderr)
    real_succ = real_ov = None
    if not missing:
        real = [read_cloud(p) for p in real_paths]
        rows["Oxford (real, 2 clouds)"] = [cloud_stats(c) for c in real]
        real_ov = overlap(real[0], real[1], REAL_T)
        ok = 0
        for _ in range(FLAGS.trials):
            Y = random_yaw_transform(rng)
            src = transform_cloud(Y, real[1])
            ok += success(register(src, real[0]), REAL_T @ np.linalg.inv(Y))
        real_succ = ok / FLAGS.trials
    stats_rows, synth_succ, ovs = None, None, []
    cells = find_cells(FLAGS.data) if FLAGS.data and not os.path.isdir(
        os.path.join(FLAGS.data, "test_models")) else []
    if cells:
        summaries = {f"{c.parent.name} / {c.name}": synthetic_summary(str(c), rng)
                     for c in tqdm(cells, desc="cells", unit="cell")}
        print_cell_table(rows, real_ov, real_succ, summaries)
        return
    if FLAGS.data:
        stats_rows, ovs, synth_succ = synthetic_summary(FLAGS.data, rng)
        rows[f"synthetic ({len(stats_rows)} test clouds)"] = stats_rows
    keys = list(rows[next(iter(rows))][0])
    print("| statistic | " + " | ".join(rows) + " |")
    print("|---|" + "---|" * len(rows))
    for k in keys:
        vals = []
        for v in rows.values():
            a = np.array([s[k] for s in v], dtype=float)
            vals.append(_fmt(k, a.mean()) + (f" ± {_fmt(k, a.std())}" if len(a) > 2 else ""))
        print(f"| {LABELS[k]} | " + " | ".join(vals) + " |")
    succ = [] if real_succ is None else [f"{real_succ:.0%} ({FLAGS.trials} random-yaw trials)"]
    ovl = [] if real_ov is None else [f"{real_ov:.0%}"]
    if synth_succ is not None:
        succ.append(f"{synth_succ:.0%} ({len(ovs)} pairs)")
        ovl.append(f"{np.mean(ovs):.0%}")
    print("| pair overlap (points within 0.3 m under ground truth) | " + " | ".join(ovl) + " |")
    print("| ISS + FPFH + RANSAC success (RTE < 2 m, RRE < 5 deg) | " + " | ".join(succ) + " |")


if __name__ == "__main__":
    run_main(main)
