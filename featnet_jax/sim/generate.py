"""Dataset generation: drives of procedural worlds written in the 3DFeat-Net layouts.

Work is split into units (one traversal of one world, the clusters of one world, one KITTI
sequence). Each unit draws its randomness from ``np.random.default_rng([seed, ...unit id])`` only,
so results do not depend on the number of workers or on the order of execution, and writes its
files atomically followed by a record ``.units/<name>.npz``: a resumed run skips units whose
record exists. The index files and the ``COMPLETE`` marker are written last.

Output (``out/``): ``train/`` (``train.txt``, ``metadata.txt`` noisy GPS, ``poses.txt`` exact,
``wWW_tTT/KKK.bin``), ``clusters/`` (``filenames.txt``, ``{i}_{0,1}.bin``), ``test_models/``
(``{idx}.bin``, ``groundtruths.txt``), ``kitti/`` (``sequences/XX/velodyne/*.bin``,
``sequences/XX/calib.txt``, ``poses/XX.txt``), ``COMPLETE`` (JSON summary).
"""
from __future__ import annotations

import ctypes
import dataclasses
import json
import multiprocessing as mp
import os
import signal
import sys
import time

import numpy as np
from scipy.spatial import cKDTree
from tqdm import tqdm

from featnet_jax.errors import DatasetError
from featnet_jax.geometry import make_transform, rotation_z
from featnet_jax.io import write_bin
from featnet_jax.sim import clouds, layouts
from featnet_jax.sim.completion import MARKER, SETTINGS
from featnet_jax.sim.presets import Preset
from featnet_jax.sim.sensors import PushBroom, Scene, Spinning
from featnet_jax.sim.trajectory import make_drive
from featnet_jax.sim.world import World, build_world

VERSION = 2
#: Pole of the AR(1) INS pose error of the line scans (mean-reverting over ~100 lines).
INS_ERROR_POLE = 0.99
MARGIN = 60.0           # road before/after the drivable route, m
WORLD_OFFSET = 10000.0  # worlds are placed 10 km apart in the (GPS) coordinates of the index files
TEST_POINTS = 16384     # test clouds are downsampled to this many points (paper protocol)
CLUSTER_RADIUS = 4.0
MIN_CLUSTER_POINTS = 100

_WORLD_CACHE: dict = {}


@dataclasses.dataclass(frozen=True)
class Job:
    out: str
    seed: int
    preset: Preset


def _world(job: Job, w: int) -> World:
    key = (job.seed, w, job.preset.route_length)
    if key not in _WORLD_CACHE:
        _WORLD_CACHE.clear()
        ws = int(np.random.SeedSequence([job.seed, w]).generate_state(1)[0])
        _WORLD_CACHE[key] = build_world(ws, job.preset.route_length, MARGIN)
    return _WORLD_CACHE[key]


def _offset(w: int) -> np.ndarray:
    return np.array([WORLD_OFFSET * w, 0.0, 0.0])


def ar1(x: np.ndarray, pole: float) -> np.ndarray:
    """AR(1) recursion along axis 0, ``y[n] = x[n] + pole * y[n - 1]`` (``y[-1] = 0``): bit for bit
    ``scipy.signal.lfilter([1], [1, -pole], x, axis=0)``, without scipy.signal's import (about
    1 s, most of ``register --demo``'s simulator import: benchmarks/cli_startup.py)."""
    y = np.empty_like(x)
    acc = np.zeros(x.shape[1:], x.dtype)
    for n in range(len(x)):
        acc = x[n] + pole * acc
        y[n] = acc
    return y


