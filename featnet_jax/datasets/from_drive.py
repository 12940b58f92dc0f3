"""A training set from your own drive (issue 30): a folder of scans and a trajectory -> the
Oxford training layout that ``experiments.train --dataset=oxford`` reads (``datasets/oxford.py``).

The original's Oxford clouds (REFERENCE.md "Data formats of the original") are push-broom line
scans accumulated over 60 m of travel, centred on their points' mean, cropped to a 30 m ball,
voxel-averaged at 0.2 m, with normals from 9 neighbours, a new one every 10 m; the positives
(< 5 m) and non-negatives (< 50 m) of ``train.txt`` come from GPS/INS positions. A spinning
Lidar's scan already is such a cloud, so here each training cloud is **one scan** (or, with
``accumulate > 1`` and orientations in the trajectory, that scan and the ones before it mapped
into its frame by the poses):

* cropped to a 30 m ball about the sensor (the scan's origin: a scan is centred on its sensor
  rather than on its points' mean; the training pipeline crops 20 m about the same origin);
* voxel-averaged at 0.2 m and given normals from 9 neighbours facing the sensor
  (:func:`featnet_jax.datasets.kitti.preprocess_scan`, as ``experiments.prepare_kitti``);
* written as float32 ``x y z nx ny nz`` in the scan's own frame (no pose needed): the network
  expects z up, so the sensor should be mounted level (or the scans levelled first);
* kept when it has at least ``min_points`` points, else skipped (counted, with the reason).

A new cloud starts every ``spacing_m`` m (default :data:`DEFAULT_SPACING_M` = 2 m, as
``prepare_kitti --train_spacing``) of horizontal distance from the last one by the positions.
Not the original's 10 m: its positives come from the many traversals of one route, 10 m apart
within a traversal; one drive's positives are mostly its own neighbours, and at 2 m each cloud
has about four within 5 m along its pass, plus those of the passes that revisit it.

Positions alone suffice: they only give the 5 m / 50 m labels (horizontal distances, as
``sim/layouts.write_train_index``). With orientations (a KITTI, TUM or CSV-with-quaternion
trajectory) the set also gets ``train/poses.txt`` (the trajectory's poses, so ``weak+pose``
losses can be used) and validation cluster pairs ``clusters/`` (:func:`cluster_pairs`).
Positions alone with ``track_poses``: ``train/poses.txt`` holds the rough poses a GPS track
gives (``trajectories.track_poses``: the positions, level, yaw the direction of travel over
:data:`TRACK_HEADING_BASELINE_M`), so that a pose loss with a tolerance as wide as their errors
can use them; no cluster pairs (validation needs exact poses).

Layout under ``out``::

    .training_set.json      settings, written first (a rerun with other settings is refused)
    train/clouds/NNNNNN.bin one cloud per kept scan (NNNNNN: the scan's index in name order)
    train/train.txt         path | positives | non-negatives (0-based line indices)
    train/metadata.txt      idx x y z: the scan's position (the cloud's origin)
    train/scans.txt         idx scan-index scan-file: where each cloud came from
    train/poses.txt         only with orientations (or track_poses): idx + the 3x4 pose,
                            cloud frame -> world
    clusters/               only with orientations: filenames.txt, {i}_0.bin, {i}_1.bin
    COMPLETE                written last: the summary (JSON)

Resumable: a rerun skips the clouds already written (and the scans already found too sparse,
``.skipped/``); the index files are written after every cloud, ``COMPLETE`` last, so an
interrupted run has no ``train.txt`` and never looks finished.
"""
from __future__ import annotations

import hashlib
import json
import os
import time
import warnings
from pathlib import Path
from typing import Sequence

import numpy as np
from scipy.spatial import cKDTree
from tqdm import tqdm

from featnet_jax.datasets.kitti import preprocess_scan
from featnet_jax.datasets.oxford import cluster_file_names
from featnet_jax.errors import UserError
from featnet_jax.io import clean_points, read_point_cloud, write_bin
from featnet_jax.trajectories import Trajectory, relative, track_poses as gps_track_poses

