"""KITTI odometry: readers of the raw layout and of the layout ``experiments.prepare_kitti`` writes.

Raw odometry layout under ``kitti_root`` (docs/ARCHITECTURE.md "Dataset layouts"):
``sequences/XX/velodyne/NNNNNN.bin`` (float32 ``x y z reflectance``), ``sequences/XX/calib.txt``
(a line ``Tr: 12 numbers``, velodyne -> camera), ``poses/XX.txt`` (12 numbers a line: the pose of
camera frame i in camera frame 0). Velodyne poses: ``T_velo = Tr^-1 * T_cam * Tr``
(REFERENCE.md "KITTI preparation").

The prepared layout is the Oxford test layout (``test_models/{idx}.bin`` + ``groundtruths.txt``)
plus ``test_models/metadata.txt`` (``idx sequence frame x y z``) and, with ``--write_train``, a
``train/`` layout (train.txt, poses.txt, metadata.txt); :class:`KittiDataset` reads it.
"""
from __future__ import annotations

import os
from pathlib import Path

import numpy as np

from featnet_jax.datasets.base import read_layout_bin, register, require_dir
from featnet_jax.datasets.oxford import OxfordDataset
from featnet_jax.errors import DatasetError, PointCloudError


@register("kitti")
class KittiDataset(OxfordDataset):
    """Prepared KITTI (``experiments.prepare_kitti`` output): same parts as the Oxford layout."""

    name = "kitti"


def read_kitti_calib(path: str | os.PathLike) -> np.ndarray:
    """``calib.txt`` -> ``Tr (4, 4)`` float64 (velodyne -> camera 0) from its ``Tr:`` line."""
    path = Path(path)
    if not path.is_file():
        raise DatasetError(f"{path}: missing KITTI calibration file (needs a line 'Tr: 12 numbers')")
    for lineno, line in enumerate(path.read_text().splitlines(), start=1):
        if line.startswith("Tr:") or line.startswith("Tr_velo_to_cam:"):
            toks = line.split(":", 1)[1].split()
            try:
                v = np.array([float(t) for t in toks])
            except ValueError:
                raise DatasetError(f"{path}:{lineno}: non-numeric value in the Tr line") from None
            if v.size != 12:
                raise DatasetError(f"{path}:{lineno}: Tr needs 12 numbers, got {v.size}")
            T = np.eye(4)
            T[:3] = v.reshape(3, 4)
            return T
    raise DatasetError(f"{path}: no 'Tr:' line (velodyne-to-camera calibration) in the file")


def read_kitti_poses(path: str | os.PathLike) -> np.ndarray:
    """``poses/XX.txt`` -> ``(F, 4, 4)`` float64 camera poses (camera i -> camera 0)."""
    path = Path(path)
    if not path.is_file():
        raise DatasetError(
            f"{path}: missing KITTI ground-truth poses (odometry poses exist for sequences 00-10)")
    poses = []
    for lineno, line in enumerate(path.read_text().splitlines(), start=1):
        if not line.strip():
            continue
        try:
            v = np.array([float(t) for t in line.split()])
        except ValueError:
            raise DatasetError(f"{path}:{lineno}: non-numeric value in the pose line") from None
        if v.size != 12:
            raise DatasetError(f"{path}:{lineno}: expected 12 numbers (3x4 pose), got {v.size}")
        T = np.eye(4)
        T[:3] = v.reshape(3, 4)
        poses.append(T)
    if not poses:
        raise DatasetError(f"{path}: no poses in the file")
    return np.stack(poses)


def read_velodyne(path: str | os.PathLike) -> np.ndarray:
    """Raw velodyne scan ``.bin`` -> ``(N, 4)`` float32 ``x y z reflectance``."""
    return read_layout_bin(path, cols=4)


