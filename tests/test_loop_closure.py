"""Loop closure end to end on a small simulated drive (featnet_jax/loop_closure/closure.py,
experiments/loop_closure.py): outputs, resuming, the distributed path on a local Dask cluster
giving the same edges as the local one, and bad input."""
from __future__ import annotations

import dataclasses
import json
import shutil
import subprocess
import sys

import numpy as np
import pytest

from featnet_jax import acceptance
from featnet_jax.errors import UserError
from featnet_jax.loop_closure import closure, scan_cache
from featnet_jax.loop_closure.engine import dask_client
from featnet_jax.loop_closure.tasks import ModelSpec, PriorGate
from featnet_jax.preparation import Preparation
from featnet_jax.sim import drives
from featnet_jax.trajectories import read_trajectory

#: A short test drive: two laps of the campus square, a scan every 6 m (21 scans).
DRIVE, SPACING_M = "os0_128_campus", 6.0
#: Fewer points per scan than the default 16,384: the test's speed only.
PREPARATION = Preparation(num_points=4096)
SETTINGS = closure.ClosureSettings(min_gap=20.0, preparation=PREPARATION)


@pytest.fixture(scope="module")
def drive_dir(tmp_path_factory):
    out = tmp_path_factory.mktemp("drive")
    drives.write_drive(out, drives.make_drive(DRIVE, drives.TEST_SEED, spacing_m=SPACING_M),
                       progress=False)
    return out


def _inputs(drive_dir):
    odo = read_trajectory(drive_dir / drives.ODOMETRY_FILE)
    odo = odo._replace(stamps=np.loadtxt(drive_dir / drives.TIMES_FILE))
    gt = read_trajectory(drive_dir / drives.POSES_FILE)
    return closure.list_scans(drive_dir / drives.SCAN_DIR), odo, gt


@pytest.fixture(scope="module")
def local_run(drive_dir, tmp_path_factory):
    scans, odo, gt = _inputs(drive_dir)
    out = tmp_path_factory.mktemp("local")
    return out, closure.close_loops(scans, odo, out, ModelSpec(), SETTINGS, gt=gt)


def _edges(out):
    return {(r["i"], r["j"]): r for r in map(json.loads,
                                             (out / closure.EDGES_FILE).read_text().splitlines())}


@pytest.mark.slow
def test_local_run_closes_loops_and_writes_its_outputs(local_run, drive_dir):
    out, s = local_run
    for name in (closure.SUMMARY_FILE, closure.EDGES_FILE, closure.GRAPH_FILE, closure.PLOT_FILE,
                 closure.TRAJECTORY_FILES["kitti"]):
        assert (out / name).stat().st_size > 0, name
    assert s["scans"] == 21 and s["candidates"] > 0
    e = s["loop_edges"]
    assert e["trusted"] > 0 and e["trusted_wrong"] == 0
    assert e["revisits_closed"] > 0
    optimised = read_trajectory(out / closure.TRAJECTORY_FILES["kitti"])
    assert optimised.poses.shape == (21, 4, 4)
    np.testing.assert_allclose(optimised.poses[0], np.eye(4), atol=1e-6)
    assert s["ape_rpe"]["optimised"]["ape_rmse_m"] < s["ape_rpe"]["input"]["ape_rmse_m"]
    records = _edges(out)
    assert len(records) == s["candidates"]
    for r in records.values():   # every record carries its evidence and error
        assert {"trusted", "failure", "transform", "prior_offset_m", "error_m"} <= set(r)
        assert r["trusted"] == (r["failure"] is None)


@pytest.mark.slow
def test_rerun_resumes_from_the_cache(local_run, drive_dir, monkeypatch):
    out, first = local_run
    scans, odo, gt = _inputs(drive_dir)
    lines = (out / closure.EDGES_FILE).read_text().splitlines()
    # a kill mid-way: one scan's features and the last edges lost, a line cut short
    scan_cache.scan_file(out / scan_cache.FEATURES_DIR, 3).unlink()
    (out / closure.EDGES_FILE).write_text("\n".join(lines[:-2]) + "\n" + lines[-2][:20])
    again = closure.close_loops(scans, odo, out, ModelSpec(), SETTINGS, gt=gt)
    assert again["features"]["computed"] == 1
    assert again["registrations"]["computed"] == 2
    assert again["loop_edges"] == first["loop_edges"]
    with pytest.raises(UserError, match="other settings"):
        closure.close_loops(scans, odo, out, ModelSpec(weights="mixture"), SETTINGS, gt=gt)
    # other registration settings or another trajectory: the edges are not reused silently
    other = dataclasses.replace(SETTINGS, gate=PriorGate(floor_m=1.0))
    with pytest.raises(UserError, match="loop edges registered with other settings.*gate"):
        closure.close_loops(scans, odo, out, ModelSpec(), other, gt=gt)
    with pytest.raises(UserError, match="trajectory_sha256"):
        closure.close_loops(scans, gt._replace(stamps=odo.stamps), out, ModelSpec(), SETTINGS,
                            gt=gt)

    # recalibrated trust rules: the cached verdicts are not reused either
    looser = {"inlier_excess": 8}       # any other rule (bounds or a score alike)
    monkeypatch.setitem(acceptance.TRUST_RULES, acceptance.RULE_NMS_RADIUS,
                        (looser, acceptance.TRUST_RULE_VIEWPOINTS))
    with pytest.raises(UserError,
                       match="loop edges registered with other settings.*trust_rules_sha256"):
        closure.close_loops(scans, odo, out, ModelSpec(), SETTINGS, gt=gt)


