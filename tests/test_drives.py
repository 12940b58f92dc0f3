"""Tests of the simulated drives with loops (featnet_jax/sim/drives.py, issue 29): the routes of
every preset revisit places, the ground truth starts at the identity and maps consecutive scans
and revisits onto the same world structure, the odometry drifts plausibly and more with
distance, GPS noise is receiver-like, the same seed gives the same drive, and the folder layout
is KITTI's, resumable and refuses other settings. Routes are cheap (no ray casting); few scans
are cast (VLP-16, a hall)."""
from __future__ import annotations

import json

import numpy as np
import pytest
from scipy.spatial import cKDTree

from _cli import run_cli
from featnet_jax.errors import DatasetError, UserError
from featnet_jax.sim import drives as dr
from featnet_jax.sim.completion import MARKER

#: Median distance of a scan's points (within :data:`NEAR_M` of its sensor) to the other scan's
#: under the ground truth, m: ring spacing and 2-3 cm range noise.
MAX_MEDIAN_NN = 0.3
NEAR_M = 20.0
#: A wrong ground truth (shifted this far along every axis, m) must be caught.
SHIFT = 0.5
#: Plausible odometry drift: the largest position error over a drive, % of its length.
DRIFT_PCT = (0.1, 5.0)


@pytest.fixture(scope="module")
def drives() -> dict[str, dr.Drive]:
    """Every preset's drive of the test seed (routes only: scans are cast on demand)."""
    return {name: dr.make_drive(name, dr.TEST_SEED) for name in dr.DRIVES}


def _nn_median(drive: dr.Drive, i: int, j: int, shift: float = 0.0) -> float:
    """Median distance of scan ``j``'s near points to scan ``i``'s, both mapped by the true
    poses (scan ``j``'s shifted by ``shift`` m along every axis), m."""
    a, b = drive.scan(i), drive.scan(j)
    world_a = a[:, :3] @ drive.poses[i, :3, :3].T + drive.poses[i, :3, 3]
    near = b[np.linalg.norm(b[:, :3], axis=1) < NEAR_M, :3]
    world_b = near @ drive.poses[j, :3, :3].T + drive.poses[j, :3, 3] + shift
    return float(np.median(cKDTree(world_a).query(world_b)[0]))


def test_same_seed_same_drive():
    a, b = dr.make_drive("vlp16_street", 3), dr.make_drive("vlp16_street", 3)
    for field in ("poses", "odometry", "gps", "times", "passes"):
        np.testing.assert_array_equal(getattr(a, field), getattr(b, field))
    np.testing.assert_array_equal(a.scan(2), b.scan(2))
    other = dr.make_drive("vlp16_street", 4)
    assert not np.allclose(other.poses[-1], a.poses[-1])
    short = dr.make_drive("vlp16_street", 3, max_scans=5)      # a prefix of the whole drive
    assert len(short) == 5
    np.testing.assert_array_equal(short.odometry, a.odometry[:5])
    np.testing.assert_array_equal(short.scan(4), a.scan(4))
    # the sensor is all that differs between the street presets of a seed
    np.testing.assert_array_equal(dr.make_drive("hdl64e_street", 3).poses, a.poses)


@pytest.mark.parametrize("name", list(dr.DRIVES))
def test_route_revisits(drives, name):
    d = drives[name]
    n = len(d)
    assert 50 <= n <= 250, n
    np.testing.assert_array_equal(d.poses[0], np.eye(4))
    np.testing.assert_array_equal(d.odometry[0], np.eye(4))
    R = d.poses[:, :3, :3]
    np.testing.assert_allclose(R @ np.swapaxes(R, 1, 2), np.broadcast_to(np.eye(3), R.shape),
                               atol=1e-9)
    assert np.all(np.diff(d.times) > 0)
    assert sorted(set(d.passes.tolist())) == list(range(len(d.preset.legs)))
    step = np.linalg.norm(np.diff(d.poses[:, :3, 3], axis=0), axis=1)
    within = d.passes[1:] == d.passes[:-1]
    np.testing.assert_allclose(np.median(step[within]), d.spacing_m, rtol=0.1)
    rv = d.revisits()
    assert len(rv) > 0
    i, j = rv[:, 0], rv[:, 1]
    assert np.all(j < i)
    assert np.all(np.linalg.norm(d.poses[i, :3, 3] - d.poses[j, :3, 3], axis=1)
                  < dr.REVISIT_RADIUS_M)
    assert np.all(d.times[i] - d.times[j] >= dr.MIN_GAP_S)
    assert np.any(d.passes[i] != d.passes[j])             # another pass comes back
    # scans either side of a turn are near in space but not in time: never revisits
    turn = np.flatnonzero(~within)[0]
    assert not np.any((i == turn + 1) & (j == turn))


