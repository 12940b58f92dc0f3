"""Trajectory files: KITTI / TUM / CSV round trips, detection, positions only, and messages."""
import numpy as np
import pytest

from featnet_jax.errors import UserError
from featnet_jax.geometry import make_transform, quat_to_matrix, rotation_z
from featnet_jax.trajectories import (Trajectory, TrajectoryError, read_kitti_calib,
                                      read_trajectory, relative, track_poses, travel_yaw,
                                      write_trajectory)

#: KITTI odometry's velodyne -> camera (sequence 00's calib.txt "Tr:"), rounded as there.
KITTI_TR = np.array([
    [4.276802385584e-04, -9.999672484946e-01, -8.084491683471e-03, -1.198459927713e-02],
    [-7.210626507497e-03, 8.081198471645e-03, -9.999413164504e-01, -5.403984729748e-02],
    [9.999738645903e-01, 4.859485810390e-04, -7.206933692422e-03, -2.921968648686e-01],
    [0.0, 0.0, 0.0, 1.0]])


def random_poses(n: int, seed: int = 0) -> np.ndarray:
    """(n, 4, 4) rigid poses: random rotations (unit quaternions), positions within 100 m."""
    rng = np.random.default_rng(seed)
    q = rng.normal(size=(n, 4))
    return np.stack([make_transform(quat_to_matrix(qk), rng.uniform(-100, 100, 3)) for qk in q])


def traj(fmt: str, n: int = 7) -> Trajectory:
    return Trajectory(random_poses(n), 1.6e9 + 0.1 * np.arange(n), True, fmt)


@pytest.mark.parametrize("fmt", ["kitti", "tum", "csv"])
def test_round_trip(tmp_path, fmt):
    t = traj(fmt)
    path = tmp_path / f"poses.{fmt if fmt != 'kitti' else 'txt'}"
    write_trajectory(path, t)
    back = read_trajectory(path)                       # format detected from the content
    assert back.format == fmt and back.orientation
    assert back.poses.shape == (7, 4, 4) and back.poses.dtype == np.float64
    np.testing.assert_allclose(back.poses, t.poses, atol=1e-12)
    if fmt == "kitti":                                 # no stamps: frame index
        np.testing.assert_array_equal(back.stamps, np.arange(7.0))
    else:
        np.testing.assert_array_equal(back.stamps, t.stamps)


def test_write_other_format(tmp_path):
    t = traj("tum")
    write_trajectory(tmp_path / "a.txt", t, fmt="kitti")
    assert read_trajectory(tmp_path / "a.txt").format == "kitti"
    write_trajectory(tmp_path / "b", t, fmt="csv")     # no extension: the comma tells
    back = read_trajectory(tmp_path / "b")
    assert back.format == "csv"
    np.testing.assert_allclose(back.poses, t.poses, atol=1e-12)


def test_kitti_calib(tmp_path):
    """Camera poses P_cam -> Lidar poses inv(Tr) P_cam Tr; writing with calib inverts it."""
    calib_file = tmp_path / "calib.txt"
    rows = ["P0: " + " ".join(["7.1e+02"] + ["0"] * 11),
            "Tr: " + " ".join(f"{v:.12e}" for v in KITTI_TR[:3].ravel())]
    calib_file.write_text("\n".join(rows) + "\n")
    tr = read_kitti_calib(calib_file)
    np.testing.assert_allclose(tr, KITTI_TR, atol=1e-9)
    cam = random_poses(5, seed=1)
    plain = tmp_path / "00.txt"
    write_trajectory(plain, Trajectory(cam, np.arange(5.0), True, "kitti"))
    lidar = read_trajectory(plain, calib=tr)
    np.testing.assert_allclose(lidar.poses, np.linalg.inv(tr) @ cam @ tr, atol=1e-9)
    # the relative motion of a Lidar point, mapped to the camera and back, is the camera's
    p = np.array([3.0, -2.0, 1.0, 1.0])
    np.testing.assert_allclose(tr @ relative(lidar.poses, 0, 3) @ p,
                               relative(cam, 0, 3) @ tr @ p, atol=1e-9)
    out = tmp_path / "written.txt"
    write_trajectory(out, lidar, calib=tr)
    np.testing.assert_allclose(read_trajectory(out).poses, cam, atol=1e-9)
    np.testing.assert_allclose(read_trajectory(out, calib=tr).poses, lidar.poses, atol=1e-9)


