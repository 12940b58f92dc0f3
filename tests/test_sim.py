"""Tests of the Lidar simulator (featnet_jax/sim) and its dataset layouts."""
from __future__ import annotations

import os

import numpy as np
import pytest
from scipy.spatial import cKDTree

from featnet_jax.errors import DatasetError
from featnet_jax.geometry import make_transform, quat_to_matrix, transform_points
from featnet_jax.sim import clouds, layouts, objects, sensors
from featnet_jax.sim.generate import generate
from featnet_jax.sim.presets import PRESETS, Preset

MICRO = Preset(n_worlds=1, route_length=70.0, train_traversals=2, test_traversals=2, test_spacing=10.0,
               cluster_pairs=6, test_clouds=2, kitti_sequences=1, kitti_frames=3)


def _files(root):
    out = {}
    for d, _, fs in os.walk(root):
        for f in fs:
            if f != "COMPLETE":
                p = os.path.join(d, f)
                out[os.path.relpath(p, root)] = open(p, "rb").read()
    return out


@pytest.fixture(scope="module")
def data(tmp_path_factory):
    root = str(tmp_path_factory.mktemp("synth") / "micro")
    generate(root, MICRO, seed=3, workers=1, progress=False)
    return root


def _cloud(path):
    a = np.fromfile(path, np.float32)
    assert a.size % 6 == 0 and a.size > 0
    return a.reshape(-1, 6)


