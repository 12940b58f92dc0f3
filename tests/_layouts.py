"""Writers of tiny dataset layouts with known geometry, for the dataset / pipeline tests.

All randomness from a seeded ``np.random.Generator``; every writer returns what it wrote
(poses, positions, transforms) so that tests can check the readers against it.
"""
from __future__ import annotations

from pathlib import Path

import numpy as np

from featnet_jax.geometry import make_transform, matrix_to_quat, rotation_z


def _small_rotation(rng, sigma=0.05):
    ax, ay = sigma * rng.standard_normal(2)
    cx, sx, cy, sy = np.cos(ax), np.sin(ax), np.cos(ay), np.sin(ay)
    Rx = np.array([[1, 0, 0], [0, cx, -sx], [0, sx, cx]])
    Ry = np.array([[cy, 0, sy], [0, 1, 0], [-sy, 0, cy]])
    return Ry @ Rx


def random_pose(rng, position) -> np.ndarray:
    """A ``(4, 4)`` pose: random yaw, small tilt, at ``position (3,)``."""
    return make_transform(rotation_z(rng.uniform(0, 2 * np.pi)) @ _small_rotation(rng), position)


def to_local(P: np.ndarray, world: np.ndarray) -> np.ndarray:
    """World points ``(N, 3)`` -> frame of pose ``P`` (frame -> world)."""
    return (world - P[:3, 3]) @ P[:3, :3]


def six_columns(xyz: np.ndarray, rng) -> np.ndarray:
    """``(N, 3)`` -> ``(N, 6)`` float32 with random unit normals."""
    n = rng.standard_normal(xyz.shape)
    n /= np.linalg.norm(n, axis=1, keepdims=True)
    return np.concatenate([xyz, n], axis=1).astype(np.float32)


def write_bin(path: Path, arr: np.ndarray) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    np.ascontiguousarray(arr, dtype=np.float32).tofile(path)


def write_train_layout(root, num_places=6, place_spacing=30.0, clouds_per_place=2,
                       points_per_place=300, with_poses=True, seed=0) -> dict:
    """``root/train/`` with clouds of ``num_places`` places ``place_spacing`` m apart along x.

    The clouds of one place are ~2 m apart (positives, < 5 m) and hold exactly the same world
    points (a 6 m box around the place) in their own randomly posed frames; neighbouring places
    (30 m) are non-negatives (< 50 m); farther ones negatives. Returns ``poses (C, 4, 4)``,
    ``positions (C, 3)``, ``world`` (list of per-place world points), ``place (C,)``.
    """
    rng = np.random.default_rng(seed)
    root = Path(root)
    tdir = root / "train"
    poses, place, lines, worlds = [], [], [], []
    for k in range(num_places):
        centre = np.array([k * place_spacing, 0.0, 0.0])
        world = centre + rng.uniform(-6, 6, size=(points_per_place, 3))
        worlds.append(world)
        for j in range(clouds_per_place):
            P = random_pose(rng, centre + np.array([2.0 * j, 0.5 * j, 0.0]))
            i = len(poses)
            write_bin(tdir / "clouds" / f"{i}.bin", six_columns(to_local(P, world), rng))
            poses.append(P)
            place.append(k)
    poses = np.stack(poses)
    pos = poses[:, :3, 3]
    d = np.linalg.norm(pos[:, None] - pos[None], axis=-1)
    for i in range(len(poses)):
        p = [j for j in range(len(poses)) if j != i and d[i, j] < 5.0]
        n = [j for j in range(len(poses)) if j != i and d[i, j] < 50.0]
        lines.append(f"clouds/{i}.bin | {' '.join(map(str, p))} | {' '.join(map(str, n))}")
    (tdir / "train.txt").write_text("\n".join(lines) + "\n")
    meta = ["idx x y z"] + [f"{i} {x:.3f} {y:.3f} {z:.3f}" for i, (x, y, z) in enumerate(pos)]
    (tdir / "metadata.txt").write_text("\n".join(meta) + "\n")
    if with_poses:
        rows = ["idx r00 r01 r02 t0 r10 r11 r12 t1 r20 r21 r22 t2"]
        rows += [f"{i} " + " ".join(f"{v:.9f}" for v in P[:3].ravel()) for i, P in enumerate(poses)]
        (tdir / "poses.txt").write_text("\n".join(rows) + "\n")
    return {"poses": poses, "positions": pos, "world": worlds, "place": np.array(place),
            "distances": d}


def write_clusters_layout(root, num_pairs=4, points=50, seed=1) -> list[int]:
    """``root/clusters/`` with ``num_pairs`` pairs, alternating labels 1, 0; returns labels."""
    rng = np.random.default_rng(seed)
    cdir = Path(root) / "clusters"
    labels, lines = [], ["file_0 file_1 label"]
    for i in range(num_pairs):
        label = 1 - i % 2
        for s in (0, 1):
            write_bin(cdir / f"{i}_{s}.bin", six_columns(rng.uniform(-4, 4, (points, 3)), rng))
        lines.append(f"{i}_0.bin {i}_1.bin {label}")
        labels.append(label)
    (cdir / "filenames.txt").write_text("\n".join(lines) + "\n")
    return labels


