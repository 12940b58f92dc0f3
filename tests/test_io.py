"""Point cloud I/O: every format round-trips; every bad input gives a message naming file + problem."""
import re
import sys
from pathlib import Path

import numpy as np
import pytest

from featnet_jax.errors import PointCloudError, UserError
from featnet_jax.io import (WRITE_EXTENSIONS, PointCloudWarning, clean_points,
                            read_point_cloud, read_transform, write_bin,
                            write_point_cloud)

SHARED = Path(__file__).resolve().parents[1] / ".." / "shared" / "data" / "3dfeatnet_example"


def scan_like(rng, n: int) -> np.ndarray:
    """``(n, 3)`` float32 points spread like a street scan: 40 m wide, 5 m tall."""
    return rng.uniform([-20, -20, -2], [20, 20, 3], (n, 3)).astype(np.float32)


def unit_normals(rng, n: int) -> np.ndarray:
    v = rng.normal(size=(n, 3))
    return (v / np.linalg.norm(v, axis=1, keepdims=True)).astype(np.float32)


@pytest.fixture
def cloud():
    """50 rows ``x y z nx ny nz`` (float32, unit normals), as the original's 6-column clouds."""
    rng = np.random.default_rng(0)
    return np.c_[scan_like(rng, 50), unit_normals(rng, 50)]


@pytest.mark.parametrize("cols", [3, 4, 6])
def test_bin_round_trip(tmp_path, cloud, cols):
    p = tmp_path / "a.bin"
    write_bin(p, cloud[:, :cols])
    pc = read_point_cloud(p, cols=cols)
    assert pc.points.dtype == np.float64 and pc.points.shape == (50, 3)
    np.testing.assert_array_equal(pc.points, cloud[:, :3])
    if cols == 3:
        assert pc.extra is None
    else:
        np.testing.assert_array_equal(pc.extra, cloud[:, 3:cols])
    assert pc.path == str(p)


def test_bin_six_columns_with_unit_normals_inferred(tmp_path, cloud):
    p = tmp_path / "a.bin"   # 1,200 bytes: 3, 4 and 6 columns fit; the unit normals decide
    cloud.tofile(p)
    pc = read_point_cloud(p)
    np.testing.assert_array_equal(pc.points, cloud[:, :3])
    assert pc.extra.shape == (50, 3)


def test_bin_bad_byte_count_names_fitting_columns(tmp_path):
    p = tmp_path / "odd.bin"
    np.zeros(4 * 7, np.float32).tofile(p)  # 112 bytes: fits 4 columns (and neither 3 nor 6)
    with pytest.raises(PointCloudError, match=r"odd\.bin.*byte count 112.*not a multiple of "
                                              r"4 x 6.*\[4\].*--cols"):
        read_point_cloud(p, cols=6)
    assert read_point_cloud(p).points.shape == (7, 3)   # the only fitting count, inferred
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
    (tmp_path / "c.e57").write_bytes(b"123")
    with pytest.raises(PointCloudError, match=r"c\.e57.*unknown point cloud extension '\.e57'; "
                                              r"supported: \.bin, .*\.vtk, \.las, \.laz"):
        read_point_cloud(tmp_path / "c.e57")
    (tmp_path / "noext").write_bytes(b"123")
    with pytest.raises(PointCloudError, match=r"noext.*unknown point cloud extension '\(none\)'"):
        read_point_cloud(tmp_path / "noext")
    (tmp_path / "scans.bin").mkdir()
    for d in (tmp_path, tmp_path / "scans.bin"):   # with and without an extension
        with pytest.raises(PointCloudError, match=re.escape(f"{d}: is a directory")):
            read_point_cloud(d)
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
    assert pc.points.dtype == np.float64 and pc.extra.shape == (50, 3)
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


def test_real_oxford_example_with_wrong_cols_names_six():
    p = SHARED / "oxford_456.bin"
    if not p.exists():
        pytest.skip(f"shared example data not found at {p}")
    for cols in (3, 4):   # 393,216 bytes fit both; the rows are x y z nx ny nz
        with pytest.raises(PointCloudError, match=re.escape(str(p)) + rf".*cols={cols}.*393216 "
                           r"bytes look like 6 columns \(pass --cols 6"):
            read_point_cloud(p, cols=cols)