class KittiRawSequence:
    """One sequence of the raw odometry layout: scans, calibration, velodyne poses.

    Attributes:
      name: sequence name (``"08"``).
      scans: sorted list of the ``velodyne/*.bin`` paths.
      Tr: (4, 4) velodyne -> camera calibration.
      velo_poses: (F, 4, 4) pose of velodyne frame i in velodyne frame 0,
        ``Tr^-1 @ T_cam_i @ Tr``.
    """

    def __init__(self, kitti_root: str | os.PathLike, name: str):
        root = Path(kitti_root)
        self.name = name
        seq_dir = require_dir(root / "sequences" / name, f"KITTI sequence {name}")
        velo_dir = require_dir(seq_dir / "velodyne", f"velodyne scans of sequence {name}")
        self.scans = sorted(velo_dir.glob("*.bin"))
        if not self.scans:
            raise DatasetError(f"{velo_dir}: no .bin scans")
        self.Tr = read_kitti_calib(seq_dir / "calib.txt")
        cam = read_kitti_poses(root / "poses" / f"{name}.txt")
        if len(cam) != len(self.scans):
            raise DatasetError(
                f"{root / 'poses' / f'{name}.txt'}: {len(cam)} poses but {len(self.scans)} scans "
                f"in {velo_dir}")
        Tr_inv = np.linalg.inv(self.Tr)
        self.velo_poses = Tr_inv @ cam @ self.Tr

    def __len__(self) -> int:
        return len(self.scans)

    def load_scan(self, frame: int) -> np.ndarray:
        """``(N, 4)`` float32 ``x y z reflectance`` of frame ``frame``."""
        return read_velodyne(self.scans[frame])


def list_sequences(kitti_root: str | os.PathLike) -> list[str]:
    """Names of the sequences under ``kitti_root/sequences`` that have ground-truth poses."""
    root = Path(kitti_root)
    seq = require_dir(root / "sequences", "KITTI odometry sequences/XX/velodyne")
    require_dir(root / "poses", "KITTI ground-truth poses/XX.txt")
    return sorted(p.name for p in seq.iterdir()
                  if p.is_dir() and (root / "poses" / f"{p.name}.txt").is_file())


# ---- preparation (what the original MATLAB did; experiments/prepare_kitti.py) --------------

def select_keyframes(positions: np.ndarray, spacing: float) -> np.ndarray:
    """Keep a frame every ``spacing`` metres of trajectory: ``positions (F, 3)`` -> indices.

    Frame 0, then for every multiple k * spacing of the travelled path length the first frame at
    or beyond it (so the spacing does not drift; a stationary car adds no frames).
    """
    positions = np.asarray(positions, dtype=np.float64)
    if len(positions) == 0:
        return np.zeros(0, dtype=np.int64)
    s = np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(positions, axis=0), axis=1))])
    marks = np.arange(0.0, s[-1] + 1e-9, spacing)
    return np.unique(np.searchsorted(s, marks - 1e-9, side="left")).astype(np.int64)


def preprocess_scan(xyz: np.ndarray, voxel_size: float = 0.2, normals_knn: int = 9,
                    normals_radius: float = 0.0, source: str = "scan") -> np.ndarray:
    """Raw scan ``(N, 3)`` -> ``(M, 6)`` float32 ``x y z nx ny nz``: Open3D VoxelGrid
    (``voxel_size`` m, points of a voxel averaged), normals from the ``normals_knn`` nearest
    neighbours (or within ``normals_radius`` m when > 0), oriented towards the sensor (origin)."""
    import open3d as o3d

    if len(xyz) == 0:
        raise PointCloudError(f"{source}: empty scan")
    pc = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(np.asarray(xyz, dtype=np.float64)))
    if voxel_size > 0:
        pc = pc.voxel_down_sample(voxel_size)
    param = (o3d.geometry.KDTreeSearchParamHybrid(radius=normals_radius, max_nn=max(normals_knn, 30))
             if normals_radius > 0 else o3d.geometry.KDTreeSearchParamKNN(knn=normals_knn))
    pc.estimate_normals(param)
    pc.orient_normals_towards_camera_location(np.zeros(3))
    return np.concatenate([np.asarray(pc.points), np.asarray(pc.normals)], 1).astype(np.float32)


def near_pairs(positions: np.ndarray, max_distance: float) -> list[tuple[int, int]]:
    """``(i, j)``, ``i < j``, with ``||p_i - p_j|| < max_distance`` (positions ``(K, 3)``)."""
    from scipy.spatial import cKDTree

    pairs = cKDTree(positions).query_pairs(max_distance - 1e-9, output_type="ndarray")
    return sorted((int(min(a, b)), int(max(a, b))) for a, b in pairs)