def scan_stream(world: World, rng: np.random.Generator, s0: float, s1: float
                ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Push-broom line scans of one traversal of ``world`` from route distance ``s0`` to ``s1``
    (metres) -> ``(world points (P, 3), sensor origins (P, 3), route distance (P,))``, metres."""
    scene = Scene({**world.static, **world.traversal_meshes(rng)})
    drive = make_drive(world, rng, s0, s1, PushBroom.rate_hz)
    pts, org, line = PushBroom().scan(scene, drive.poses, drive.speed, rng)
    # INS error: the line scans are placed with slightly wrong (mean-reverting AR(1)) poses
    err = ar1(rng.normal(0, [0.004, 0.004, 0.002, 4e-5], size=(len(drive.s), 4)), INS_ERROR_POLE)
    e = err[line]
    c = drive.poses[line, :3, 3]
    cy, sy = np.cos(e[:, 3]), np.sin(e[:, 3])

    def move(x):
        d = x - c
        return np.c_[cy * d[:, 0] - sy * d[:, 1], sy * d[:, 0] + cy * d[:, 1], d[:, 2]] + c + e[:, :3]

    return move(pts), move(org), drive.s[line]


def scan_windows(stream: tuple[np.ndarray, np.ndarray, np.ndarray], starts, window: float):
    """One cloud per start of :func:`scan_stream`'s points scanned within route distance
    ``[start, start + window)`` metres: yields :func:`clouds.assemble`'s ``(cloud (M, 6) float32
    in a local frame, centre (3,) of that frame in the world)``."""
    pts, org, s = stream
    order = np.argsort(s, kind="stable")
    pts, org, s = pts[order], org[order], s[order]
    for a in starts:
        i, j = np.searchsorted(s, [a, a + window])
        if j - i < 1000:
            raise DatasetError(f"simulated window at s={a:.0f} m has only {j - i} points")
        yield clouds.assemble(pts[i:j], org[i:j])


def _gps_noise(rng: np.random.Generator, n: int) -> np.ndarray:
    """Metre-level GPS/INS error of a traversal's clouds: bias + slow walk + white noise, ``(n,3)``."""
    bias = rng.normal(0, [1.0, 1.0, 0.5])
    walk = np.cumsum(rng.normal(0, 0.3, size=(n, 3)), axis=0) * [1, 1, 0.3]
    return bias + walk + rng.normal(0, [0.3, 0.3, 0.2], size=(n, 3))