#: Bumped when a change alters the bytes written for the same settings.
VERSION = 1
KIND = "drive_training_set"
SETTINGS_FILE = ".training_set.json"
MARKER = "COMPLETE"
CLOUD_DIR = "clouds"
SKIP_DIR = ".skipped"
#: Horizontal travel between training clouds, m (module docstring).
DEFAULT_SPACING_M = 2.0
#: The original's Oxford clouds: 30 m ball, 0.2 m VoxelGrid, normals from 9 neighbours.
CROP_RADIUS_M = 30.0
VOXEL_M = 0.2
NORMALS_KNN = 9
#: Fewest points of a training cloud after the VoxelGrid (the simulator's sensor tests' rule).
MIN_CLOUD_POINTS = 1000
#: Weak labels (paper Sec. 4): positives within tau_p, non-negatives within tau_n, m.
POSITIVE_RADIUS_M = 5.0
NON_NEGATIVE_RADIUS_M = 50.0
#: Validation cluster pairs: 4 m balls (the original's clusters/), at least this many points.
CLUSTER_RADIUS_M = 4.0
#: Horizontal travel, metres, over which ``track_poses`` takes a cloud's yaw from the GPS
#: positions (their ~0.3 m white noise then tilts it by ~2 deg, not ~10 deg at 2 m spacing).
TRACK_HEADING_BASELINE_M = 10.0
MIN_CLUSTER_POINTS = 100
#: A matching pair's two clouds have sensors at most this far apart, m (KITTI's test pairs).
MATCH_DISTANCE_M = 10.0
#: A non-matching pair's two centres are at least this far apart in the world, m.
NON_MATCH_DISTANCE_M = 20.0
DEFAULT_CLUSTER_PAIRS = 1000
#: Draws of a cluster pair before giving it up.
PAIR_ATTEMPTS = 200
#: Bytes per row of a written cloud (float32 x y z nx ny nz).
ROW_BYTES = 24
#: Training clouds kept in memory while the cluster pairs are cut.
CACHED_CLOUDS = 64


# ------------------------------------------------------------------------ poses of the scans


def scan_poses(trajectory: Trajectory, num_scans: int, times: np.ndarray | None = None,
               source: str = "the trajectory") -> np.ndarray:
    """The pose of each scan, ``(num_scans, 4, 4)`` float64, sensor -> world.

    Without ``times``: one pose per scan, in order (the counts must agree). With ``times``
    (``(num_scans,)`` s, the scans' stamps): the trajectory interpolated at them (positions
    linearly, rotations by slerp); every stamp must lie within the trajectory's. A KITTI pose
    file has no stamps: with ``times`` it must still hold one pose per scan.

    Raises:
      UserError: a count mismatch, a KITTI trajectory (no stamps) with ``times``, or stamps
        outside the trajectory's span.
    """
    poses = np.asarray(trajectory.poses, np.float64)
    if times is None:
        if len(poses) != num_scans:
            raise UserError(f"{source} has {len(poses)} poses but there are {num_scans} scans; "
                            "give one pose per scan (in the scans' name order), or the scans' "
                            "timestamps to interpolate the trajectory at them")
        return poses
    times = np.asarray(times, np.float64).ravel()
    if len(times) != num_scans:
        raise UserError(f"{len(times)} scan timestamps for {num_scans} scans: give one a scan")
    if trajectory.format == "kitti":
        if len(poses) == num_scans:     # one pose per scan already: the stamps add nothing
            return poses
        raise UserError(f"{source} is a KITTI pose file, which has no timestamps, with "
                        f"{len(poses)} poses for {num_scans} scans; give one pose per scan, or "
                        "a TUM / CSV trajectory to interpolate at the scans' times")
    stamps = np.asarray(trajectory.stamps, np.float64)
    if len(stamps) < 2 or np.any(np.diff(stamps) <= 0):
        raise UserError(f"{source}: interpolating at the scans' times needs at least two poses "
                        "with strictly increasing timestamps")
    outside = (times < stamps[0]) | (times > stamps[-1])
    if outside.any():
        k = int(np.argmax(outside))
        raise UserError(f"{int(outside.sum())} scan timestamps lie outside {source}'s "
                        f"{stamps[0]:.6f} .. {stamps[-1]:.6f} s (the first: scan {k} at "
                        f"{times[k]:.6f} s); the stamps must share one clock")
    from scipy.spatial.transform import Rotation, Slerp

    out = np.tile(np.eye(4), (len(times), 1, 1))
    for c in range(3):
        out[:, c, 3] = np.interp(times, stamps, poses[:, c, 3])
    out[:, :3, :3] = Slerp(stamps, Rotation.from_matrix(poses[:, :3, :3]))(times).as_matrix()
    return out