# ------------------------------------------------------------------ float64 coordinates

UTM = np.array([500_000.0, 5_000_000.0, 100.0])   # a UTM-like origin, metres


def utm_points(n: int = 40) -> np.ndarray:
    """(n, 3) float64 points near :data:`UTM` on a 1 mm grid (float32 would lose them)."""
    rng = np.random.default_rng(1)
    return UTM + np.round(rng.uniform(-50, 50, (n, 3)), 3)


def test_float64_formats_keep_coordinates(tmp_path):
    o3d = pytest.importorskip("open3d")
    pts = utm_points()
    assert np.abs(pts.astype(np.float32) - pts).max() > 0.01      # float32 would lose cm
    np.save(tmp_path / "a.npy", pts)
    np.savetxt(tmp_path / "a.csv", pts, fmt="%.3f", delimiter=",", header="x,y,z", comments="")
    assert o3d.io.write_point_cloud(str(tmp_path / "a.ply"),
                                    o3d.geometry.PointCloud(o3d.utility.Vector3dVector(pts)))
    rows = "\n".join(" ".join(f"{v:.3f}" for v in p) for p in pts)
    (tmp_path / "a.pcd").write_text(   # PCD with double fields (Open3D writes float32 ones)
        "VERSION 0.7\nFIELDS x y z\nSIZE 8 8 8\nTYPE F F F\nCOUNT 1 1 1\n"
        f"WIDTH {len(pts)}\nHEIGHT 1\nVIEWPOINT 0 0 0 1 0 0 0\nPOINTS {len(pts)}\nDATA ascii\n"
        f"{rows}\n")
    (tmp_path / "a.vtk").write_bytes(vtk_file(pts, binary=True, kind="double"))
    for name in ("a.npy", "a.csv", "a.ply", "a.pcd", "a.vtk"):
        pc = read_point_cloud(tmp_path / name)
        assert pc.points.dtype == np.float64, name
        np.testing.assert_allclose(pc.points, pts, rtol=0, atol=1e-6, err_msg=name)


def test_float32_bin_converts_exactly(tmp_path, cloud):
    write_bin(tmp_path / "a.bin", cloud)
    pc = read_point_cloud(tmp_path / "a.bin")
    assert pc.points.dtype == np.float64 and pc.extra.dtype == np.float32
    assert (pc.points == cloud[:, :3].astype(np.float64)).all()
    assert (pc.points.astype(np.float32) == cloud[:, :3]).all()


# ------------------------------------------------------------------ .bin column inference

def layout(cols: int, n: int, seed: int = 0) -> np.ndarray:
    """``n`` scan-like rows of a ``cols``-column layout: ``x y z``, ``+ reflectance`` in [0, 1]
    (KITTI), or ``+ unit normals``."""
    rng = np.random.default_rng(seed)
    xyz = scan_like(rng, n)
    if cols == 3:
        return xyz
    if cols == 4:
        return np.c_[xyz, rng.uniform(0, 1, (n, 1)).astype(np.float32)]
    return np.c_[xyz, unit_normals(rng, n)]


@pytest.mark.parametrize("cols", [3, 4, 6])
def test_bin_columns_inferred(tmp_path, cols):
    """Point counts 2,000 .. 1,997 make the byte count fit two or three counts (and only the
    true one for some layouts)."""
    fitted = set()
    for n in range(2000, 1996, -1):
        arr = layout(cols, n)
        p = tmp_path / f"{n}.bin"
        arr.tofile(p)
        fitted.add(sum(p.stat().st_size % (4 * c) == 0 for c in (3, 4, 6)))
        pc = read_point_cloud(p)
        assert pc.points.shape == (n, 3), (cols, n)
        np.testing.assert_array_equal(pc.points, arr[:, :3])
    assert 3 in fitted                  # 3, 4 and 6 columns all fit at least one of them


def test_bin_intensity_0_255_inferred(tmp_path):
    rng = np.random.default_rng(2)
    arr = np.c_[scan_like(rng, 1200), rng.integers(0, 256, (1200, 1))].astype(np.float32)
    arr.tofile(tmp_path / "a.bin")   # 19,200 bytes: 3, 4 and 6 columns fit
    assert read_point_cloud(tmp_path / "a.bin").extra.shape == (1200, 1)