def write_test_layout(root, num_pairs=3, points=200, seed=2) -> list[tuple[int, int, np.ndarray]]:
    """``root/test_models/`` with pairs (2k, 2k+1) of one world seen from two random poses.

    Returns ``[(idx1, idx2, T)]`` where T maps cloud idx2 into idx1's frame.
    """
    rng = np.random.default_rng(seed)
    tdir = Path(root) / "test_models"
    rows, out = ["idx1\tidx2\tt_1\tt_2\tt_3\tq_1\tq_2\tq_3\tq_4"], []
    for k in range(num_pairs):
        world = rng.uniform(-10, 10, (points, 3))
        P1 = random_pose(rng, rng.uniform(-3, 3, 3))
        P2 = random_pose(rng, rng.uniform(-3, 3, 3))
        i1, i2 = 2 * k, 2 * k + 1
        write_bin(tdir / f"{i1}.bin", six_columns(to_local(P1, world), rng))
        write_bin(tdir / f"{i2}.bin", six_columns(to_local(P2, world), rng))
        T = np.linalg.solve(P1, P2)
        q = matrix_to_quat(T[:3, :3])
        rows.append("\t".join([str(i1), str(i2)] + [f"{v:.9f}" for v in T[:3, 3]]
                              + [f"{v:.9f}" for v in q]))
        out.append((i1, i2, T))
    (tdir / "groundtruths.txt").write_text("\n".join(rows) + "\n")
    return out


def write_oxford_layout(root, with_poses=True, seed=0) -> dict:
    """All three parts: ``train/``, ``clusters/``, ``test_models/``."""
    info = write_train_layout(root, with_poses=with_poses, seed=seed)
    info["cluster_labels"] = write_clusters_layout(root, seed=seed + 1)
    info["test_pairs"] = write_test_layout(root, seed=seed + 2)
    return info


def write_fake_kitti(root, sequence="00", num_frames=40, step=1.3, seed=3,
                     num_world=6000) -> dict:
    """A raw KITTI odometry root: a static world of random points in a 120 x 30 m strip, a
    velodyne moving ``step`` m a frame along a gently curving path, a random ``Tr``.

    Writes ``sequences/XX/velodyne/NNNNNN.bin`` (x y z reflectance), ``sequences/XX/calib.txt``
    and ``poses/XX.txt`` (camera poses ``Tr @ V_i @ Tr^-1`` with ``V_i`` relative to frame 0).
    Returns ``velo_poses (F, 4, 4)`` (frame i -> frame 0) and ``Tr``.
    """
    rng = np.random.default_rng(seed)
    root = Path(root)
    seq = root / "sequences" / sequence
    world = np.concatenate([
        rng.uniform([-10, -15, -2], [110, 15, -1.8], (num_world // 2, 3)),   # ground
        rng.uniform([-10, 8, -2], [110, 9, 6], (num_world // 4, 3)),         # wall left
        rng.uniform([-10, -9, -2], [110, -8, 6], (num_world // 4, 3)),       # wall right
    ])
    Tr = random_pose(rng, rng.uniform(-0.5, 0.5, 3))
    yaw = np.cumsum(np.full(num_frames, 0.01))
    yaw -= yaw[0]
    xy = np.cumsum(step * np.stack([np.cos(yaw), np.sin(yaw)], 1), axis=0)
    xy -= xy[0]
    world_poses = np.stack([make_transform(rotation_z(a), [x, y, 0.0])
                            for a, (x, y) in zip(yaw, xy)])
    V = np.linalg.solve(world_poses[0], world_poses)  # frame i -> frame 0
    lines = []
    for i, P in enumerate(world_poses):
        local = to_local(P, world)
        local = local[np.linalg.norm(local, axis=1) < 50.0]
        scan = np.concatenate([local, rng.uniform(0, 1, (len(local), 1))], 1)
        write_bin(seq / "velodyne" / f"{i:06d}.bin", scan)
        cam = Tr @ V[i] @ np.linalg.inv(Tr)
        lines.append(" ".join(f"{v:.12e}" for v in cam[:3].ravel()))
    (root / "poses").mkdir(parents=True, exist_ok=True)
    (root / "poses" / f"{sequence}.txt").write_text("\n".join(lines) + "\n")
    P0 = "P0: " + " ".join(["7.0e+02", "0", "6.0e+02", "0"] + ["0"] * 8)
    (seq / "calib.txt").write_text(
        P0 + "\nTr: " + " ".join(f"{v:.12e}" for v in Tr[:3].ravel()) + "\n")
    return {"velo_poses": V, "Tr": Tr, "world": world, "world_poses": world_poses}
