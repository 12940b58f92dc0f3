"""experiments.prepare_kitti on a tiny fake KITTI root with a known trajectory."""
from __future__ import annotations

import subprocess
import sys

import numpy as np
import pytest
from scipy.spatial import cKDTree

from _layouts import write_fake_kitti
from experiments.prepare_kitti import prepare
from featnet_jax.datasets import KittiDataset, get_dataset
from featnet_jax.datasets import pipeline as pl
from featnet_jax.datasets.kitti import near_pairs, read_kitti_calib, select_keyframes
from featnet_jax.errors import DatasetError


@pytest.fixture(scope="module")
def fake(tmp_path_factory):
    root = tmp_path_factory.mktemp("kitti")
    info = write_fake_kitti(root)
    out = tmp_path_factory.mktemp("prepared")
    res = prepare(root, out, ["0"], write_train=True, progress=False)
    return root, out, info, res


def test_keyframes_and_pairs():
    pos = np.stack([np.arange(0, 35, 1.5), np.zeros(24), np.zeros(24)], 1)
    keep = select_keyframes(pos, 10.0)
    np.testing.assert_array_equal(keep, [0, 7, 14, 20])   # first frame at/after 0, 10, 20, 30 m
    assert len(select_keyframes(np.zeros((5, 3)), 10.0)) == 1          # stationary: one frame
    p = np.array([[0, 0, 0], [9.9, 0, 0], [10.5, 0, 0], [30, 0, 0.0]])
    assert near_pairs(p, 10.0) == [(0, 1), (1, 2)]


def test_ground_truth_matches_known_poses(fake):
    root, out, info, res = fake
    V = info["velo_poses"]
    ds = get_dataset("kitti", out)
    assert isinstance(ds, KittiDataset)
    meta = np.loadtxt(out / "test_models" / "metadata.txt", skiprows=1, dtype=str)
    frames = meta[:, 2].astype(int)
    keep = select_keyframes(V[:, :3, 3], 10.0)
    np.testing.assert_array_equal(frames, keep)
    pairs = list(ds.test_pairs())
    assert len(pairs) == res["test_pairs"] > 0
    dist = np.linalg.norm(V[keep][:, None, :3, 3] - V[keep][None, :, :3, 3], axis=-1)
    expected = {(i, j) for i in range(len(keep)) for j in range(i + 1, len(keep)) if dist[i, j] < 10}
    assert {(a, b) for a, b, _ in pairs} == expected
    for i1, i2, T in pairs:
        T_true = np.linalg.inv(V[frames[i1]]) @ V[frames[i2]]
        np.testing.assert_allclose(T, T_true, atol=1e-6)
        # and geometrically: cloud 2 mapped by T lies on cloud 1 (same static world)
        x1 = ds.load_test_cloud(i1)[:, :3]
        x2 = ds.load_test_cloud(i2)[:, :3].astype(np.float64)
        d, _ = cKDTree(x1).query(x2 @ T[:3, :3].T + T[:3, 3])
        assert np.median(d) < 0.2
    c = ds.load_test_cloud(0)
    np.testing.assert_allclose(np.linalg.norm(c[:, 3:], axis=1), 1.0, atol=1e-4)


def test_train_layout(fake):
    root, out, info, res = fake
    ds = KittiDataset(out)
    assert ds.num_train == res["train_clouds"]
    pos = ds.train_poses[:, :3, 3]
    d = np.linalg.norm(pos[:, None] - pos[None], axis=-1)
    for i in range(ds.num_train):
        np.testing.assert_array_equal(ds.positives(i), np.flatnonzero((d[i] < 5) & (d[i] > 0)))
    b = pl.TripletPipeline(ds, pl.PipelineConfig(batch_size=2, num_points=256)).batch_at(0)
    assert b["has_pose"].all() and b["anchor"].shape == (2, 256, 3)


def test_random_rotate_and_downsample(fake, tmp_path):
    root, _, info, _ = fake
    prepare(root, tmp_path / "r", ["00"], random_rotate=True, progress=False)
    ds = KittiDataset(tmp_path / "r")
    for i1, i2, T in list(ds.test_pairs())[:3]:
        x1, x2 = ds.load_test_cloud(i1)[:, :3], ds.load_test_cloud(i2)[:, :3]
        d, _ = cKDTree(x1).query(x2 @ T[:3, :3].T + T[:3, 3])
        assert np.median(d) < 0.2
        assert np.median(cKDTree(x1).query(x2)[0]) > 0.5     # the yaw is really there
    prepare(root, tmp_path / "d", ["00"], num_points=500, progress=False)
    assert all(len(KittiDataset(tmp_path / "d").load_test_cloud(i)) == 500 for i in range(3))
    with pytest.raises(DatasetError, match="already prepared"):
        prepare(root, tmp_path / "d", ["00"], progress=False)


def test_bad_roots(fake, tmp_path):
    root, _, _, _ = fake
    bad = tmp_path / "k"
    write_fake_kitti(bad, num_frames=3, num_world=300)
    (bad / "poses" / "00.txt").unlink()
    with pytest.raises(DatasetError, match=r"poses/00\.txt: missing KITTI ground-truth poses"):
        prepare(bad, tmp_path / "o", ["00"], progress=False)
    with pytest.raises(DatasetError, match=r"poses: missing folder|no sequence"):
        (bad / "poses").rmdir()
        prepare(bad, tmp_path / "o", None, progress=False)
    write_fake_kitti(bad, num_frames=3, num_world=300)
    (bad / "sequences" / "00" / "calib.txt").write_text("P0: 1 2 3\n")
    with pytest.raises(DatasetError, match=r"calib\.txt: no 'Tr:' line"):
        prepare(bad, tmp_path / "o", ["00"], progress=False)
    (bad / "sequences" / "00" / "calib.txt").unlink()
    with pytest.raises(DatasetError, match=r"calib\.txt: missing KITTI calibration"):
        read_kitti_calib(bad / "sequences" / "00" / "calib.txt")
    with pytest.raises(DatasetError, match=r"sequences/07: missing folder"):
        prepare(root, tmp_path / "o", ["7"], progress=False)


def test_cli_error_is_one_line(tmp_path):
    r = subprocess.run([sys.executable, "-m", "experiments.prepare_kitti",
                        f"--kitti_root={tmp_path}", f"--out={tmp_path / 'o'}"],
                       capture_output=True, text=True, timeout=60)
    assert r.returncode == 2
    assert r.stderr.strip().startswith("error: ") and "sequences: missing folder" in r.stderr