def select_clouds(positions: np.ndarray, spacing_m: float) -> np.ndarray:
    """Indices of the scans that start a training cloud: the first scan, then each scan at
    least ``spacing_m`` m (horizontally) from the last one kept (a stop adds none; 0: all)."""
    xy = np.asarray(positions, np.float64)[:, :2]
    if len(xy) == 0:
        return np.zeros(0, np.int64)
    keep, last = [0], xy[0]
    for i in range(1, len(xy)):
        if np.linalg.norm(xy[i] - last) >= spacing_m:
            keep.append(i)
            last = xy[i]
    return np.asarray(keep, np.int64)


# ------------------------------------------------------------------------ clouds and labels


def make_cloud(points: np.ndarray, crop_radius: float = CROP_RADIUS_M, voxel: float = VOXEL_M,
               normals_knn: int = NORMALS_KNN, source: str = "scan") -> np.ndarray:
    """Sensor-frame points ``(N, 3)`` -> training cloud ``(M, 6)`` float32 ``x y z nx ny nz``:
    the ``crop_radius`` ball about the sensor (the origin), VoxelGrid ``voxel`` m, normals from
    ``normals_knn`` neighbours facing the sensor. ``(0, 6)`` when nothing is in the ball."""
    p = np.asarray(points, np.float64)
    p = p[np.linalg.norm(p, axis=1) <= crop_radius]
    if len(p) < 3:
        return np.zeros((0, 6), np.float32)
    return preprocess_scan(p, voxel_size=voxel, normals_knn=normals_knn, source=source)


def weak_labels(positions: np.ndarray, positive_radius: float = POSITIVE_RADIUS_M,
                non_negative_radius: float = NON_NEGATIVE_RADIUS_M
                ) -> tuple[list[list[int]], list[list[int]]]:
    """Per cloud the sorted indices of its positives (horizontal distance <= ``positive_radius``)
    and non-negatives (<= ``non_negative_radius``), itself excluded."""
    xy = np.asarray(positions, np.float64)[:, :2]
    tree = cKDTree(xy)
    pos, nonneg = [], []
    for i in range(len(xy)):
        pos.append(sorted(j for j in tree.query_ball_point(xy[i], positive_radius) if j != i))
        nonneg.append(sorted(j for j in tree.query_ball_point(xy[i], non_negative_radius)
                             if j != i))
    return pos, nonneg


def triplet_anchors(positives: list[list[int]], non_negatives: list[list[int]]) -> np.ndarray:
    """Clouds that anchor a triplet: at least one positive and at least one negative (a cloud
    that is neither itself, a positive nor a non-negative), as ``OxfordDataset.valid_anchors``."""
    n = len(positives)
    return np.asarray([i for i in range(n) if positives[i]
                       and n - len(set(positives[i]) | set(non_negatives[i]) | {i}) > 0],
                      np.int64)


def _write_text(path: str, lines: list[str]) -> None:
    """``lines`` to ``path`` atomically (a temporary file, then ``os.replace``; parents made),
    as ``sim/layouts.write_text``."""
    os.makedirs(os.path.dirname(path) or ".", exist_ok=True)
    tmp = f"{path}.tmp{os.getpid()}"
    with open(tmp, "w") as f:
        f.write("\n".join(lines) + "\n")
    os.replace(tmp, path)


def _f(x: float) -> str:
    return f"{float(x):.6f}"