def test_street_return_faces_the_other_way(drives):
    d = drives["hdl64e_street"]
    rv = d.revisits()
    back = rv[(d.passes[rv[:, 0]] == 1) & (d.passes[rv[:, 1]] == 0)]
    again = rv[(d.passes[rv[:, 0]] == 2) & (d.passes[rv[:, 1]] == 0)]
    assert len(back) and len(again)

    def heading_deg(pairs):
        x = d.poses[:, :2, 0]
        cos = (x[pairs[:, 0]] * x[pairs[:, 1]]).sum(1) / np.linalg.norm(x[pairs[:, 0]], axis=1) \
            / np.linalg.norm(x[pairs[:, 1]], axis=1)
        return np.degrees(np.arccos(np.clip(cos, -1, 1)))

    assert np.median(heading_deg(back)) > 160
    assert np.median(heading_deg(again)) < 20
    assert np.all(d.visits[d.passes == 2] != d.visits[d.passes == 0])   # other parked cars


@pytest.mark.parametrize("name", list(dr.DRIVES))
def test_odometry_drift_plausible(drives, name):
    d = drives[name]
    err = np.linalg.norm(d.odometry[:, :3, 3] - d.poses[:, :3, 3], axis=1)
    pct = 100 * err.max() / d.route_length
    assert DRIFT_PCT[0] <= pct <= DRIFT_PCT[1], pct
    m, deg = d.drift()
    assert m == pytest.approx(err[-1]) and 0 < deg < 20
    # the drawn scale error: travelled distances differ by it (plus cm of step noise)
    odo = np.linalg.norm(np.diff(d.odometry[:, :3, 3], axis=0), axis=1).sum()
    low, high = dr.DRIVES[name].odometry.scale_pct
    assert low - 0.15 <= 100 * abs(odo / d.route_length - 1) <= high + 0.15