@pytest.mark.parametrize("true_cols,wrong", [(6, 3), (6, 4), (4, 3), (4, 6), (3, 4), (3, 6)])
def test_bin_wrong_cols_fails_naming_likely(tmp_path, true_cols, wrong):
    p = tmp_path / "scan.bin"
    layout(true_cols, 1200).tofile(p)   # 1,200 rows: every count fits the byte count
    with pytest.raises(PointCloudError, match=rf"scan\.bin: read with cols={wrong}, .*"
                       rf"look like {true_cols} columns \(pass --cols {true_cols}"):
        read_point_cloud(p, cols=wrong)
    assert read_point_cloud(p, cols=true_cols).points.shape == (1200, 3)


def test_bin_undecidable_data_keep_given_cols(tmp_path, recwarn):
    """x y z r g b (not a layout of the original): no reading is plausible, but 3 and 4
    columns are misreads (their rows cycle): read as 6 with a note, or as given silently."""
    rng = np.random.default_rng(3)
    arr = np.c_[scan_like(rng, 1000), rng.integers(0, 256, (1000, 3))].astype(np.float32)
    p = tmp_path / "rgb.bin"
    arr.tofile(p)
    np.testing.assert_array_equal(read_point_cloud(p, cols=6).points, arr[:, :3])
    assert not recwarn.list
    with pytest.warns(PointCloudWarning, match=r"rgb\.bin: read as 6 float32 columns \(x y z \+ 3 "
                      r"more\); 3 columns would make rows that cycle with period 2; 4 columns "
                      r"would make rows that cycle with period 3 \(pass --cols"):
        np.testing.assert_array_equal(read_point_cloud(p).points, arr[:, :3])


def original_kitti(n: int, seed: int = 0) -> np.ndarray:
    """``n`` rows ``x y z nx ny nz`` (float32) as the original's prepared KITTI clouds: a
    VoxelGrid-averaged Velodyne scan (ground, two facades, clutter) whose normals are zero in
    20 % of the rows (no estimate) and averaged, not unit, in another 20 %."""
    rng = np.random.default_rng(seed)
    kind = rng.choice(3, n, p=[0.6, 0.3, 0.1])           # ground, facade, clutter
    r, a = 3 + 40 * rng.random(n) ** 1.5, rng.uniform(-np.pi, np.pi, n)
    xyz = np.c_[r * np.cos(a), r * np.sin(a), -1.73 + 0.05 * rng.normal(size=n)]
    normals = np.tile([0.0, 0.0, 1.0], (n, 1))
    w, c = kind == 1, kind == 2
    side = np.sign(rng.normal(size=w.sum()))
    xyz[w] = np.c_[side * (8 + 0.05 * rng.normal(size=w.sum())),
                   rng.uniform(-40, 40, w.sum()), rng.uniform(-1.7, 6, w.sum())]
    normals[w] = np.c_[-side, np.zeros((w.sum(), 2))]
    xyz[c] = rng.uniform([-30, -30, -1.7], [30, 30, 3], (c.sum(), 3))
    normals[c] = rng.normal(size=(c.sum(), 3))
    normals += 0.05 * rng.normal(size=(n, 3))
    normals /= np.linalg.norm(normals, axis=1, keepdims=True)
    u = rng.random(n)
    normals[u < 0.2] = 0.0
    averaged = (u >= 0.2) & (u < 0.4)
    normals[averaged] *= rng.uniform(0.2, 0.95, (averaged.sum(), 1))
    return np.c_[xyz, normals].astype(np.float32)