@pytest.mark.parametrize("text", [
    "Tr_velo_to_cam: {12}\n",
    "# plain 3x4\n{12}\n",
    "{12} 0 0 0 1\n",
    "calib_time: 15-Mar-2012 11:37:16\nR: {R}\nT: {T}\n",
])
def test_calib_variants(tmp_path, text):
    nums = " ".join(repr(float(v)) for v in KITTI_TR[:3].ravel())
    text = text.replace("{12}", nums).replace(
        "{R}", " ".join(repr(float(v)) for v in KITTI_TR[:3, :3].ravel())).replace(
        "{T}", " ".join(repr(float(v)) for v in KITTI_TR[:3, 3]))
    (tmp_path / "c.txt").write_text(text)
    np.testing.assert_allclose(read_kitti_calib(tmp_path / "c.txt"), KITTI_TR, atol=1e-9)


def test_calib_errors(tmp_path):
    p = tmp_path / "calib.txt"
    p.write_text("P0: " + " ".join(["1"] * 12) + "\n")
    with pytest.raises(TrajectoryError, match=r"calib.txt: no velodyne -> camera entry"):
        read_kitti_calib(p)
    p.write_text("Tr: 1 0 0 0 0 1 0 0 0 0 1\n")
    with pytest.raises(TrajectoryError, match=r"calib.txt, line 1: 'Tr:' has 11 values"):
        read_kitti_calib(p)
    p.write_text("2 0 0 0 0 2 0 0 0 0 2 0\n")
    with pytest.raises(TrajectoryError, match="not orthonormal"):
        read_kitti_calib(p)
    with pytest.raises(TrajectoryError, match="KITTI pose files only"):
        write_trajectory(tmp_path / "t.txt", traj("tum"), calib=KITTI_TR)


def test_tum_and_csv_quaternion_order(tmp_path):
    """TUM is qx qy qz qw, the CSV qw qx qy qz: the same 90 deg yaw written both ways."""
    s = np.sqrt(0.5)
    (tmp_path / "a.tum").write_text(f"# timestamp tx ty tz qx qy qz qw\n1.5 1 2 3 0 0 {s} {s}\n")
    (tmp_path / "a.csv").write_text(f"timestamp,x,y,z,qw,qx,qy,qz\n1.5,1,2,3,{s},0,0,{s}\n")
    want = make_transform(rotation_z(np.pi / 2), [1, 2, 3])
    for name, fmt in (("a.tum", "tum"), ("a.csv", "csv")):
        t = read_trajectory(tmp_path / name)
        assert t.format == fmt
        np.testing.assert_allclose(t.poses[0], want, atol=1e-12)
        np.testing.assert_array_equal(t.stamps, [1.5])


def test_quaternions_normalised_and_header_order(tmp_path):
    (tmp_path / "a.tum").write_text("0 0 0 0 0 0 0 1.001\n1 1 0 0 0 0 0.7072 0.7072\n")
    t = read_trajectory(tmp_path / "a.tum")
    R = t.poses[:, :3, :3]
    np.testing.assert_allclose(R @ np.swapaxes(R, 1, 2), np.broadcast_to(np.eye(3), R.shape),
                               atol=1e-12)
    # a header naming qx qy qz qw in TUM's order is read by its names
    (tmp_path / "h.csv").write_text("time,tx,ty,tz,qx,qy,qz,qw\n0,1,2,3,0,0,1,0\n")
    np.testing.assert_allclose(read_trajectory(tmp_path / "h.csv").poses[0, :3, :3],
                               np.diag([-1.0, -1.0, 1.0]), atol=1e-12)