def test_odometry_drift_grows_with_distance(drives):
    poses = drives["vlp16_street"].poses
    err = np.mean([np.linalg.norm(dr.drift_odometry(poses, np.random.default_rng(s))[:, :3, 3]
                                  - poses[:, :3, 3], axis=1) for s in range(20)], axis=0)
    n = len(poses)
    assert err[n // 10] < err[n // 2] < err[-1]
    assert 0.5 < err[-1] < 20


def test_gps_noise_statistics():
    times = np.arange(40000.0)
    e = dr.gps_noise(times, np.random.default_rng(0))
    g = dr.GpsNoise()
    std = e.std(axis=0)
    np.testing.assert_allclose(std[:2], np.hypot(g.horizontal_m, g.white_horizontal_m), rtol=0.1)
    np.testing.assert_allclose(std[2], np.hypot(g.vertical_m, g.white_vertical_m), rtol=0.1)
    lag = int(g.correlation_s)
    corr = np.corrcoef(e[:-lag, 0], e[lag:, 0])[0, 1]
    expected = np.exp(-1) * g.horizontal_m ** 2 / std[0] ** 2
    assert abs(corr - expected) < 0.1
    assert np.corrcoef(e[:-1, 0], e[1:, 0])[0, 1] > 0.8       # a wandering bias, not white


@pytest.mark.parametrize("name", list(dr.DRIVES))
def test_gps_of_a_drive(drives, name):
    d = drives[name]
    err = d.gps - d.poses[:, :3, 3]
    horizontal = np.sqrt((err[:, :2] ** 2).sum(1).mean())
    assert 0.3 < horizontal < 5.0, horizontal
    assert np.sqrt((err[:, 2] ** 2).mean()) < 10.0


def test_ground_truth_aligns_scans():
    d = dr.make_drive("hdl64e_street", dr.TEST_SEED, max_scans=2)
    good = _nn_median(d, 0, 1)
    assert good < MAX_MEDIAN_NN
    assert _nn_median(d, 0, 1, SHIFT) > 2 * good
    hall = dr.make_drive("os0_128_hall", dr.TEST_SEED)
    rv = hall.revisits()
    back = rv[hall.passes[rv[:, 0]] != hall.passes[rv[:, 1]]]
    gap = np.linalg.norm(hall.poses[back[:, 0], :3, 3] - hall.poses[back[:, 1], :3, 3], axis=1)
    i, j = back[np.argmin(gap)]                             # a revisit from the way back
    good = _nn_median(hall, i, j)
    assert good < MAX_MEDIAN_NN
    assert _nn_median(hall, i, j, SHIFT) > 2 * good


def test_write_drive_layout_resume_and_settings(tmp_path):
    d = dr.make_drive("vlp16_street", dr.TEST_SEED, max_scans=4)
    out = dr.write_drive(tmp_path / "drive", d, progress=False)
    n = len(d)
    bins = sorted((out / "velodyne").glob("*.bin"))
    assert [p.name for p in bins] == [f"{i:06d}.bin" for i in range(n)]
    for i, p in enumerate(bins):
        assert p.stat().st_size % 16 == 0 and p.stat().st_size > 0
        scan = np.fromfile(p, "<f4").reshape(-1, 4)
        if i == 0:
            np.testing.assert_array_equal(scan, d.scan(0))
        assert 0 <= scan[:, 3].min() and scan[:, 3].max() <= 1
    for name, poses in (("poses.txt", d.poses), ("odometry.txt", d.odometry)):
        lines = (out / name).read_text().splitlines()
        assert len(lines) == n and all(len(line.split()) == 12 for line in lines)
        np.testing.assert_allclose(dr.read_kitti_poses(out / name), poses, atol=1e-6)
    gps = (out / "gps.csv").read_text().splitlines()
    assert gps[0] == "timestamp,x,y,z" and len(gps) == n + 1
    np.testing.assert_allclose(np.loadtxt(out / "gps.csv", delimiter=",", skiprows=1),
                               np.c_[d.times, d.gps], atol=1e-4)
    np.testing.assert_allclose(np.loadtxt(out / "times.txt"), d.times, atol=1e-6)
    record = json.loads((out / "drive.json").read_text())
    assert record["preset"] == "vlp16_street" and record["seed"] == dr.TEST_SEED
    assert record["scans"] == n and record["passes"] == d.passes.tolist()
    assert record["revisits"] == d.revisits().tolist()
    assert set(record["final_drift"]) >= {"translation_m", "rotation_deg"}
    assert (out / MARKER).is_file()

    # a rerun skips the finished drive; an interrupted one keeps its scans
    stamps = {p.name: p.stat().st_mtime_ns for p in bins}
    dr.write_drive(out, d, progress=False)
    assert {p.name: p.stat().st_mtime_ns for p in bins} == stamps
    (out / MARKER).unlink()
    bins[2].unlink()
    dr.write_drive(out, d, progress=False)
    assert (out / MARKER).is_file() and bins[2].is_file()
    assert all(p.stat().st_mtime_ns == stamps[p.name] for p in bins if p != bins[2])

    # other settings, or a folder that is not a drive, are refused
    with pytest.raises(DatasetError, match="other settings"):
        dr.write_drive(out, dr.make_drive("vlp16_street", dr.TEST_SEED, max_scans=3))
    (tmp_path / "other").mkdir()
    (tmp_path / "other" / "notes.txt").write_text("mine")
    with pytest.raises(DatasetError, match="not a drive"):
        dr.write_drive(tmp_path / "other", d)


def test_bad_input_is_refused():
    with pytest.raises(UserError, match="hdl64e_street"):
        dr.make_drive("no_such_drive", 0)
    with pytest.raises(UserError, match="max_scans"):
        dr.make_drive("vlp16_street", 0, max_scans=0)
    with pytest.raises(UserError, match="spacing_m"):
        dr.make_drive("vlp16_street", 0, spacing_m=0.0)


def test_cli(tmp_path):
    out = tmp_path / "d"
    args = ("--drive=os0_128_hall", "--max_scans=2", f"--out={out}", "--noprogress")
    r = run_cli("make_drive", *args)
    assert r.returncode == 0, r.stderr
    assert "os0_128_hall seed 0: 2 scans" in r.stdout and "revisits" in r.stdout
    assert "already written" in run_cli("make_drive", *args).stdout
    r = run_cli("make_drive", *args[:-2], "--max_scans=3", f"--out={out}")
    assert r.returncode == 2 and "other settings" in r.stderr