def test_original_kitti_six_columns_read_without_flags(tmp_path, recwarn):
    """The original's kitti_00_004534.bin case (issue 27): 30,609 rows, 734,616 bytes, which 3
    and 6 columns fit; 6 lacks the unit-normal signature (80 % unit or zero), 3 is a misread
    (rows alternate x y z and normals): read as 6 with a one-line note."""
    arr = original_kitti(30609)
    p = tmp_path / "kitti_00_004534.bin"
    arr.tofile(p)
    assert p.stat().st_size == 734616
    norm = np.linalg.norm(arr[:, 3:], axis=1)
    assert 0.75 < ((np.abs(norm - 1) < 1e-2) | (norm == 0)).mean() < 0.85
    with pytest.warns(PointCloudWarning) as notes:
        pc = read_point_cloud(p)
    np.testing.assert_array_equal(pc.points, arr[:, :3])
    np.testing.assert_array_equal(pc.extra, arr[:, 3:])
    [note] = [str(w.message) for w in notes]
    assert note == (f"{p}: read as 6 float32 columns (x y z + 3 more); 3 columns would make rows "
                    "that cycle with period 2 (pass --cols to choose another count)")
    recwarn.clear()
    assert read_point_cloud(p, cols=6).points.shape == (30609, 3)   # given: no note
    assert not recwarn.list
    with pytest.raises(PointCloudError, match=r"kitti_00_004534\.bin: read with cols=3, .*cycle "
                       r"with period 2.*look like 6 columns \(pass --cols 6"):
        read_point_cloud(p, cols=3)


def test_bin_truly_ambiguous_still_errors(tmp_path):
    """x y z + 9 columns (12 per row): every fitting count is a misread, none is left to take;
    x y z in the unit cube: 3 and 4 columns are both plausible (test below)."""
    rng = np.random.default_rng(5)
    arr = np.c_[scan_like(rng, 1200), rng.uniform(0, 100, (1200, 9))].astype(np.float32)
    arr.tofile(tmp_path / "twelve.bin")
    with pytest.raises(PointCloudError, match=r"twelve\.bin: the byte count 57600 fits \[3, 4, 6\] "
                       r"float32 columns and the data do not settle which \(3: its rows cycle"):
        read_point_cloud(tmp_path / "twelve.bin")


def test_bin_ambiguous_names_candidates(tmp_path):
    """x y z uniform in the unit cube: read with 4 columns the 4th is a bounded 'reflectance'
    and both readings are row-coherent, so the data cannot tell 3 from 4."""
    p = tmp_path / "cube.bin"
    np.random.default_rng(4).uniform(0, 1, (1200, 3)).astype(np.float32).tofile(p)
    with pytest.raises(PointCloudError, match=r"cube\.bin: the byte count 14400 fits \[3, 4, 6\] "
                       r".*3: plausible.*4: plausible.*likely 4: pass --cols 4"):
        read_point_cloud(p)
    assert read_point_cloud(p, cols=3).points.shape == (1200, 3)


def test_duplicate_points_named(tmp_path):
    """20,000 copies of one point (issue 27): the file is named and the duplicates said, before
    the network (or VoxelGrid) sees the cloud."""
    write_bin(tmp_path / "scan.bin", np.tile([[1.5, -2.0, 0.25]], (20000, 1)))
    pc = read_point_cloud(tmp_path / "scan.bin")
    with pytest.raises(PointCloudError, match=r"scan\.bin: its 20,000 points are copies of 1 "
                       r"distinct point; the model needs at least 64 distinct points"):
        clean_points(pc.points, pc.extra, pc.path, min_points=64)
    few = np.random.default_rng(6).uniform(-5, 5, (63, 3))[np.arange(20000) % 63]
    with pytest.raises(PointCloudError, match=r"a\.npy: its 20,000 points are copies of 63 "
                       r"distinct points"):
        clean_points(few, None, "a.npy", min_points=64)
    many = np.random.default_rng(6).uniform(-5, 5, (64, 3))[np.arange(20000) % 64]
    assert clean_points(many, None, "a.npy", min_points=64)[0].shape == (20000, 3)
    assert clean_points(pc.points, None, "scan.bin")[0].shape == (20000, 3)   # min_points=1


def test_float32_coordinates_too_coarse_warn(tmp_path, recwarn):
    """A float32 file at UTM coordinates (5e6 m) holds its points on 0.5 m steps: one warning
    naming the file, the step and what it costs; float64 files and local clouds: none."""
    pts = utm_points(100)
    write_bin(tmp_path / "utm.bin", pts)
    with pytest.warns(PointCloudWarning) as caught:
        read_point_cloud(tmp_path / "utm.bin")
    [msg] = [str(w.message) for w in caught]
    assert msg.startswith(f"{tmp_path / 'utm.bin'}: its coordinates are float32 values as large "
                          "as 5e+06 m, where float32 steps are 0.5 m: its points were rounded "
                          "to 0.5 m when stored, and registration errors of up to about 0.5 m "
                          "follow")
    np.save(tmp_path / "utm32.npy", pts.astype(np.float32))
    with pytest.warns(PointCloudWarning, match=r"utm32\.npy: .*float32 steps are 0\.5 m"):
        read_point_cloud(tmp_path / "utm32.npy")
    recwarn.clear()
    np.save(tmp_path / "utm64.npy", pts)                      # float64: millimetres kept
    read_point_cloud(tmp_path / "utm64.npy")
    write_bin(tmp_path / "local.bin", pts - UTM)             # a local frame: float32 is fine
    read_point_cloud(tmp_path / "local.bin")
    assert not [w for w in recwarn if issubclass(w.category, PointCloudWarning)]