def write_index(train_dir: str | os.PathLike, rels: list[str], positions: np.ndarray,
                positives: list[list[int]], non_negatives: list[list[int]],
                poses: np.ndarray | None, sources: list[tuple[int, str]]) -> None:
    """``train.txt``, ``metadata.txt``, ``scans.txt`` and, with ``poses``, ``poses.txt``
    (the formats of ``sim/layouts.write_train_index``; no poses.txt without orientations), each
    written atomically."""
    d = os.fspath(train_dir)
    _write_text(os.path.join(d, "train.txt"), [
        f"{rel} | {' '.join(map(str, p))} | {' '.join(map(str, n))}"
        for rel, p, n in zip(rels, positives, non_negatives)])
    _write_text(os.path.join(d, "metadata.txt"), ["idx x y z"] + [
        f"{i} {_f(p[0])} {_f(p[1])} {_f(p[2])}" for i, p in enumerate(positions)])
    _write_text(os.path.join(d, "scans.txt"), ["idx scan file"] + [
        f"{i} {k} {name}" for i, (k, name) in enumerate(sources)])
    if poses is not None:
        _write_text(os.path.join(d, "poses.txt"),
                           ["idx r00 r01 r02 t0 r10 r11 r12 t1 r20 r21 r22 t2"] + [
                               f"{i} " + " ".join(f"{x:.9f}" for x in T[:3, :4].ravel())
                               for i, T in enumerate(poses)])


# ------------------------------------------------------------------------ cluster pairs


def _crop(cloud: np.ndarray, centre: np.ndarray, R: np.ndarray, radius: float) -> np.ndarray:
    """Rows of ``cloud (N, 6)`` within ``radius`` of ``centre``, re-centred on it and rotated
    by ``R (3, 3)`` (points and normals)."""
    rows = cloud[np.linalg.norm(cloud[:, :3] - centre, axis=1) <= radius].astype(np.float64)
    return np.c_[(rows[:, :3] - centre) @ R.T, rows[:, 3:6] @ R.T].astype(np.float32)


def cluster_pairs(clouds: Sequence[np.ndarray], poses: np.ndarray, num_pairs: int,
                  seed: int = 0, radius: float = CLUSTER_RADIUS_M,
                  min_points: int = MIN_CLUSTER_POINTS, max_range: float = CROP_RADIUS_M
                  ) -> list[tuple[np.ndarray, np.ndarray, int]]:
    """Validation cluster pairs ``[(cluster0 (n0, 6), cluster1 (n1, 6), label)]`` cut from the
    training clouds by their poses: even pairs match (a point of cloud a, preferring walls and
    objects over the ground, and the same world point in another cloud whose sensor is within
    :data:`MATCH_DISTANCE_M`), odd pairs do not (points of any two clouds at least
    :data:`NON_MATCH_DISTANCE_M` apart in the world). Both clusters are balls of ``radius``
    centred at the point, in the axes of cloud a's frame (the second cloud's rows rotated into
    them), each with at least ``min_points`` rows and centred within ``max_range - radius`` of
    its sensor. Pairs that cannot be drawn in :data:`PAIR_ATTEMPTS` tries are left out.

    Args:
      clouds: the training clouds, ``(N_k, 6)`` in their sensor frames (any sequence: a list,
        or the written files read on demand).
      poses: ``(K, 4, 4)`` their poses, sensor -> world.
    """
    rng = np.random.default_rng([int(seed), 0x30])
    K = len(clouds)
    t = poses[:, :3, 3]
    near = cKDTree(t).query_ball_point(t, MATCH_DISTANCE_M)
    reach = max_range - radius
    out = []
    for p in range(num_pairs):
        match = p % 2 == 0
        for _ in range(PAIR_ATTEMPTS):
            a = int(rng.integers(K))
            A = clouds[a]
            inside = np.flatnonzero(np.linalg.norm(A[:, :3], axis=1) <= reach)
            if not inside.size:
                continue
            w = np.where(np.abs(A[inside, 5]) < 0.8, 1.0, 0.3)
            pa = A[inside[rng.choice(inside.size, p=w / w.sum())], :3].astype(np.float64)
            world = poses[a, :3, :3] @ pa + poses[a, :3, 3]
            if match:
                others = [j for j in near[a] if j != a]
                if not others:
                    continue
                b = int(others[rng.integers(len(others))])
                pb = poses[b, :3, :3].T @ (world - poses[b, :3, 3])
            else:
                b = int(rng.integers(K))
                pb = clouds[b][rng.integers(len(clouds[b])), :3].astype(np.float64)
                if np.linalg.norm(poses[b, :3, :3] @ pb + poses[b, :3, 3] - world) \
                        < NON_MATCH_DISTANCE_M:
                    continue
            if np.linalg.norm(pb) > reach:
                continue
            ca = _crop(A, pa, np.eye(3), radius)
            cb = _crop(clouds[b], pb, poses[a, :3, :3].T @ poses[b, :3, :3], radius)
            if len(ca) >= min_points and len(cb) >= min_points:
                out.append((ca, cb, int(match)))
                break
    return out