def test_positions_only_csv(tmp_path):
    """An L-shaped path: east, a stop, then north; yaw follows the travel, the stop keeps it."""
    xy = [(0, 0), (1, 0), (2, 0), (2, 0), (2, 0), (2, 1), (2, 2), (2, 3)]
    lines = ["timestamp,x,y,z"] + [f"{k * 0.1},{x},{y},5" for k, (x, y) in enumerate(xy)]
    (tmp_path / "gps.csv").write_text("\n".join(lines) + "\n")
    t = read_trajectory(tmp_path / "gps.csv")
    assert t.format == "csv" and not t.orientation
    np.testing.assert_allclose(t.poses[:, :2, 3], xy)
    yaw = np.arctan2(t.poses[:, 1, 0], t.poses[:, 0, 0])
    np.testing.assert_allclose(yaw, [0, 0, 0, 0, np.pi / 2, np.pi / 2, np.pi / 2, np.pi / 2],
                               atol=1e-12)
    # scan 3 (arrived, then still) keeps the east heading; level everywhere
    np.testing.assert_allclose(t.poses[:, 2, :3], np.broadcast_to([0, 0, 1], (8, 3)))
    # written back positions only (no quaternion columns), read back the same
    write_trajectory(tmp_path / "back.csv", t)
    assert (tmp_path / "back.csv").read_text().splitlines()[0] == "timestamp,x,y,z"
    np.testing.assert_allclose(read_trajectory(tmp_path / "back.csv").poses, t.poses)
    # headerless too; a diagonal move gives 45 deg; never moving gives yaw 0
    (tmp_path / "d.csv").write_text("0,0,0,0\n1,1,1,0\n2,2,2,0\n")
    d = read_trajectory(tmp_path / "d.csv")
    np.testing.assert_allclose(np.arctan2(d.poses[:, 1, 0], d.poses[:, 0, 0]), np.pi / 4)
    np.testing.assert_array_equal(travel_yaw(np.zeros((3, 3))), np.zeros(3))


def test_travel_yaw_over_a_baseline_and_track_poses():
    # a straight track along x, fixes 2 m apart, off it laterally by 0.3, 0, -0.3, 0 m in
    # turn: the neighbours' yaw swings by atan(0.6 / 4) = 8.5 deg; over 10 m of travel (the
    # fixes 6 m before and after) by atan(0.6 / 12) = 2.9 deg (inside; the ends one-sided)
    x = np.arange(0.0, 60.0, 2.0)
    off = np.array([0.3, 0.0, -0.3, 0.0])[np.arange(len(x)) % 4]
    p = np.c_[x, off, np.zeros_like(x)]
    inner = slice(3, -3)
    assert np.degrees(np.abs(travel_yaw(p)[inner])).max() == pytest.approx(8.53, abs=0.01)
    assert np.degrees(np.abs(travel_yaw(p, 10.0)[inner])).max() == pytest.approx(2.86, abs=0.01)
    np.testing.assert_allclose(travel_yaw(p, 0.0), travel_yaw(p))
    # a turn through 90 deg: far from it, the yaw of each leg
    leg = np.arange(0.0, 40.0, 1.0)
    turn = np.r_[np.c_[leg, 0 * leg, 0 * leg], np.c_[0 * leg + 40.0, leg, 0 * leg]]
    yaw = np.degrees(travel_yaw(turn, 10.0))
    np.testing.assert_allclose(yaw[:30], 0.0, atol=1e-9)
    np.testing.assert_allclose(yaw[-30:], 90.0, atol=1e-9)
    # track poses: level, through the positions, each stretch between jumps on its own
    jump = np.r_[p, p + [500.0, 0.0, 0.0]][:, [1, 0, 2]]      # two tracks along y, 500 m apart
    T = track_poses(jump, 10.0)
    assert T.shape == (len(jump), 4, 4)
    np.testing.assert_allclose(T[:, :3, 3], jump)
    np.testing.assert_allclose(T[:, 2, :3], [[0.0, 0.0, 1.0]] * len(jump), atol=1e-12)
    yaw = np.degrees(np.arctan2(T[:, 1, 0], T[:, 0, 0]))
    assert np.abs(yaw - 90.0).max() <= 5.0          # no stretch takes the jump's direction
    assert track_poses(np.zeros((0, 3)), 10.0).shape == (0, 4, 4)


