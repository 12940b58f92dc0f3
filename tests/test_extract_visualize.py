"""experiments.extract (over 2 forced host devices) and experiments.visualize, via subprocess."""
from __future__ import annotations


import numpy as np
import pytest

from _cli import EXAMPLE, run_cli, xla_flags
from _street import street_pair

@pytest.fixture(scope="module")
def folder(tmp_path_factory):
    """Three 2,048-point clouds in three formats (.bin 6 columns, .npy, .ply)."""
    import open3d as o3d

    d = tmp_path_factory.mktemp("scans")
    c1, c2, _ = street_pair(5)
    c3, _, _ = street_pair(6)
    c1, c2, c3 = (c[np.linalg.norm(c, axis=1) < 12.0][:2048] for c in (c1, c2, c3))
    np.c_[c1, np.zeros_like(c1)].astype(np.float32).tofile(d / "a.bin")
    np.save(d / "b.npy", c2)
    pc = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(c3.astype(np.float64)))
    o3d.io.write_point_cloud(str(d / "c.ply"), pc)
    return d, {"a": c1, "b": c2, "c": c3}


def test_extract_folder_two_devices(checkpoint, folder, tmp_path):
    d, clouds = folder
    out = tmp_path / "feat"
    r = run_cli("extract", f"--data_dir={d}", f"--output_dir={out}", f"--checkpoint={checkpoint}",
                "--max_keypoints=64", "--progress=false", "--voxel_size=0",
                env={"XLA_FLAGS": xla_flags(2)})
    assert r.returncode == 0, r.stderr
    assert "2 device(s)" in r.stdout
    for name, pts in clouds.items():
        f = np.fromfile(out / f"{name}.bin", np.float32).reshape(-1, 35)
        assert 3 <= len(f) <= 64
        np.testing.assert_allclose(np.linalg.norm(f[:, 3:], axis=1), 1.0, atol=1e-4)
        # keypoints are points of the cloud (.ply stores float64; compare to float32 rounding)
        dist = np.abs(f[:, None, :3] - pts[None].astype(np.float32)).max(-1).min(1)
        assert dist.max() < 1e-5


def test_extract_bad_file_and_empty_folder(checkpoint, folder, tmp_path):
    d, _ = folder
    bad = tmp_path / "scans"
    bad.mkdir()
    for f in d.iterdir():
        (bad / f.name).write_bytes(f.read_bytes())
    (bad / "broken.bin").write_bytes(b"\0" * 10)
    r = run_cli("extract", f"--data_dir={bad}", f"--output_dir={tmp_path / 'o'}",
                f"--checkpoint={checkpoint}", "--max_keypoints=64", "--progress=false")
    assert r.returncode == 2 and "broken.bin" in r.stderr and "Traceback" not in r.stderr
    assert len(list((tmp_path / "o").glob("*.bin"))) == 3       # the good clouds were written
    (tmp_path / "empty").mkdir()
    r = run_cli("extract", f"--data_dir={tmp_path / 'empty'}", f"--output_dir={tmp_path / 'o2'}",
                f"--checkpoint={checkpoint}")
    assert r.returncode == 2 and "no point cloud files" in r.stderr


def test_visualize(checkpoint, folder, tmp_path):
    d, clouds = folder
    png, att = tmp_path / "att.png", tmp_path / "att.npy"
    r = run_cli("visualize", f"--cloud={d / 'a.bin'}", f"--out={png}", f"--save_attention={att}",
                f"--checkpoint={checkpoint}", "--max_keypoints=64", "--voxel_size=0")
    assert r.returncode == 0, r.stderr
    assert png.read_bytes()[:4] == b"\x89PNG"
    a = np.load(att)
    assert a.shape == (2048,) and np.all(a >= 0) and np.isfinite(a).all()
    r = run_cli("visualize", f"--cloud={tmp_path / 'missing.bin'}", f"--out={png}",
                f"--checkpoint={checkpoint}")
    assert r.returncode == 2 and "missing.bin" in r.stderr and "Traceback" not in r.stderr


def test_visualize_example(checkpoint, tmp_path):
    if not (EXAMPLE / "oxford_270.bin").is_file():
        pytest.skip(f"{EXAMPLE} not present (the real Oxford example pair)")
    png = tmp_path / "att.png"
    r = run_cli("visualize", f"--cloud={EXAMPLE / 'oxford_270.bin'}", f"--out={png}",
                f"--checkpoint={checkpoint}", "--max_keypoints=64", "--num_points=2048")
    assert r.returncode == 0, r.stderr
    assert "2048 points" in r.stdout and png.is_file()
