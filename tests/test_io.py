"""Point cloud I/O: every format round-trips; every bad input gives a message naming file + problem."""
import re
from pathlib import Path

import numpy as np
import pytest

from featnet_jax.errors import PointCloudError, UserError
from featnet_jax.io import PointCloudWarning, clean_points, read_point_cloud, write_bin

SHARED = Path(__file__).resolve().parents[1] / ".." / "shared" / "data" / "3dfeatnet_example"


@pytest.fixture
def cloud():
    rng = np.random.default_rng(0)
    return rng.normal(size=(50, 6)).astype(np.float32)


@pytest.mark.parametrize("cols", [3, 4, 6])
def test_bin_round_trip(tmp_path, cloud, cols):
    p = tmp_path / "a.bin"
    write_bin(p, cloud[:, :cols])
    pc = read_point_cloud(p, cols=cols)
    assert pc.points.dtype == np.float32 and pc.points.shape == (50, 3)
    np.testing.assert_array_equal(pc.points, cloud[:, :3])
    if cols == 3:
        assert pc.extra is None
    else:
        np.testing.assert_array_equal(pc.extra, cloud[:, 3:cols])
    assert pc.path == str(p)


def test_bin_default_is_six_columns(tmp_path, cloud):
    p = tmp_path / "a.bin"
    cloud.tofile(p)
    pc = read_point_cloud(p)
    np.testing.assert_array_equal(pc.points, cloud[:, :3])
    assert pc.extra.shape == (50, 3)


def test_bin_bad_byte_count_names_fitting_columns(tmp_path):
    p = tmp_path / "odd.bin"
    np.zeros(4 * 7, np.float32).tofile(p)  # 112 bytes: fits 4 columns (and neither 3 nor 6)
    with pytest.raises(PointCloudError, match=r"odd\.bin.*byte count 112.*not a multiple of "
                                              r"4 x 6.*\[4\].*--cols"):
        read_point_cloud(p)
    p2 = tmp_path / "trunc.bin"
    p2.write_bytes(b"\0" * 13)
    with pytest.raises(PointCloudError, match=r"trunc\.bin.*13.*no column count"):
        read_point_cloud(p2, cols=3)


def test_bin_unsupported_cols(tmp_path, cloud):
    p = tmp_path / "a.bin"
    write_bin(p, cloud)
    with pytest.raises(PointCloudError, match=r"a\.bin.*cols=5"):
        read_point_cloud(p, cols=5)


def test_missing_empty_unknown(tmp_path):
    with pytest.raises(PointCloudError, match=r"nope\.bin: no such file"):
        read_point_cloud(tmp_path / "nope.bin")
    (tmp_path / "empty.bin").write_bytes(b"")
    with pytest.raises(PointCloudError, match=r"empty\.bin.*empty"):
        read_point_cloud(tmp_path / "empty.bin")
    (tmp_path / "c.las").write_bytes(b"123")
    with pytest.raises(PointCloudError, match=r"c\.las.*unknown point cloud extension '\.las'"):
        read_point_cloud(tmp_path / "c.las")
    (tmp_path / "blank.csv").write_text("# only a comment\n\n")
    with pytest.raises(PointCloudError, match=r"blank\.csv.*zero points"):
        read_point_cloud(tmp_path / "blank.csv")
    # The errors are user errors (entry points print them as one line).
    assert issubclass(PointCloudError, UserError)


def test_npy(tmp_path, cloud):
    p = tmp_path / "a.npy"
    np.save(p, cloud.astype(np.float64))
    pc = read_point_cloud(p)
    np.testing.assert_allclose(pc.points, cloud[:, :3])
    assert pc.points.dtype == np.float32 and pc.extra.shape == (50, 3)
    np.save(tmp_path / "flat.npy", np.zeros(9))
    with pytest.raises(PointCloudError, match=r"flat\.npy.*shape \(9,\)"):
        read_point_cloud(tmp_path / "flat.npy")
    np.save(tmp_path / "two.npy", np.zeros((5, 2)))
    with pytest.raises(PointCloudError, match=r"two\.npy.*C >= 3.*\(5, 2\)"):
        read_point_cloud(tmp_path / "two.npy")
    np.save(tmp_path / "str.npy", np.array([["a", "b", "c"]]))
    with pytest.raises(PointCloudError, match=r"str\.npy.*dtype"):
        read_point_cloud(tmp_path / "str.npy")
    np.save(tmp_path / "zero.npy", np.zeros((0, 3)))
    with pytest.raises(PointCloudError, match=r"zero\.npy.*zero points"):
        read_point_cloud(tmp_path / "zero.npy")
    (tmp_path / "bad.npy").write_bytes(b"not numpy at all")
    with pytest.raises(PointCloudError, match=r"bad\.npy.*not a readable"):
        read_point_cloud(tmp_path / "bad.npy")