def test_bin_all_nan_reads_for_clean_points(tmp_path):
    p = tmp_path / "nan.bin"
    np.full((500, 6), np.nan, np.float32).tofile(p)
    pc = read_point_cloud(p)
    with pytest.raises(PointCloudError, match=r"nan\.bin: only 0 valid"):
        with pytest.warns(PointCloudWarning):
            clean_points(pc.points, pc.extra, pc.path, min_points=64)


# ------------------------------------------------------------------ legacy VTK

def vtk_file(pts: np.ndarray, binary: bool = False, kind: str = "float", field: bool = False,
             dataset: str = "POLYDATA") -> bytes:
    """A legacy VTK file of ``pts`` with VERTICES cells and point normals after the points."""
    n = len(pts)
    out = [b"# vtk DataFile Version 3.0\n", b"points\n", b"BINARY\n" if binary else b"ASCII\n",
           f"DATASET {dataset}\n".encode()]
    dtype = {"float": ">f4", "double": ">f8"}[kind]
    if dataset == "STRUCTURED_GRID":
        out.append(f"DIMENSIONS {n} 1 1\n".encode())
    if field:
        out.append(b"FIELD FieldData 2\nTIME 1 1 double\n")
        out.append(np.array([1.5], ">f8").tobytes() + b"\n" if binary else b"1.5\n")
        out.append(b"CYCLE 1 2 int\n")
        out.append(np.array([3, 4], ">i4").tobytes() + b"\n" if binary else b"3\n4\n")
    out.append(f"POINTS {n} {kind}\n".encode())
    if binary:
        out.append(pts.astype(dtype).tobytes() + b"\n")
    else:
        out.append("\n".join(" ".join(repr(float(v)) for v in row) for row in
                             pts.astype(dtype).reshape(-1, 9 if n % 3 == 0 else 3)).encode()
                   + b"\n")
    out.append(f"VERTICES {n} {2 * n}\n".encode())
    cells = np.c_[np.ones(n, int), np.arange(n)]
    out.append(cells.astype(">i4").tobytes() + b"\n" if binary else
               "\n".join(f"1 {i}" for i in range(n)).encode() + b"\n")
    out.append(f"POINT_DATA {n}\nNORMALS normals float\n".encode())
    out.append(np.zeros((n, 3), ">f4").tobytes() if binary else b"0 0 1\n" * n)
    return b"".join(out)


@pytest.mark.parametrize("binary", [False, True])
@pytest.mark.parametrize("kind,field,dataset", [("float", False, "POLYDATA"),
                                                ("double", True, "POLYDATA"),
                                                ("float", True, "UNSTRUCTURED_GRID"),
                                                ("double", False, "STRUCTURED_GRID")])
def test_vtk_points(tmp_path, cloud, binary, kind, field, dataset):
    pts = cloud[:, :3].astype(np.float64)
    p = tmp_path / "a.vtk"
    p.write_bytes(vtk_file(pts, binary, kind, field, dataset))
    pc = read_point_cloud(p)
    assert pc.points.dtype == np.float64 and pc.extra is None
    np.testing.assert_array_equal(pc.points, pts.astype({"float": np.float32,
                                                         "double": np.float64}[kind]))