# ------------------------------------------------------------------------ the whole set


def _digest(*parts) -> str:
    h = hashlib.sha256()
    for part in parts:
        h.update(part if isinstance(part, bytes) else str(part).encode())
    return h.hexdigest()[:16]


def _settings(scans: Sequence[Path], poses: np.ndarray, orientation: bool, params: dict
              ) -> dict:
    listing = "\n".join(f"{p.name} {p.stat().st_size}" for p in scans)
    s = {"version": VERSION, "kind": KIND, "num_scans": len(scans),
         "scans_digest": _digest(listing),
         "poses_digest": _digest(np.round(poses[:, :3, :] if orientation else poses[:, :3, 3],
                                          6).tobytes()),
         "orientation": bool(orientation), **params}
    return json.loads(json.dumps(s, sort_keys=True))


def _check_out(out: Path, settings: dict) -> dict | None:
    """The stored summary of a finished set of ``settings`` in ``out``, None for a fresh or
    interrupted one; ``UserError`` when ``out`` holds something else."""
    path = out / SETTINGS_FILE
    if path.is_file():
        try:
            old = json.loads(path.read_text())
        except ValueError:
            old = None
        if old != settings:
            diff = (sorted(k for k in set(old) | set(settings) if old.get(k) != settings.get(k))
                    if isinstance(old, dict) else ["unreadable"])
            raise UserError(f"{out} holds a training set made with other settings (differing: "
                            f"{', '.join(diff)}; {path}); delete it or choose another output "
                            "folder")
        if (out / MARKER).is_file():
            return json.loads((out / MARKER).read_text())
        return None
    if out.is_dir() and any(out.iterdir()):
        raise UserError(f"{out} exists, is not empty and is not a training set of "
                        "make_training_set; choose another output folder")
    return None


def _read_scan(path: Path, cols: int | None) -> np.ndarray | None:
    """``(N, 3)`` float64 finite points of a scan file, None for an empty (0-byte) file."""
    if path.is_file() and path.stat().st_size == 0:
        return None
    pc = read_point_cloud(path, cols=cols)
    points, _ = clean_points(pc.points, None, pc.path, min_points=0)
    return points


class _Clouds:
    """The written training clouds ``(N_k, 6)`` by index, read on demand with the last
    :data:`CACHED_CLOUDS` kept (a long drive's clouds need not fit in memory)."""

    def __init__(self, paths: list[Path]):
        self.paths, self._cache = paths, {}

    def __len__(self) -> int:
        return len(self.paths)

    def __getitem__(self, k: int) -> np.ndarray:
        if k not in self._cache:
            if len(self._cache) >= CACHED_CLOUDS:
                self._cache.pop(next(iter(self._cache)))
            self._cache[k] = np.fromfile(self.paths[k], np.float32).reshape(-1, 6)
        return self._cache[k]


def _valid_cloud(path: Path) -> bool:
    return path.is_file() and path.stat().st_size > 0 and path.stat().st_size % ROW_BYTES == 0