def test_presets_sizes():
    d = PRESETS["default"]
    k = int((d.route_length - d.window) // d.cloud_spacing) + 1
    assert d.n_worlds * d.train_traversals * k == 2000
    assert d.n_worlds * d.test_traversals * d.test_clouds == 200
    assert d.cluster_pairs == 5000 and d.train_traversals >= 10
    assert PRESETS["oxford"].n_worlds * PRESETS["oxford"].train_traversals * k == 20000


def test_train_layout(data):
    lines = open(os.path.join(data, "train", "train.txt")).read().strip().split("\n")
    meta = np.loadtxt(os.path.join(data, "train", "metadata.txt"), skiprows=1)
    poses = np.loadtxt(os.path.join(data, "train", "poses.txt"), skiprows=1)
    assert len(lines) == len(meta) == len(poses) == 2 * 2
    for i, line in enumerate(lines):
        rel, pos, nn = [x.strip() for x in line.split("|")]
        c = _cloud(os.path.join(data, "train", rel))
        np.testing.assert_allclose(np.linalg.norm(c[:, 3:], axis=1), 1.0, atol=1e-4)
        assert np.linalg.norm(c[:, :3], axis=1).max() <= 30.0 + 0.2  # 30 m ball (voxel averaged)
        pos = [int(x) for x in pos.split()]
        nn = [int(x) for x in nn.split()]
        assert i not in pos and set(pos) <= set(nn)
        for j in pos:  # positives from the noisy positions, < 5 m
            assert np.linalg.norm(meta[j, 1:3] - meta[i, 1:3]) < 5.0
    np.testing.assert_allclose(poses[:, [1, 6, 11]], 1.0)  # world-aligned local frames
    gps_err = np.linalg.norm(meta[:, 1:3] - poses[:, [4, 8]], axis=1)
    assert 0.0 < gps_err.max() < 10.0  # metre-level GPS noise


def test_train_clouds_exact_poses_align(data):
    """Same place, two traversals: exact poses bring the clouds together (points within 0.3 m)."""
    poses = np.loadtxt(os.path.join(data, "train", "poses.txt"), skiprows=1)
    lines = open(os.path.join(data, "train", "train.txt")).read().strip().split("\n")
    a, b = _cloud(os.path.join(data, "train", lines[0].split("|")[0].strip())), \
        _cloud(os.path.join(data, "train", lines[2].split("|")[0].strip()))
    ta, tb = poses[0, [4, 8, 12]], poses[2, [4, 8, 12]]
    d_gt, _ = cKDTree(a[:, :3]).query(b[:, :3] + (tb - ta))
    d_no, _ = cKDTree(a[:, :3]).query(b[:, :3] + (tb - ta) + [0, 0, 0.8])
    assert (d_gt < 0.3).mean() > 0.4 and (d_gt < 0.3).mean() > 2 * (d_no < 0.3).mean()


def test_test_models_groundtruth(data):
    tm = os.path.join(data, "test_models")
    rows = open(os.path.join(tm, "groundtruths.txt")).read().strip().split("\n")
    assert rows[0].split("\t") == ["idx1", "idx2", "t_1", "t_2", "t_3", "q_1", "q_2", "q_3", "q_4"]
    assert len(rows) > 1
    for r in rows[1:]:
        v = r.split("\t")
        i, j = int(v[0]), int(v[1])
        T = make_transform(quat_to_matrix(np.array(v[5:9], float)), np.array(v[2:5], float))
        c1, c2 = _cloud(os.path.join(tm, f"{i}.bin")), _cloud(os.path.join(tm, f"{j}.bin"))
        assert len(c1) == len(c2) == 16384
        assert np.linalg.norm(T[:3, 3]) < 10.0
        d, _ = cKDTree(c1[:, :3]).query(transform_points(T, c2[:, :3].astype(np.float64)))
        d0, _ = cKDTree(c1[:, :3]).query(c2[:, :3])
        assert (d < 0.3).mean() > 0.4 and (d < 0.3).mean() > (d0 < 0.3).mean() + 0.1


def test_clusters(data):
    cd = os.path.join(data, "clusters")
    rows = open(os.path.join(cd, "filenames.txt")).read().strip().split("\n")[1:]
    assert len(rows) == MICRO.cluster_pairs
    labels = [int(r.split()[-1]) for r in rows]
    assert sum(labels) == len(labels) // 2
    for r, lab in zip(rows, labels):
        a, b = [_cloud(os.path.join(cd, f)) for f in r.split()[:2]]
        assert np.linalg.norm(a[:, :3], axis=1).max() <= 4.0 + 1e-4
        d, _ = cKDTree(a[:, :3]).query(b[:, :3])
        if lab:
            assert (d < 0.3).mean() > 0.3


def test_kitti_layout(data):
    k = os.path.join(data, "kitti")
    calib = open(os.path.join(k, "sequences", "00", "calib.txt")).read()
    tr = [l for l in calib.split("\n") if l.startswith("Tr:")][0]
    Tr = np.eye(4)
    Tr[:3] = np.array(tr.split()[1:], float).reshape(3, 4)
    P = np.loadtxt(os.path.join(k, "poses", "00.txt")).reshape(-1, 3, 4)
    assert len(P) == MICRO.kitti_frames
    np.testing.assert_allclose(P[0], np.eye(4)[:3], atol=1e-9)
    scans = [np.fromfile(os.path.join(k, "sequences", "00", "velodyne", f"{i:06d}.bin"), np.float32).reshape(-1, 4)
             for i in (0, 2)]
    assert ((scans[0][:, 3] >= 0) & (scans[0][:, 3] <= 1)).all()
    Tc = np.eye(4)
    Tc[:3] = P[2]
    Tv = np.linalg.inv(Tr) @ Tc @ Tr  # velodyne 2 -> velodyne 0
    assert np.linalg.norm(Tv[:3, 3]) > 0.5
    d, _ = cKDTree(scans[0][:, :3]).query(transform_points(Tv, scans[1][:, :3].astype(np.float64)))
    d_inv, _ = cKDTree(scans[0][:, :3]).query(transform_points(np.linalg.inv(Tv), scans[1][:, :3].astype(np.float64)))
    assert np.median(d) < 0.5 * np.median(d_inv)


def test_same_seed_same_bytes_and_resume(data, tmp_path):
    other = str(tmp_path / "again")
    generate(other, MICRO, seed=3, workers=2, progress=False)
    assert _files(other) == _files(data)
    # interrupted run: a unit's record and a file missing, no COMPLETE -> resumed to the same bytes
    os.remove(os.path.join(other, "COMPLETE"))
    os.remove(os.path.join(other, ".units", "train_w00_t01.npz"))
    os.remove(os.path.join(other, "train", "w00_t01", "000.bin"))
    generate(other, MICRO, seed=3, workers=1, progress=False)
    assert _files(other) == _files(data)
    with pytest.raises(DatasetError, match="other settings"):
        generate(other, MICRO, seed=4, workers=1, progress=False)


def test_not_a_dataset_dir(tmp_path):
    (tmp_path / "x.txt").write_text("hello")
    with pytest.raises(DatasetError, match="not a synthetic dataset"):
        generate(str(tmp_path), MICRO, seed=0, workers=1, progress=False)


def test_pushbroom_geometry_and_noise():
    pb = sensors.PushBroom()
    d = pb.beam_dirs()
    assert d.shape == (541, 3)
    np.testing.assert_allclose(np.linalg.norm(d, axis=1), 1.0)
    # the scan plane contains the lateral axis and is pitched 83.5 deg from horizontal
    n = np.cross(d[0], d[270])
    n /= np.linalg.norm(n)
    assert abs(np.degrees(np.arcsin(abs(n[2]))) - (90 - 83.5)) < 1e-6
    # wall 8 m to the left: returns lie on it with ~2 cm noise
    mb = objects.MeshBuilder()
    objects.prism(mb, np.array([[-50, 8], [50, 8], [50, 8.5], [-50, 8.5]]), -5, 20)
    scene = sensors.Scene({"structure": mb.arrays()})
    poses = np.tile(np.eye(4), (20, 1, 1))
    poses[:, 0, 3] = np.arange(20) * 0.2
    pts, org, line = pb.scan(scene, poses, np.full(20, 10.0), np.random.default_rng(0))
    assert len(pts) > 100 and line.max() == 19
    assert abs(np.std(pts[:, 1]) - 0.02) < 0.005 and abs(np.mean(pts[:, 1]) - 8.0) < 0.01


def test_voxel_average_and_normals():
    rng = np.random.default_rng(0)
    p = rng.uniform(0, 2, size=(2000, 3))
    (v,) = clouds.voxel_average(p, 0.5)
    key = np.floor(p / 0.5).astype(int)
    ref = np.array([p[(key == k).all(1)].mean(0) for k in np.unique(key, axis=0)])
    np.testing.assert_allclose(v, ref, atol=1e-12)
    plane = np.c_[rng.uniform(-3, 3, size=(500, 2)), np.zeros(500)]
    n = clouds.knn_normals(plane, 9, plane + [0, 0, 1.0])
    np.testing.assert_allclose(n[:, 2], 1.0, atol=1e-6)
    n = clouds.knn_normals(plane, 9, plane - [0, 0, 1.0])
    np.testing.assert_allclose(n[:, 2], -1.0, atol=1e-6)


def test_groundtruths_writer_roundtrip(tmp_path):
    R = quat_to_matrix([0.9, 0.1, -0.2, 0.3])
    T = make_transform(R, [1.0, 2.0, 3.0])
    layouts.write_groundtruths(str(tmp_path / "g.txt"), [(0, 1, T)])
    v = open(tmp_path / "g.txt").read().strip().split("\n")[1].split("\t")
    T2 = make_transform(quat_to_matrix(np.array(v[5:9], float)), np.array(v[2:5], float))
    np.testing.assert_allclose(T2, T, atol=1e-8)