def n_train_clouds(p: Preset) -> int:
    return int((p.route_length - p.window) // p.cloud_spacing) + 1


def n_test_clouds(p: Preset) -> int:
    return min(p.test_clouds, int((p.route_length - p.window - 5.0) // p.test_spacing) + 1)


def _record(job: Job, name: str) -> str:
    return os.path.join(job.out, ".units", name + ".npz")


# --------------------------------------------------------------------------- units


def unit_train(job: Job, w: int, j: int) -> None:
    p = job.preset
    world = _world(job, w)
    rng = np.random.default_rng([job.seed, w, j, 0])
    K = n_train_clouds(p)
    starts = MARGIN + p.cloud_spacing * np.arange(K)
    stream = scan_stream(world, rng, MARGIN - 1.0, MARGIN + p.route_length + 1.0)
    rels, centres = [], []
    for k, (cloud, c) in enumerate(scan_windows(stream, starts, p.window)):
        rel = f"w{w:02d}_t{j:02d}/{k:03d}.bin"
        write_bin(os.path.join(job.out, "train", rel), cloud)
        rels.append(rel)
        centres.append(c)
    centres = np.asarray(centres) + _offset(w)
    noisy = centres + _gps_noise(rng, K)
    layouts.write_npz(_record(job, f"train_w{w:02d}_t{j:02d}"), rels=np.asarray(rels), centres=centres,
                      noisy=noisy)


def unit_test(job: Job, w: int, jt: int) -> None:
    p = job.preset
    world = _world(job, w)
    j = p.train_traversals + jt
    rng = np.random.default_rng([job.seed, w, j, 1])
    K = n_test_clouds(p)
    span = (K - 1) * p.test_spacing + p.window + 5.0
    start = MARGIN + np.random.default_rng([job.seed, w, 9]).uniform(0, max(0.0, p.route_length - span))
    starts = start + rng.uniform(0, 5.0) + p.test_spacing * np.arange(K)
    stream = scan_stream(world, rng, start - 1.0, start + span + 1.0)
    idxs, centres, rots = [], [], []
    for k, (cloud, c) in enumerate(scan_windows(stream, starts, p.window)):
        idx = (w * p.test_traversals + jt) * K + k
        R = rotation_z(rng.uniform(0, 2 * np.pi))
        if len(cloud) > TEST_POINTS:
            cloud = cloud[np.sort(rng.choice(len(cloud), TEST_POINTS, replace=False))]
        out = np.c_[cloud[:, :3] @ R.T, cloud[:, 3:] @ R.T]
        write_bin(os.path.join(job.out, "test_models", f"{idx}.bin"), out)
        idxs.append(idx)
        centres.append(c + _offset(w))
        rots.append(R)
    layouts.write_npz(_record(job, f"test_w{w:02d}_t{jt:02d}"), idx=np.asarray(idxs), centres=np.asarray(centres),
                      rots=np.asarray(rots), traversal=np.full(K, j), world=np.full(K, w))


def _cluster_counts(p: Preset) -> list[int]:
    base, rem = divmod(p.cluster_pairs, p.n_worlds)
    return [base + (1 if w < rem else 0) for w in range(p.n_worlds)]


def unit_clusters(job: Job, w: int) -> None:
    """Cluster pairs of world ``w``: even local index = matching (same place, two traversals),
    odd = non-matching (>= 20 m apart); each cluster centred at its keypoint, cropped to 4 m."""
    p = job.preset
    counts = _cluster_counts(p)
    first = int(sum(counts[:w]))
    rng = np.random.default_rng([job.seed, w, 7])
    recs = [np.load(_record(job, f"train_w{w:02d}_t{j:02d}")) for j in range(p.train_traversals)]
    cache: dict = {}

    def cloud(j, k):
        if (j, k) not in cache:
            if len(cache) > 200:
                cache.clear()
            rel = str(recs[j]["rels"][k])
            cache[(j, k)] = np.fromfile(os.path.join(job.out, "train", rel), np.float32).reshape(-1, 6)
        return cache[(j, k)]

    centres = [r["centres"] for r in recs]
    K = len(centres[0])
    labels = []
    for i in range(counts[w]):
        match = i % 2 == 0
        for _ in range(1000):
            ja, ka = int(rng.integers(p.train_traversals)), int(rng.integers(K))
            A = cloud(ja, ka)
            wgt = np.where(np.abs(A[:, 5]) < 0.8, 1.0, 0.3)
            pa = A[rng.choice(len(A), p=wgt / wgt.sum()), :3]
            P = pa + centres[ja][ka]
            others = [j for j in range(p.train_traversals) if j != ja]
            jb = int(rng.choice(others)) if others else ja
            if match:
                kb = int(np.argmin(np.linalg.norm(centres[jb] - P, axis=1)))
                if np.linalg.norm(centres[jb][kb] - P) > 30.0 - CLUSTER_RADIUS:
                    continue
                pb = P - centres[jb][kb]
            else:
                kb = int(rng.integers(K))
                B = cloud(jb, kb)
                pb = B[rng.integers(len(B)), :3]
                if np.linalg.norm(pb + centres[jb][kb] - P) < 20.0:
                    continue
            ca = clouds.crop_ball(A, pa, CLUSTER_RADIUS)
            cb = clouds.crop_ball(cloud(jb, kb), pb, CLUSTER_RADIUS)
            if len(ca) >= MIN_CLUSTER_POINTS and len(cb) >= MIN_CLUSTER_POINTS:
                break
        else:
            raise DatasetError(f"could not sample cluster pair {first + i} in world {w}")
        write_bin(os.path.join(job.out, "clusters", f"{first + i}_0.bin"), ca)
        write_bin(os.path.join(job.out, "clusters", f"{first + i}_1.bin"), cb)
        labels.append(int(match))
    layouts.write_npz(_record(job, f"clusters_w{w:02d}"), labels=np.asarray(labels, dtype=np.int64))


def unit_kitti(job: Job, q: int) -> None:
    """Raw KITTI odometry sequence ``q`` from the spinning sensor (~1 m between frames)."""
    p = job.preset
    w = q % p.n_worlds
    world = _world(job, w)
    rng = np.random.default_rng([job.seed, 1000 + q])
    scene = Scene({**world.static, **world.traversal_meshes(rng)})
    drive = make_drive(world, rng, MARGIN, MARGIN + p.route_length, 10.0, speed_range=(8.0, 12.0))
    n = min(p.kitti_frames, len(drive.s))
    sensor = Spinning()
    seq = os.path.join(job.out, "kitti", "sequences", f"{q:02d}")
    velo_poses = []
    for i in range(n):
        V = drive.poses[i] @ make_transform(np.eye(3), [0.0, 0.0, sensor.mount_z])
        pts, refl = sensor.scan(scene, drive.poses[i], rng)
        write_bin(os.path.join(seq, "velodyne", f"{i:06d}.bin"), np.c_[pts, refl])
        velo_poses.append(V)
    layouts.write_kitti_calib(os.path.join(seq, "calib.txt"))
    layouts.write_text(os.path.join(seq, "times.txt"), [f"{t:.6e}" for t in drive.times[:n]])
    layouts.write_kitti_poses(os.path.join(job.out, "kitti", "poses", f"{q:02d}.txt"),
                              layouts.kitti_camera_poses(np.asarray(velo_poses)))
    layouts.write_npz(_record(job, f"kitti_{q:02d}"), n=np.asarray(n))


def _run(args) -> str:
    job, kind, a = args
    {"train": unit_train, "test": unit_test, "clusters": unit_clusters, "kitti": unit_kitti}[kind](job, *a)
    return kind


def _unit_name(kind, a) -> str:
    if kind == "train":
        return f"train_w{a[0]:02d}_t{a[1]:02d}"
    if kind == "test":
        return f"test_w{a[0]:02d}_t{a[1]:02d}"
    if kind == "clusters":
        return f"clusters_w{a[0]:02d}"
    return f"kitti_{a[0]:02d}"


# --------------------------------------------------------------------------- driver


PR_SET_PDEATHSIG = 1   # prctl(2) option (linux/prctl.h): a signal for when the parent dies


def _init_worker(parent: int) -> None:
    """Set-up of a pool worker: Ctrl-C is the parent's to handle (leaving the pool terminates
    its workers), and on Linux the worker gets SIGTERM, whose default action ends it quietly,
    when the parent dies (``kill -9`` included), instead of finishing its unit and dying on a
    ``BrokenPipeError`` traceback when it sends the result."""
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    if sys.platform.startswith("linux"):
        ctypes.CDLL(None).prctl(PR_SET_PDEATHSIG, signal.SIGTERM)
        if os.getppid() != parent:   # the parent died before prctl took effect
            os._exit(0)


def run_units(run, todo: list, workers: int, bar) -> None:
    """``run(unit)`` for every unit of ``todo``: in a fork pool of ``workers`` processes (set up
    by :func:`_init_worker`) when there are more than one of both, else in this process; ``bar``
    (a tqdm bar) advanced once per finished unit. Each unit writes its own files and record."""
    if workers > 1 and len(todo) > 1:
        ctx = mp.get_context("fork")
        with ctx.Pool(min(workers, len(todo)), _init_worker, (os.getpid(),)) as pool:
            for _ in pool.imap_unordered(run, todo):
                bar.update()
    else:
        for u in todo:
            run(u)
            bar.update()


def _config(job: Job) -> dict:
    return {"version": VERSION, "seed": job.seed, "preset": dataclasses.asdict(job.preset)}


def generate(out: str, preset: Preset, seed: int, workers: int = 2, progress: bool = True) -> dict:
    """Generate (or resume) the dataset in ``out``; returns the summary written to ``out/COMPLETE``."""
    job = Job(os.path.abspath(out), int(seed), preset)
    cfg = _config(job)
    marker = os.path.join(job.out, MARKER)
    cfg_path = os.path.join(job.out, SETTINGS)
    if os.path.exists(cfg_path):
        with open(cfg_path) as f:
            old = json.load(f)
        if old != cfg:
            raise DatasetError(f"{out} holds a dataset made with other settings ({cfg_path}); "
                               "delete it or choose another --out")
        if os.path.exists(marker):
            with open(marker) as f:
                return json.load(f)
    elif os.path.isdir(job.out) and os.listdir(job.out):
        raise DatasetError(f"{out} exists, is not empty and is not a synthetic dataset; choose another --out")
    os.makedirs(os.path.join(job.out, ".units"), exist_ok=True)
    layouts.write_text(cfg_path, [json.dumps(cfg, sort_keys=True)])
    t0 = time.time()
    p = preset
    phase1 = ([("train", (w, j)) for w in range(p.n_worlds) for j in range(p.train_traversals)]
              + [("test", (w, j)) for w in range(p.n_worlds) for j in range(p.test_traversals)]
              + [("kitti", (q,)) for q in range(p.kitti_sequences)])
    phase1.sort(key=lambda u: (u[1][0] % p.n_worlds, u[0] != "train"))
    phase2 = [("clusters", (w,)) for w in range(p.n_worlds)]
    for name, units in (("drives", phase1), ("clusters", phase2)):
        todo = [(job, k, a) for k, a in units if not os.path.exists(_record(job, _unit_name(k, a)))]
        if not todo:
            continue
        bar = tqdm(total=len(units), initial=len(units) - len(todo), desc=name, disable=not progress)
        run_units(_run, todo, workers, bar)
        bar.close()
    summary = _write_indices(job)
    summary["seconds"] = round(time.time() - t0, 1)
    summary["config"] = cfg
    layouts.write_text(marker, [json.dumps(summary, sort_keys=True)])
    return summary


def _write_indices(job: Job) -> dict:
    p = job.preset
    rels, noisy, centres = [], [], []
    for w in range(p.n_worlds):
        for j in range(p.train_traversals):
            r = np.load(_record(job, f"train_w{w:02d}_t{j:02d}"))
            rels += [str(x) for x in r["rels"]]
            noisy.append(r["noisy"])
            centres.append(r["centres"])
    noisy = np.concatenate(noisy)
    centres = np.concatenate(centres)
    poses = np.tile(np.eye(4), (len(centres), 1, 1))
    poses[:, :3, 3] = centres
    layouts.write_train_index(os.path.join(job.out, "train"), rels, noisy, poses)
    # test pairs: clouds of different test traversals of the same world, centres < 10 m apart
    recs = [np.load(_record(job, f"test_w{w:02d}_t{j:02d}")) for w in range(p.n_worlds)
            for j in range(p.test_traversals)]
    idx = np.concatenate([r["idx"] for r in recs])
    c = np.concatenate([r["centres"] for r in recs])
    R = np.concatenate([r["rots"] for r in recs])
    trav = np.concatenate([r["traversal"] for r in recs])
    pairs = []
    tree = cKDTree(c)
    for a, b in sorted(tree.query_pairs(10.0)):
        if trav[a] == trav[b]:
            continue
        i1, i2 = (a, b) if idx[a] < idx[b] else (b, a)
        # p_i = R_i (x - c_i)  =>  p_1 = R_1 R_2^T p_2 + R_1 (c_2 - c_1)
        T = make_transform(R[i1] @ R[i2].T, R[i1] @ (c[i2] - c[i1]))
        pairs.append((int(idx[i1]), int(idx[i2]), T))
    pairs.sort(key=lambda x: (x[0], x[1]))
    layouts.write_groundtruths(os.path.join(job.out, "test_models", "groundtruths.txt"), pairs)
    labels = np.concatenate([np.load(_record(job, f"clusters_w{w:02d}"))["labels"] for w in range(p.n_worlds)])
    layouts.write_cluster_index(os.path.join(job.out, "clusters", "filenames.txt"), labels.tolist())
    return {"train_clouds": len(rels), "test_clouds": int(len(idx)), "test_pairs": len(pairs),
            "cluster_pairs": int(len(labels)), "kitti_sequences": p.kitti_sequences}