@pytest.mark.slow
def test_dask_local_cluster_gives_the_same_edges(local_run, drive_dir, tmp_path):
    pytest.importorskip("distributed")
    out_local, _ = local_run
    scans, odo, gt = _inputs(drive_dir)
    with dask_client(workers=2) as client:
        s = closure.close_loops(scans, odo, tmp_path, ModelSpec(), SETTINGS, "dask", client, gt)
    assert s["engine"] == "dask"
    a, b = _edges(out_local), _edges(tmp_path)
    assert a.keys() == b.keys()
    for key in a:
        assert a[key]["trusted"] == b[key]["trusted"], key
        np.testing.assert_allclose(a[key]["transform"], b[key]["transform"], atol=1e-3)


def test_positions_only_and_count_mismatch(tmp_path, drive_dir):
    scans, odo, _ = _inputs(drive_dir)
    with pytest.raises(UserError, match="20 scans but 21 poses"):
        closure.close_loops(scans[:-1], odo, tmp_path, ModelSpec(), SETTINGS)
    with pytest.raises(UserError, match="no point cloud files"):
        closure.list_scans(tmp_path)


def _cli(*args):
    return subprocess.run([sys.executable, "-m", "experiments.loop_closure", *args],
                          capture_output=True, text=True, timeout=600)


def test_cli_bad_input_is_one_line(tmp_path, drive_dir):
    r = _cli("--scans", str(drive_dir / drives.SCAN_DIR), "--output_dir", str(tmp_path))
    assert r.returncode == 2 and r.stderr.strip() == \
        "error: --poses is required (see --help for examples)"
    bad = tmp_path / "poses.txt"
    bad.write_text("1 2 3\n")
    r = _cli("--scans", str(drive_dir / drives.SCAN_DIR), "--poses", str(bad), "--output_dir",
             str(tmp_path / "out"))
    assert r.returncode == 2 and "poses.txt" in r.stderr and "Traceback" not in r.stderr


@pytest.mark.slow
def test_cli_gps_positions_only(tmp_path, drive_dir, local_run):
    """GPS positions alone: candidates and trusted edges (features reused from the local run's
    cache), no graph, and a one-line note saying so."""
    out_local, _ = local_run
    out = tmp_path / "gps"
    shutil.copytree(out_local / scan_cache.FEATURES_DIR, out / scan_cache.FEATURES_DIR)
    r = _cli("--scans", str(drive_dir / drives.SCAN_DIR), "--poses",
             str(drive_dir / drives.GPS_FILE), "--output_dir", str(out), "--min_gap", "20",
             "--num_points", "4096", "--gt", str(drive_dir / drives.POSES_FILE))
    assert r.returncode == 0, r.stderr
    assert "positions only" in r.stdout
    s = json.loads((out / closure.SUMMARY_FILE).read_text())
    assert s["graph"] is None and s["features"]["computed"] == 0
    assert s["loop_edges"]["trusted_wrong"] == 0


def test_cli_bad_scan_file_is_one_line(tmp_path, drive_dir):
    """A scan whose byte count fits no column count stops the run with one line naming it."""
    scans = tmp_path / "scans"
    scans.mkdir()
    (scans / "000000.bin").write_bytes(b"\0" * 10)
    shutil.copy(drive_dir / drives.SCAN_DIR / "000001.bin", scans / "000001.bin")
    poses = tmp_path / "poses.txt"
    poses.write_text("1 0 0 0 0 1 0 0 0 0 1 0\n1 0 0 1 0 1 0 0 0 0 1 0\n")
    r = _cli("--scans", str(scans), "--poses", str(poses), "--output_dir", str(tmp_path / "o"))
    assert r.returncode == 2, r.stderr
    assert "Traceback" not in r.stderr
    last = r.stderr.strip().splitlines()[-1]    # after the progress bar's lines
    assert last.startswith("error: ") and "000000.bin: byte count 10" in last, r.stderr
    assert r.stderr.count("error: ") == 1, r.stderr