def test_vtk_bad(tmp_path, cloud):
    pts = cloud[:, :3]
    cases = {
        "text.vtk": (b"hello\n", "not a legacy VTK file"),
        "grid.vtk": (b"# vtk DataFile Version 3.0\nt\nASCII\nDATASET STRUCTURED_POINTS\n"
                     b"DIMENSIONS 2 2 2\n", "DATASET STRUCTURED_POINTS stores no point list"),
        "mode.vtk": (b"# vtk DataFile Version 3.0\nt\nXML\nDATASET POLYDATA\n",
                     "expected ASCII or BINARY"),
        "int.vtk": (b"# vtk DataFile Version 3.0\nt\nASCII\nDATASET POLYDATA\nPOINTS 1 int\n"
                    b"1 2 3\n", "POINTS of type 'int': only float and double"),
        "short.vtk": (vtk_file(pts, binary=True)[:300], "POINTS: 600 bytes expected"),
        "few.vtk": (b"# vtk DataFile Version 3.0\nt\nASCII\nDATASET POLYDATA\nPOINTS 2 float\n"
                    b"1 2 3 4\n", "POINTS: 6 values expected, the file holds 4"),
        "word.vtk": (b"# vtk DataFile Version 3.0\nt\nASCII\nDATASET POLYDATA\nPOINTS 1 float\n"
                     b"1 2 x\n", "POINTS: not numbers"),
        "nopts.vtk": (b"# vtk DataFile Version 3.0\nt\nASCII\nDATASET POLYDATA\n",
                      "the file ends before the POINTS section"),
        "zero.vtk": (b"# vtk DataFile Version 3.0\nt\nASCII\nDATASET POLYDATA\nPOINTS 0 float\n",
                     "zero points"),
    }
    for name, (data, problem) in cases.items():
        (tmp_path / name).write_bytes(data)
        with pytest.raises(PointCloudError, match=re.escape(name) + ".*" + re.escape(problem)):
            read_point_cloud(tmp_path / name)


# ------------------------------------------------------------------ LAS / LAZ (optional extra)

def write_las(path: Path, pts: np.ndarray, intensity: np.ndarray) -> None:
    laspy = pytest.importorskip("laspy")
    header = laspy.LasHeader(point_format=3, version="1.2")
    header.offsets, header.scales = UTM, np.full(3, 0.001)   # millimetre integers
    las = laspy.LasData(header)
    las.x, las.y, las.z = pts.T
    las.intensity = intensity
    las.write(str(path))


@pytest.mark.parametrize("ext", [".las", ".laz"])
def test_las_scaled_float64(tmp_path, ext):
    laspy = pytest.importorskip("laspy")
    if ext == ".laz" and not laspy.LazBackend.detect_available():
        pytest.skip("no LAZ backend (lazrs / laszip) installed")
    pts = utm_points()
    intensity = np.arange(len(pts), dtype=np.uint16) * 1000
    write_las(tmp_path / f"a{ext}", pts, intensity)
    pc = read_point_cloud(tmp_path / f"a{ext}")
    assert pc.points.dtype == np.float64
    np.testing.assert_allclose(pc.points, pts, rtol=0, atol=1e-6)
    np.testing.assert_array_equal(pc.extra[:, 0], intensity)


def test_las_errors(tmp_path, monkeypatch):
    laspy = pytest.importorskip("laspy")
    (tmp_path / "bad.las").write_bytes(b"not a las file at all")
    with pytest.raises(PointCloudError, match=r"bad\.las: not a readable LAS/LAZ file"):
        read_point_cloud(tmp_path / "bad.las")
    write_las(tmp_path / "a.las", utm_points(), np.zeros(40, np.uint16))
    (tmp_path / "cut.las").write_bytes((tmp_path / "a.las").read_bytes()[:-10])
    with pytest.raises(PointCloudError, match=r"cut\.las: not a readable LAS/LAZ file"):
        read_point_cloud(tmp_path / "cut.las")
    (tmp_path / "a.laz").write_bytes((tmp_path / "a.las").read_bytes())
    monkeypatch.setattr(laspy.LazBackend, "detect_available", staticmethod(lambda: ()))
    with pytest.raises(PointCloudError,
                       match=r"a\.laz: reading LAZ needs .*lazrs.*featnet-jax\[las\]"):
        read_point_cloud(tmp_path / "a.laz")
    monkeypatch.setitem(sys.modules, "laspy", None)        # as if the extra were not installed
    with pytest.raises(PointCloudError, match=r"a\.las: reading LAS/LAZ needs the optional "
                                              r"package laspy.*featnet-jax\[las\]"):
        read_point_cloud(tmp_path / "a.las")