def test_relative():
    poses = random_poses(3)
    T = relative(poses, 0, 2)
    p = np.array([1.0, 2.0, 3.0, 1.0])
    np.testing.assert_allclose(poses[0] @ T @ p, poses[2] @ p)   # j's point in i's frame


def kitti_line(values=None) -> str:
    v = np.eye(4)[:3].ravel() if values is None else values
    return " ".join(str(x) for x in v)


@pytest.mark.parametrize("content,fmt,pattern", [
    (kitti_line() + "\n" + kitti_line(np.eye(4)[:3].ravel()[:11]) + "\n", None,
     r"bad.txt, line 2: 11 values, but the first data line has 12"),
    ("1 2 3 4 5\n", None, r"bad.txt, line 1: cannot tell the trajectory format from 5 values"),
    ("0 1 2 3 0 0 0 1\n1 nan 2 3 0 0 0 1\n", None,
     r"bad.txt, line 2: a NaN/Inf value \(column 2\)"),
    ("# only\n\n# comments\n", None, r"bad.txt: the file is empty"),
    ("", None, r"bad.txt: the file is empty"),
    ("0 1 2 3 0 0 0 1\n1 1 2 x 0 0 0 1\n", None, r"bad.txt, line 2: 'x' is not a number"),
    ("0 0 0 0 0 0 0 2\n", None, r"bad.txt, line 1: the quaternion has length 2"),
    (kitti_line(np.diag([2.0, 1, 1, 1])[:3].ravel()) + "\n", None,
     r"bad.txt, line 1: the rotation .* is not orthonormal"),
    (kitti_line() + "\n", "g2o", r"bad.txt: unknown trajectory format 'g2o'"),
    ("0,1,2,3,1,0,0,0\n1,1,2,3\n", "csv", r"bad.txt, line 2: 4 values, but the first data "
     "line has 8"),
    ("0,1,2\n", "csv", r"bad.txt, line 1: 3 values, expected 4 or 8"),
    ("t,x,y,z\n", "csv", r"bad.txt: the file holds a header line and no data"),
    ("0 1 2 3 0 0 0 1\n", "kitti", r"bad.txt, line 1: 8 values, expected 12"),
])
def test_errors(tmp_path, content, fmt, pattern):
    p = tmp_path / "bad.txt"
    p.write_text(content)
    with pytest.raises(TrajectoryError, match=pattern) as info:
        read_trajectory(p, fmt=fmt)
    assert isinstance(info.value, UserError)


def test_missing_and_inconsistent_write(tmp_path):
    with pytest.raises(TrajectoryError, match=r"nope.txt: no such file"):
        read_trajectory(tmp_path / "nope.txt")
    with pytest.raises(TrajectoryError, match=r"calib .* KITTI pose files only"):
        (tmp_path / "a.tum").write_text("0 0 0 0 0 0 0 1\n")
        read_trajectory(tmp_path / "a.tum", calib=KITTI_TR)
    t = traj("tum")
    with pytest.raises(TrajectoryError, match=r"out.txt: 7 poses but 6 stamps"):
        write_trajectory(tmp_path / "out.txt", t._replace(stamps=t.stamps[:6]))
    bad = t.poses.copy()
    bad[2, 0, 3] = np.nan
    with pytest.raises(TrajectoryError, match=r"out.txt: the trajectory holds NaN/Inf"):
        write_trajectory(tmp_path / "out.txt", t._replace(poses=bad))
    with pytest.raises(TrajectoryError, match=r"unknown trajectory format 'ply'"):
        write_trajectory(tmp_path / "out.txt", t, fmt="ply")
    assert not (tmp_path / "out.txt").exists()
