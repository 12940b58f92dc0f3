"""Writers of the 3DFeat-Net dataset layouts (REFERENCE.md "Data formats", ARCHITECTURE.md).

Every file is written atomically (temporary file + ``os.replace``), so an interrupted run never
leaves a truncated file under its final name.
"""
from __future__ import annotations

import io
import os

import numpy as np
from scipy.spatial import cKDTree

from featnet_jax.geometry import matrix_to_quat


def write_atomic(path: str, data: bytes) -> None:
    os.makedirs(os.path.dirname(path) or ".", exist_ok=True)
    tmp = f"{path}.tmp{os.getpid()}"
    with open(tmp, "wb") as f:
        f.write(data)
    os.replace(tmp, path)


def write_npz(path: str, **arrays) -> None:
    buf = io.BytesIO()
    np.savez(buf, **arrays)
    write_atomic(path, buf.getvalue())


def write_text(path: str, lines: list[str]) -> None:
    write_atomic(path, ("\n".join(lines) + "\n").encode())


def _f(x) -> str:
    return f"{float(x):.6f}"


def write_train_index(train_dir: str, rel_paths: list[str], noisy: np.ndarray, poses: np.ndarray,
                      pos_radius: float = 5.0, nonneg_radius: float = 50.0) -> None:
    """``train.txt`` (positives < 5 m, non-negatives < 50 m, from the noisy positions
    ``noisy (N,3)``), ``metadata.txt`` (noisy positions) and ``poses.txt`` (exact ``poses (N,4,4)``)."""
    tree = cKDTree(noisy[:, :2])
    lines = []
    for i, rel in enumerate(rel_paths):
        pos = sorted(j for j in tree.query_ball_point(noisy[i, :2], pos_radius) if j != i)
        nn = sorted(j for j in tree.query_ball_point(noisy[i, :2], nonneg_radius) if j != i)
        lines.append(f"{rel} | {' '.join(map(str, pos))} | {' '.join(map(str, nn))}")
    write_text(os.path.join(train_dir, "train.txt"), lines)
    write_text(os.path.join(train_dir, "metadata.txt"),
               ["idx x y z"] + [f"{i} {_f(p[0])} {_f(p[1])} {_f(p[2])}" for i, p in enumerate(noisy)])
    pl = ["idx r00 r01 r02 t0 r10 r11 r12 t1 r20 r21 r22 t2"]
    for i, T in enumerate(poses):
        pl.append(f"{i} " + " ".join(_f(x) for x in np.asarray(T)[:3, :4].ravel()))
    write_text(os.path.join(train_dir, "poses.txt"), pl)


def write_groundtruths(path: str, pairs: list[tuple[int, int, np.ndarray]]) -> None:
    """Tab-separated ``idx1 idx2 t_1 t_2 t_3 q_1 q_2 q_3 q_4`` (wxyz); T maps idx2 into idx1."""
    lines = ["\t".join(["idx1", "idx2", "t_1", "t_2", "t_3", "q_1", "q_2", "q_3", "q_4"])]
    for i, j, T in pairs:
        q = matrix_to_quat(T[:3, :3])
        lines.append("\t".join([str(i), str(j)] + [f"{x:.9f}" for x in T[:3, 3]] + [f"{x:.9f}" for x in q]))
    write_text(path, lines)


def write_cluster_index(path: str, labels: list[int]) -> None:
    lines = ["cluster0 cluster1 match"] + [f"{i}_0.bin {i}_1.bin {int(l)}" for i, l in enumerate(labels)]
    write_text(path, lines)


# KITTI odometry: velodyne -> camera 0 (rectified) extrinsics of the form used by the dataset
KITTI_TR = np.array([[0.0, -1.0, 0.0, 0.0],
                     [0.0, 0.0, -1.0, -0.08],
                     [1.0, 0.0, 0.0, -0.27],
                     [0.0, 0.0, 0.0, 1.0]])
KITTI_P = np.array([[718.856, 0.0, 607.1928, 0.0], [0.0, 718.856, 185.2157, 0.0], [0.0, 0.0, 1.0, 0.0]])


def write_kitti_calib(path: str) -> None:
    lines = []
    for k, tx in enumerate([0.0, -386.1448, 0.0, 0.0]):
        P = KITTI_P.copy()
        P[0, 3] = tx
        lines.append(f"P{k}: " + " ".join(f"{x:.12e}" for x in P.ravel()))
    lines.append("Tr: " + " ".join(f"{x:.12e}" for x in KITTI_TR[:3].ravel()))
    write_text(path, lines)


def kitti_camera_poses(velo_poses: np.ndarray) -> np.ndarray:
    """Velodyne poses ``(n,4,4)`` (velo -> world) -> KITTI ``poses/XX.txt`` rows: camera i -> camera 0,
    ``P_i = Tr inv(V_0) V_i inv(Tr)`` (so that ``T_velo = inv(Tr) P_i Tr``)."""
    inv0 = np.linalg.inv(velo_poses[0])
    Tr_inv = np.linalg.inv(KITTI_TR)
    return np.stack([KITTI_TR @ inv0 @ V @ Tr_inv for V in velo_poses])


def write_kitti_poses(path: str, cam_poses: np.ndarray) -> None:
    write_text(path, [" ".join(f"{x:.12e}" for x in P[:3].ravel()) for P in cam_poses])