def _rigid() -> np.ndarray:
    T = np.eye(4)
    c, s = np.cos(0.3), np.sin(0.3)
    T[:2, :2] = [[c, -s], [s, c]]
    T[:3, 3] = [1e5 + 0.125, -2.5, 3.0]
    return T


def test_read_transform_formats(tmp_path):
    """4 rows, 3 rows, one line of 16 or 12 numbers (a KITTI pose line), commas, comments,
    JSON with a "transform" key or a bare list: all the same float64 transform, exactly."""
    import json

    T = _rigid()
    num = lambda row: " ".join(repr(float(v)) for v in row)
    files = {"four.txt": "\n".join(num(r) for r in T),
             "three.txt": "# pose\n" + "\n".join(num(r) for r in T[:3]),
             "line16.txt": num(T.ravel()), "line12.txt": num(T[:3].ravel()) + "\n",
             "commas.csv": "\n".join(",".join(repr(float(v)) for v in r) for r in T),
             "gt.json": json.dumps({"transform": T.tolist(), "maps": "src into tgt"}),
             "bare.json": json.dumps(T[:3].tolist())}
    for name, text in files.items():
        (tmp_path / name).write_text(text)
        M = read_transform(tmp_path / name)
        assert M.dtype == np.float64 and M.shape == (4, 4), name
        np.testing.assert_array_equal(M, T, err_msg=name)
    np.savetxt(tmp_path / "saved.txt", T, fmt="%.17g")         # what register writes
    np.testing.assert_array_equal(read_transform(tmp_path / "saved.txt"), T)


@pytest.mark.parametrize("text, problem", [
    ("1 2 3\n4 5 6", "2 row(s) of 3 numbers (expected a 4x4 matrix"),
    ("", "no numbers in it"),
    ("1 0 0 0\n0 1 0", "rows of [3, 4] numbers"),
    ("a b c d", "cannot parse the numbers"),
    ("2 0 0 0\n0 1 0 0\n0 0 1 0", "the upper-left 3x3 block is not a rotation"),
    ("1 0 0 0\n0 1 0 0\n0 0 1 0\n0 0 1 1", "the last row is 0 0 1 1, not 0 0 0 1"),
    ("1 0 0 nan\n0 1 0 0\n0 0 1 0", "NaN or Inf"),
    ('{"pose": 1}', 'the JSON object has no "transform" key (keys: pose)'),
    ('{"transform": [[1, 2], [3]]}', "the transform is not a matrix of numbers"),
    ("{oops", "not valid JSON"),
])
def test_read_transform_errors(tmp_path, text, problem):
    path = tmp_path / "T.txt"
    path.write_text(text)
    with pytest.raises(UserError) as e:
        read_transform(path)
    msg = str(e.value)
    assert msg.startswith(f"{path}: ") and problem in msg and "\n" not in msg, msg
    with pytest.raises(UserError, match="nope.txt: no such transform file"):
        read_transform(tmp_path / "nope.txt")


@pytest.mark.parametrize("ext", WRITE_EXTENSIONS)
def test_write_point_cloud_round_trips(tmp_path, ext):
    """Every extension written reads back (float64 formats exactly, float32 ones to float32)."""
    pts = np.random.default_rng(0).uniform(-20, 20, (50, 3)) + [1000.0, 0.0, 0.0]
    path = tmp_path / f"out{ext}"
    write_point_cloud(path, pts)
    back = read_point_cloud(path, cols=3).points
    if ext in (".pcd", ".bin"):
        np.testing.assert_array_equal(back, pts.astype(np.float32))
    else:
        np.testing.assert_array_equal(back, pts)


def test_write_point_cloud_errors(tmp_path, recwarn):
    with pytest.raises(PointCloudError, match=r"out\.las: cannot write a point cloud with "
                                              r"extension '\.las'; supported: \.ply"):
        write_point_cloud(tmp_path / "out.las", np.zeros((3, 3)))
    with pytest.raises(PointCloudError, match=r"expected \(N, 3\) points"):
        write_point_cloud(tmp_path / "out.npy", np.zeros((3, 4)))
    write_point_cloud(tmp_path / "utm.pcd", np.full((3, 3), 5e6))
    assert any("float32" in str(w.message) and "utm.pcd" in str(w.message) for w in recwarn)