def make_training_set(scans: Sequence[str | os.PathLike], trajectory: Trajectory,
                      out: str | os.PathLike, *, times: np.ndarray | None = None,
                      spacing_m: float = DEFAULT_SPACING_M, crop_radius: float = CROP_RADIUS_M,
                      voxel: float = VOXEL_M, normals_knn: int = NORMALS_KNN,
                      min_points: int = MIN_CLOUD_POINTS, accumulate: int = 1,
                      positive_radius: float = POSITIVE_RADIUS_M,
                      non_negative_radius: float = NON_NEGATIVE_RADIUS_M,
                      num_cluster_pairs: int = DEFAULT_CLUSTER_PAIRS, seed: int = 0,
                      cols: int | None = None, progress: bool = True,
                      source: str = "the trajectory", track_poses: bool = False) -> dict:
    """Write (or resume, or find finished) the training set of ``scans`` in ``out``.

    Args:
      scans: the scan files, in order (``loop_closure.closure.list_scans`` lists a folder).
      trajectory: its poses (``trajectories.read_trajectory``): one per scan, or any number
        with ``times``; positions alone (``orientation`` False) suffice.
      out: the output folder (created). times: ``(len(scans),)`` s, the scans' stamps.
      spacing_m: horizontal travel between training clouds, m (0: every scan).
      crop_radius / voxel / normals_knn: the cloud's ball about the sensor, VoxelGrid leaf and
        normals' neighbours (the original's 30 m, 0.2 m, 9).
      min_points: clouds with fewer points (after the VoxelGrid) are skipped.
      accumulate: scans per cloud: the kept scan and the ``accumulate - 1`` scans before it,
        mapped into its frame by the poses (needs orientations).
      positive_radius / non_negative_radius: the weak labels' tau_p and tau_n, m.
      num_cluster_pairs: validation cluster pairs (with orientations only; 0: none).
      seed: of the cluster pairs. cols: columns of ``.bin`` scans (None: inferred).
      source: how messages name the trajectory (its file).
      track_poses: positions only: write ``train/poses.txt`` with the rough poses of the GPS
        track (``trajectories.track_poses``), for a pose loss tolerant of their errors.

    Returns:
      The summary (also in ``out/COMPLETE``): ``clouds``, ``scans``, ``skipped`` (reason ->
      count), ``triplet_anchors`` (clouds with a positive and a negative), ``positive_pairs``,
      ``clouds_without_positive``, ``cluster_pairs``, ``poses_written``, ``pose_source``
      (``"trajectory"``, ``"gps_track"`` or None), ``route_length_m``,
      ``settings``, ``seconds``; ``finished_before`` True when ``out`` was already complete.

    Raises:
      UserError: no scans, a count mismatch, bad settings, an unreadable scan (naming it),
        ``accumulate > 1`` without orientations, ``track_poses`` with them, or ``out``
        holding something else.
    """
    t0 = time.time()
    scans = [Path(p) for p in scans]
    if not scans:
        raise UserError("no scans given")
    if not spacing_m >= 0:
        raise UserError(f"spacing must be >= 0 m, got {spacing_m}")
    if not (crop_radius > 0 and voxel >= 0 and normals_knn >= 3 and min_points >= 1):
        raise UserError(f"need crop_radius > 0, voxel >= 0, normals_knn >= 3 and min_points >= 1"
                        f" (got {crop_radius}, {voxel}, {normals_knn}, {min_points})")
    if not 0 < positive_radius < non_negative_radius:
        raise UserError(f"need 0 < positive radius < non-negative radius, got {positive_radius}"
                        f" and {non_negative_radius}")
    if accumulate < 1:
        raise UserError(f"accumulate must be >= 1 scan, got {accumulate}")
    orientation = bool(trajectory.orientation)
    if accumulate > 1 and not orientation:
        raise UserError(f"accumulating {accumulate} scans needs their orientations; {source} "
                        "holds positions only (use accumulate 1)")
    if track_poses and orientation:
        raise UserError(f"track poses are for positions-only trajectories; {source} has "
                        "orientations (its own poses are written without it)")
    if num_cluster_pairs < 0:
        raise UserError(f"cluster pairs must be >= 0, got {num_cluster_pairs}")
    poses = scan_poses(trajectory, len(scans), times, source)
    positions = poses[:, :3, 3]
    params = {"spacing_m": float(spacing_m), "crop_radius": float(crop_radius),
              "voxel": float(voxel), "normals_knn": int(normals_knn),
              "min_points": int(min_points), "accumulate": int(accumulate),
              "positive_radius": float(positive_radius),
              "non_negative_radius": float(non_negative_radius),
              "cluster_pairs": int(num_cluster_pairs) if orientation else 0, "seed": int(seed),
              "cols": cols}
    if track_poses:      # only then: sets written before the option keep their settings
        params["track_poses_baseline_m"] = TRACK_HEADING_BASELINE_M
    out = Path(out)
    settings = _settings(scans, poses, orientation, params)
    done = _check_out(out, settings)
    if done is not None:
        return {**done, "finished_before": True}
    _write_text(str(out / SETTINGS_FILE), [json.dumps(settings, sort_keys=True)])

    train_dir, skip_dir = out / "train", out / SKIP_DIR
    keep = select_clouds(positions, spacing_m)
    reason_low = (f"fewer than {min_points} points within {crop_radius:g} m after the "
                  f"{voxel:g} m VoxelGrid")
    with tqdm(total=len(keep), desc="training clouds", unit="cloud",
              disable=not progress) as bar:
        for i in keep:
            path = train_dir / CLOUD_DIR / f"{i:06d}.bin"
            mark = skip_dir / f"{i:06d}.txt"
            if _valid_cloud(path) or mark.is_file():
                bar.update()
                continue
            parts = []
            for j in range(max(0, i - accumulate + 1), i + 1):
                pts = _read_scan(scans[j], cols)
                if pts is not None and len(pts):
                    T = relative(poses, i, j)        # scan j's frame -> scan i's (identity: j == i)
                    parts.append(pts if j == i else pts @ T[:3, :3].T + T[:3, 3])
            if not parts:
                _write_text(str(mark), ["empty scan (no points)"])
            else:
                cloud = make_cloud(np.concatenate(parts), crop_radius, voxel, normals_knn,
                                   source=str(scans[i]))
                if len(cloud) < min_points:
                    _write_text(str(mark), [reason_low])
                else:
                    write_bin(path, cloud)
            bar.update()

    kept = [int(i) for i in keep if _valid_cloud(train_dir / CLOUD_DIR / f"{i:06d}.bin")]
    skipped: dict[str, int] = {}
    for i in keep:
        mark = skip_dir / f"{i:06d}.txt"
        if mark.is_file():
            reason = mark.read_text().strip()
            skipped[reason] = skipped.get(reason, 0) + 1
    if not kept:
        raise UserError(f"none of the {len(keep)} scans chosen every {spacing_m:g} m gave a "
                        f"training cloud ({'; '.join(f'{n}: {r}' for r, n in skipped.items())})"
                        "; lower the minimum point count or check the scans")
    pos_k = positions[kept]
    positives, non_negatives = weak_labels(pos_k, positive_radius, non_negative_radius)
    anchors = triplet_anchors(positives, non_negatives)
    rels = [f"{CLOUD_DIR}/{i:06d}.bin" for i in kept]
    if orientation:
        written, pose_source = poses[kept], "trajectory"
    elif track_poses:    # the track's yaw over the drive's order, then the kept clouds'
        written, pose_source = gps_track_poses(positions, TRACK_HEADING_BASELINE_M)[kept], \
            "gps_track"
    else:
        written, pose_source = None, None
    write_index(train_dir, rels, pos_k, positives, non_negatives, written,
                [(i, scans[i].name) for i in kept])

    labels = []
    if orientation and num_cluster_pairs and len(kept) > 1:
        pairs = cluster_pairs(_Clouds([train_dir / rel for rel in rels]), poses[kept],
                              num_cluster_pairs, seed, max_range=crop_radius)
        for k, (ca, cb, label) in enumerate(pairs):
            f0, f1 = cluster_file_names(k)
            write_bin(out / "clusters" / f0, ca)
            write_bin(out / "clusters" / f1, cb)
            labels.append(label)
        if labels:
            _write_text(str(out / "clusters" / "filenames.txt"), ["cluster0 cluster1 match"] + [
                f"{' '.join(cluster_file_names(k))} {label}" for k, label in enumerate(labels)])
    step = np.linalg.norm(np.diff(positions[:, :2], axis=0), axis=1)
    summary = {"clouds": len(kept), "scans": len(scans), "chosen_scans": int(len(keep)),
               "skipped": dict(sorted(skipped.items())),
               "triplet_anchors": int(len(anchors)),
               "positive_pairs": int(sum(len(p) for p in positives) // 2),
               "clouds_without_positive": int(sum(not p for p in positives)),
               "cluster_pairs": len(labels), "matching_cluster_pairs": int(sum(labels)),
               "poses_written": written is not None, "pose_source": pose_source,
               "route_length_m": round(float(step.sum()), 2), "settings": settings,
               "seconds": round(time.time() - t0, 1)}
    if not len(anchors):
        warnings.warn(f"{out}: no cloud has both a positive (<= {positive_radius:g} m) and a "
                      f"negative (> {non_negative_radius:g} m): training has no triplets; a "
                      "longer drive, or a smaller spacing, gives some")
    _write_text(str(out / MARKER), [json.dumps(summary, sort_keys=True)])
    return {**summary, "finished_before": False}