@pytest.mark.parametrize("ext", [".ply", ".pcd"])
def test_open3d_formats(tmp_path, cloud, ext):
    o3d = pytest.importorskip("open3d")
    pcd = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(cloud[:, :3].astype(np.float64)))
    pcd.normals = o3d.utility.Vector3dVector(cloud[:, 3:].astype(np.float64))
    p = str(tmp_path / f"a{ext}")
    assert o3d.io.write_point_cloud(p, pcd)
    pc = read_point_cloud(p)
    np.testing.assert_allclose(pc.points, cloud[:, :3], atol=1e-6)
    np.testing.assert_allclose(pc.extra, cloud[:, 3:], atol=1e-6)
    bad = tmp_path / f"bad{ext}"
    bad.write_text("garbage\n")
    with pytest.raises(PointCloudError, match=rf"bad\{ext}.*zero points"):
        read_point_cloud(bad)


def test_text_headerless_and_header(tmp_path, cloud):
    p = tmp_path / "a.xyz"
    np.savetxt(p, cloud[:, :4], fmt="%.7g")
    pc = read_point_cloud(p)
    np.testing.assert_allclose(pc.points, cloud[:, :3], rtol=1e-6)
    np.testing.assert_allclose(pc.extra, cloud[:, 3:4], rtol=1e-6)
    # Named columns, comma separated, x y z not first (like ETH's CSV files).
    p = tmp_path / "eth.csv"
    np.savetxt(p, cloud[:, [3, 0, 1, 2]], fmt="%.7g", delimiter=",",
               header="intensity, x, y, z", comments="")
    pc = read_point_cloud(p)
    np.testing.assert_allclose(pc.points, cloud[:, :3], rtol=1e-6)
    np.testing.assert_allclose(pc.extra[:, 0], cloud[:, 3], rtol=1e-6)
    p = tmp_path / "b.txt"
    np.savetxt(p, cloud[:, :3], fmt="%.7g", header="X Y Z", comments="")
    np.testing.assert_allclose(read_point_cloud(p).points, cloud[:, :3], rtol=1e-6)


def test_text_bad(tmp_path):
    p = tmp_path / "h.csv"
    p.write_text("a,b,c\n1,2,3\n")
    with pytest.raises(PointCloudError, match=r"h\.csv.*lacks column\(s\) \['x', 'y', 'z'\]"):
        read_point_cloud(p)
    p = tmp_path / "two.txt"
    p.write_text("1 2\n3 4\n")
    with pytest.raises(PointCloudError, match=r"two\.txt.*C >= 3"):
        read_point_cloud(p)
    p = tmp_path / "ragged.txt"
    p.write_text("1 2 3\n4 5\n")
    with pytest.raises(PointCloudError, match=r"ragged\.txt.*cannot parse"):
        read_point_cloud(p)


def test_clean_points_warns_with_count_and_file(cloud):
    pts, extra = cloud[:, :3].copy(), cloud[:, 3:].copy()
    pts[3, 0] = np.nan
    pts[7, 2] = np.inf
    pts[9, 1] = -np.inf
    extra[11, 0] = np.nan  # NaN in a normal only does not drop the point
    with pytest.warns(PointCloudWarning, match=r"scan\.bin: removed 3 of 50 points"):
        p2, e2 = clean_points(pts, extra, "scan.bin", min_points=10)
    keep = np.setdiff1d(np.arange(50), [3, 7, 9])
    np.testing.assert_array_equal(p2, pts[keep])
    np.testing.assert_array_equal(e2, extra[keep])
    with pytest.raises(PointCloudError, match=r"scan\.bin: only 47 valid.*needs at least 64"):
        with pytest.warns(PointCloudWarning):
            clean_points(pts, extra, "scan.bin", min_points=64)


def test_clean_points_no_warning_when_clean(cloud, recwarn):
    p2, e2 = clean_points(cloud[:, :3], None, "a.bin", min_points=50)
    assert e2 is None and p2.shape == (50, 3)
    assert not [w for w in recwarn if issubclass(w.category, PointCloudWarning)]


def test_nan_file_end_to_end(tmp_path, cloud):
    cloud = cloud.copy()
    cloud[:45, 0] = np.nan
    write_bin(tmp_path / "nan.bin", cloud)
    pc = read_point_cloud(tmp_path / "nan.bin")
    with pytest.raises(PointCloudError, match=re.escape(str(tmp_path / "nan.bin")) +
                       r".*only 5 valid.*at least 64"):
        with pytest.warns(PointCloudWarning, match="removed 45"):
            clean_points(pc.points, pc.extra, pc.path, min_points=64)


def test_real_oxford_example():
    p = SHARED / "oxford_270.bin"
    if not p.exists():
        pytest.skip(f"shared example data not found at {p}")
    pc = read_point_cloud(p)
    assert pc.points.shape == (16384, 3) and pc.extra.shape == (16384, 3)
    assert np.isfinite(pc.points).all()
    # Normals are unit vectors in the original's clouds.
    np.testing.assert_allclose(np.linalg.norm(pc.extra, axis=1), 1.0, atol=1e-3)
