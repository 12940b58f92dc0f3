"""A training set from a drive (issue 30): featnet_jax/datasets/from_drive.py and
experiments/make_training_set.py on a short simulated drive (its noisy GPS positions alone, and
its exact poses), read by the training reader and pipeline; fine-tuning shipped weights on it
(experiments/train.py --init_from)."""
from __future__ import annotations

import json
import shutil
import sys
from pathlib import Path

import numpy as np
import pytest

sys.path.insert(0, str(Path(__file__).parent))
from _cli import run_cli  # noqa: E402

from featnet_jax import pretrained, warm_start  # noqa: E402
from featnet_jax.datasets import OxfordDataset  # noqa: E402
from featnet_jax.datasets import from_drive as fd  # noqa: E402
from featnet_jax.datasets.oxford import parse_train_txt  # noqa: E402
from featnet_jax.datasets.pipeline import make_pipeline  # noqa: E402
from featnet_jax.errors import CheckpointError, UserError  # noqa: E402
from featnet_jax.io import write_bin  # noqa: E402
from featnet_jax.loop_closure.closure import list_scans  # noqa: E402
from featnet_jax.sim import drives  # noqa: E402
from featnet_jax.trajectories import Trajectory, read_trajectory  # noqa: E402

#: 20 scans 4 m apart (a 73 m prefix of the first pass): neighbours are positives (< 5 m), the
#: ends are negatives of each other (> 50 m).
NUM_SCANS, DRIVE_SPACING = 20, 4.0
CLUSTER_PAIRS = 20


@pytest.fixture(scope="module")
def drive_dir(tmp_path_factory):
    out = tmp_path_factory.mktemp("drive")
    d = drives.make_drive("vlp16_street", drives.TEST_SEED, max_scans=NUM_SCANS,
                          spacing_m=DRIVE_SPACING)
    drives.write_drive(out, d, progress=False)
    return out


@pytest.fixture(scope="module")
def gps_set(drive_dir, tmp_path_factory):
    """The set of the drive's noisy GPS positions (no orientations)."""
    out = tmp_path_factory.mktemp("gps_set") / "data"
    traj = read_trajectory(drive_dir / "gps.csv")
    summary = fd.make_training_set(list_scans(drive_dir / "velodyne"), traj, out,
                                   progress=False)
    return out, summary


@pytest.fixture(scope="module")
def pose_set(drive_dir, tmp_path_factory):
    """The set of the drive's exact poses (KITTI pose file): poses.txt and clusters/ too."""
    out = tmp_path_factory.mktemp("pose_set") / "data"
    traj = read_trajectory(drive_dir / "poses.txt")
    summary = fd.make_training_set(list_scans(drive_dir / "velodyne"), traj, out,
                                   num_cluster_pairs=CLUSTER_PAIRS, progress=False)
    return out, summary


def _brute_force_labels(xy: np.ndarray, r: float) -> list[list[int]]:
    d = np.linalg.norm(xy[:, None] - xy[None], axis=-1)
    return [[j for j in range(len(xy)) if j != i and d[i, j] <= r] for i in range(len(xy))]


# ---- the set of positions only -----------------------------------------------------------

def test_positions_only_set_is_the_oxford_layout(gps_set):
    out, s = gps_set
    assert (out / fd.MARKER).is_file() and (out / fd.SETTINGS_FILE).is_file()
    for name in ("train.txt", "metadata.txt", "scans.txt"):
        assert (out / "train" / name).is_file(), name
    assert not (out / "train" / "poses.txt").exists() and not (out / "clusters").exists()
    assert s["clouds"] == s["scans"] == NUM_SCANS and s["skipped"] == {}
    assert not s["poses_written"] and s["cluster_pairs"] == 0 and not s["finished_before"]
    assert json.loads((out / fd.MARKER).read_text())["clouds"] == NUM_SCANS
    ds = OxfordDataset(out)
    assert ds.num_train == NUM_SCANS and not ds.has_poses
    for i in range(ds.num_train):
        c = ds.load_train_cloud(i)
        assert c.dtype == np.float32 and c.shape[1] == 6 and len(c) >= fd.MIN_CLOUD_POINTS
        assert np.linalg.norm(c[:, :3], axis=1).max() <= fd.CROP_RADIUS_M + 1e-3
        np.testing.assert_allclose(np.linalg.norm(c[:, 3:], axis=1), 1.0, atol=1e-4)
        # facing the sensor (the origin) wherever the normal is not edge-on
        facing = (-c[:, :3] * c[:, 3:]).sum(1) / np.linalg.norm(c[:, :3], axis=1)
        assert (facing > -1e-3).mean() > 0.99


def test_train_txt_matches_a_brute_force_labelling(gps_set, drive_dir):
    out, s = gps_set
    gps = read_trajectory(drive_dir / "gps.csv").poses[:, :3, 3]
    entries = parse_train_txt(out / "train" / "train.txt")
    scans = [int(line.split()[1]) for line in
             (out / "train" / "scans.txt").read_text().splitlines()[1:]]
    assert scans == list(range(NUM_SCANS))          # 4 m apart: every scan starts a cloud
    assert [e.path for e in entries] == [f"clouds/{i:06d}.bin" for i in scans]
    xy = gps[scans, :2]
    pos = _brute_force_labels(xy, fd.POSITIVE_RADIUS_M)
    nonneg = _brute_force_labels(xy, fd.NON_NEGATIVE_RADIUS_M)
    for i, e in enumerate(entries):
        assert e.positives.tolist() == pos[i], i
        assert e.non_negatives.tolist() == nonneg[i], i
    meta = np.loadtxt(out / "train" / "metadata.txt", skiprows=1)
    np.testing.assert_allclose(meta[:, 1:], gps[scans], atol=1e-5)
    # triplets: anchors with a positive and a negative, as the training reader counts them
    anchors = [i for i in range(len(xy)) if pos[i] and len(xy) - len(nonneg[i]) - 1 > 0]
    assert s["triplet_anchors"] == len(anchors) == len(OxfordDataset(out).valid_anchors())
    assert 0 < len(anchors) < NUM_SCANS
    assert s["positive_pairs"] == sum(map(len, pos)) // 2


def test_the_pipeline_serves_triplet_batches(gps_set):
    out, _ = gps_set
    ds = OxfordDataset(out)
    pipe = make_pipeline(ds, batch_size=2, num_points=512, prefetch=1, num_threads=1)
    batch = pipe.batch_at(0)
    assert batch["anchor"].shape == (2, 512, 3) and batch["positive"].shape == (2, 512, 3)
    assert batch["has_pose"].tolist() == [False, False]
    for a, p, n in pipe.triplets_at(0):
        assert p == a or p in ds.positives(a)
        assert n not in ds.non_negatives(a) and n != a and n not in ds.positives(a)


def test_cli_reports_counts_and_skips_a_finished_set(gps_set, drive_dir, tmp_path):
    out, s = gps_set
    # a set finished before the summary recorded its poses' source reads as it did
    old = shutil.copytree(out, tmp_path / "old")
    summary = json.loads((old / fd.MARKER).read_text())
    summary.pop("pose_source")
    (old / fd.MARKER).write_text(json.dumps(summary))
    r = run_cli("make_training_set", f"--scans={drive_dir / 'velodyne'}",
                f"--poses={drive_dir / 'gps.csv'}", f"--out={old}", "--progress=false")
    assert r.returncode == 0 and "(already written)" in r.stdout, r.stderr
    r = run_cli("make_training_set", f"--scans={drive_dir / 'velodyne'}",
                f"--poses={drive_dir / 'gps.csv'}", f"--out={out}", "--progress=false")
    assert r.returncode == 0, r.stderr
    assert (f"{NUM_SCANS} training clouds from {NUM_SCANS} scans" in r.stdout
            and f"{s['triplet_anchors']} triplet anchors" in r.stdout
            and "(already written)" in r.stdout and "no poses.txt" in r.stdout), r.stdout
    assert f"python -m experiments.train --dataset=oxford --data_dir={out}" in r.stdout


def test_resume_keeps_written_clouds_and_refuses_other_settings(gps_set, drive_dir, tmp_path):
    src, _ = gps_set
    out = tmp_path / "data"
    shutil.copytree(src, out)
    # "interrupted": the index, the marker and one cloud missing
    for name in ("COMPLETE", "train/train.txt", "train/metadata.txt", "train/clouds/000007.bin"):
        (out / name).unlink()
    before = {p.name: p.stat().st_mtime_ns for p in (out / "train" / "clouds").iterdir()}
    traj = read_trajectory(drive_dir / "gps.csv")
    scans = list_scans(drive_dir / "velodyne")
    s = fd.make_training_set(scans, traj, out, progress=False)
    assert s["clouds"] == NUM_SCANS and not s["finished_before"]
    after = {p.name: p.stat().st_mtime_ns for p in (out / "train" / "clouds").iterdir()}
    assert {k: after[k] for k in before} == before               # kept, not rewritten
    for name in ("train/train.txt", "train/clouds/000007.bin", "train/metadata.txt"):
        assert (out / name).read_bytes() == (src / name).read_bytes(), name
    assert fd.make_training_set(scans, traj, out, progress=False)["finished_before"]
    with pytest.raises(UserError, match="other settings .*spacing_m"):
        fd.make_training_set(scans, traj, out, spacing_m=3.0, progress=False)
    (tmp_path / "foreign").mkdir()
    (tmp_path / "foreign" / "notes.txt").write_text("x")
    with pytest.raises(UserError, match="not a training set"):
        fd.make_training_set(scans, traj, tmp_path / "foreign", progress=False)


def test_sparse_and_empty_scans_are_skipped_and_counted(drive_dir, tmp_path):
    scans = tmp_path / "scans"
    scans.mkdir()
    for i in range(4):
        shutil.copy(drive_dir / "velodyne" / f"{i:06d}.bin", scans / f"{i:06d}.bin")
    (scans / "000001.bin").write_bytes(b"")                         # an empty file
    write_bin(scans / "000002.bin", np.random.default_rng(0).uniform(-5, 5, (50, 4)))
    traj = read_trajectory(drive_dir / "poses.txt")
    traj = traj._replace(poses=traj.poses[:4], stamps=traj.stamps[:4])
    with pytest.warns(UserWarning, match="training has no triplets"):   # 12 m: no negatives
        s = fd.make_training_set(list_scans(scans), traj, tmp_path / "out", progress=False,
                                 num_cluster_pairs=0)
    assert s["clouds"] == 2 and s["chosen_scans"] == 4
    assert sorted(s["skipped"].values()) == [1, 1]
    assert any("empty" in r for r in s["skipped"]) and any("fewer than" in r for r in s["skipped"])
    assert [e.path for e in parse_train_txt(tmp_path / "out" / "train" / "train.txt")] == [
        "clouds/000000.bin", "clouds/000003.bin"]


def test_bad_inputs_are_one_line_errors(drive_dir, tmp_path):
    lines = (drive_dir / "gps.csv").read_text().splitlines()
    short = tmp_path / "short.csv"
    short.write_text("\n".join(lines[:-1]) + "\n")                  # one fix fewer than scans
    (tmp_path / "empty").mkdir()
    truncated = tmp_path / "truncated"
    shutil.copytree(drive_dir / "velodyne", truncated)
    (truncated / "000000.bin").write_bytes(b"\0" * 10)            # fits no column count
    cases = [
        ((f"--scans={truncated}", f"--poses={drive_dir / 'gps.csv'}", f"--out={tmp_path / 'e'}"),
         "000000.bin: byte count 10"),
        ((f"--scans={drive_dir / 'velodyne'}", f"--poses={short}", f"--out={tmp_path / 'a'}"),
         f"has {NUM_SCANS - 1} poses but there are {NUM_SCANS} scans"),
        ((f"--scans={tmp_path / 'empty'}", f"--poses={drive_dir / 'gps.csv'}",
          f"--out={tmp_path / 'b'}"), "no point cloud files"),
        ((f"--scans={drive_dir / 'velodyne'}", f"--poses={drive_dir / 'gps.csv'}",
          f"--out={tmp_path / 'c'}", "--accumulate=3"), "needs their orientations"),
        ((f"--scans={drive_dir / 'velodyne'}", f"--out={tmp_path / 'd'}"), "--poses required"),
    ]
    for args, message in cases:
        r = run_cli("make_training_set", *args, "--progress=false")
        assert r.returncode == 2, (args, r.stderr)
        assert r.stderr.count("\n") == 1 and r.stderr.startswith("error: "), r.stderr
        assert message in r.stderr, r.stderr
        assert "Traceback" not in r.stderr


# ---- poses and their timing --------------------------------------------------------------

def test_scan_poses_interpolate_at_the_scans_times(drive_dir):
    traj = read_trajectory(drive_dir / "poses.txt")
    times = np.loadtxt(drive_dir / "times.txt")
    stamped = Trajectory(traj.poses, times, True, "tum")
    np.testing.assert_allclose(fd.scan_poses(stamped, NUM_SCANS, times), traj.poses, atol=1e-9)
    half = Trajectory(traj.poses[::2], times[::2], True, "tum")      # poses at half the rate
    mid = fd.scan_poses(half, 9, (times[0:18:2] + times[2:20:2]) / 2)
    np.testing.assert_allclose(mid[:, :3, 3], (traj.poses[0:18:2, :3, 3]
                                               + traj.poses[2:20:2, :3, 3]) / 2, atol=1e-9)
    assert np.allclose(mid[:, :3, :3] @ np.swapaxes(mid[:, :3, :3], 1, 2), np.eye(3), atol=1e-9)
    # a KITTI file has no stamps: one pose per scan, with or without times
    np.testing.assert_array_equal(fd.scan_poses(traj, NUM_SCANS, times), traj.poses)
    with pytest.raises(UserError, match="KITTI pose file"):
        fd.scan_poses(half._replace(format="kitti"), NUM_SCANS, times)
    with pytest.raises(UserError, match="outside"):
        fd.scan_poses(stamped, NUM_SCANS, times + 1000.0)
    with pytest.raises(UserError, match="19 scan timestamps for 20 scans"):
        fd.scan_poses(stamped, NUM_SCANS, times[:-1])


def test_select_clouds_every_spacing_metres_and_none_at_a_stop():
    x = np.r_[np.arange(0.0, 10.0, 0.5), np.full(30, 10.0), np.arange(10.5, 14.0, 0.5)]
    p = np.c_[x, np.zeros_like(x), np.zeros_like(x)]
    keep = fd.select_clouds(p, 2.0)
    assert p[keep, 0].tolist() == [0.0, 2.0, 4.0, 6.0, 8.0, 10.0, 12.0]
    assert fd.select_clouds(p, 0.0).tolist() == list(range(len(p)))


def test_set_with_orientations_has_poses_and_cluster_pairs(pose_set, drive_dir):
    out, s = pose_set
    ds = OxfordDataset(out)
    gt = read_trajectory(drive_dir / "poses.txt").poses
    assert ds.has_poses and s["poses_written"]
    np.testing.assert_allclose(ds.train_poses, gt, atol=1e-6)
    pairs = ds.cluster_pairs()
    assert len(pairs) == s["cluster_pairs"] and CLUSTER_PAIRS // 2 <= len(pairs) <= CLUSTER_PAIRS
    from scipy.spatial import cKDTree

    gaps = {0: [], 1: []}
    for c0, c1, label in ds.iter_clusters():
        for c in (c0, c1):
            assert len(c) >= fd.MIN_CLUSTER_POINTS
            assert np.linalg.norm(c[:, :3], axis=1).max() <= fd.CLUSTER_RADIUS_M + 1e-4
        gaps[label].append(np.median(cKDTree(c0[:, :3]).query(c1[:, :3])[0]))
    # a matching pair is the same place in one frame's axes: its points lie on each other
    assert np.median(gaps[1]) < 0.4 < np.median(gaps[0])
    pipe = make_pipeline(ds, batch_size=2, num_points=256, prefetch=1, num_threads=1)
    assert pipe.batch_at(0)["has_pose"].tolist() == [True, True]


def test_track_poses_are_the_gps_track_levelled_along_the_travel(drive_dir, tmp_path):
    """``track_poses``: poses.txt from GPS positions alone (the fixes as they are, the yaw of
    the travel), close to the exact poses as a GPS track is (the fixes' metres, a few degrees);
    no cluster pairs; the pipeline serves them as poses."""
    gps = read_trajectory(drive_dir / "gps.csv")
    out = tmp_path / "track"
    s = fd.make_training_set(list_scans(drive_dir / "velodyne"), gps, out, progress=False,
                             track_poses=True)
    assert s["poses_written"] and s["pose_source"] == "gps_track" and s["cluster_pairs"] == 0
    assert not (out / "clusters").exists()
    ds = OxfordDataset(out)
    assert ds.has_poses
    kept = [int(line.split()[1]) for line in
            (out / "train" / "scans.txt").read_text().splitlines()[1:]]
    gt = read_trajectory(drive_dir / "poses.txt").poses[kept]
    np.testing.assert_allclose(ds.train_poses[:, :3, 3], gps.poses[kept, :3, 3], atol=1e-5)
    R = ds.train_poses[:, :3, :3]
    np.testing.assert_allclose(R[:, 2], np.tile([0.0, 0.0, 1.0], (len(R), 1)), atol=1e-9)
    yaw = np.arctan2(R[:, 1, 0], R[:, 0, 0])
    yaw_gt = np.arctan2(gt[:, 1, 0], gt[:, 0, 0])
    err = np.degrees(np.abs(np.angle(np.exp(1j * (yaw - yaw_gt)))))
    assert np.median(err) < 5.0, err
    pipe = make_pipeline(ds, batch_size=2, num_points=256, prefetch=1, num_threads=1)
    assert pipe.batch_at(0)["has_pose"].tolist() == [True, True]
    # the option is for positions only, and another choice of it is other settings
    with pytest.raises(UserError, match="track poses are for positions-only trajectories"):
        fd.make_training_set(list_scans(drive_dir / "velodyne"),
                             read_trajectory(drive_dir / "poses.txt"), tmp_path / "x",
                             progress=False, track_poses=True)
    with pytest.raises(UserError):
        fd.make_training_set(list_scans(drive_dir / "velodyne"), gps, out, progress=False)


def test_accumulated_scans_are_mapped_into_the_kept_scans_frame(drive_dir, tmp_path):
    traj = read_trajectory(drive_dir / "poses.txt")
    scans = list_scans(drive_dir / "velodyne")
    with pytest.warns(UserWarning, match="training has no triplets"):   # 8 m apart: no positives
        s = fd.make_training_set(scans, traj, tmp_path / "acc", accumulate=2, spacing_m=6.0,
                                 num_cluster_pairs=0, progress=False)
        one = fd.make_training_set(scans, traj, tmp_path / "one", spacing_m=6.0,
                                   num_cluster_pairs=0, progress=False)
    assert s["clouds"] == one["clouds"] == NUM_SCANS // 2
    a, b = OxfordDataset(tmp_path / "acc"), OxfordDataset(tmp_path / "one")
    from scipy.spatial import cKDTree

    for i in range(1, a.num_train):
        acc, single = a.load_train_cloud(i), b.load_train_cloud(i)
        assert len(acc) > len(single)
        d, _ = cKDTree(acc[:, :3]).query(single[:, :3])   # the kept scan is in it, in place
        assert np.median(d) < 0.15


# ---- fine-tuning shipped weights on it (experiments.train --init_from) --------------------

def test_init_from_resolves_shipped_names_and_paths(tmp_path):
    default = pretrained.DEFAULT_WEIGHTS_DIR / pretrained.WEIGHTS_FILE
    assert warm_start.resolve_init_source("default") == default
    assert warm_start.resolve_init_source(str(tmp_path)) == tmp_path
    with pytest.raises(CheckpointError, match="not the name of shipped weights .*default"):
        warm_start.resolve_init_source("no_such_weights")
    fields = warm_start.init_model_fields(default)
    assert set(fields) == set(warm_start.ARCHITECTURE_FIELDS) and fields["orientation"] == "pca"
    assert warm_start.init_model_fields(tmp_path) == {}          # a training run: its own config


@pytest.mark.slow
def test_fine_tune_from_named_weights_with_the_weak_loss(gps_set, tmp_path):
    """One full-phase step of the weak loss on the set of positions only, from the shipped
    ``default`` weights: the run starts from them (a 1e-9 learning rate barely moves them) and
    takes their architecture (orientation "pca"), with no pretraining."""
    from featnet_jax.checkpointing import phase_dir, restore_variables

    out, _ = gps_set
    work = tmp_path / "run"
    r = run_cli("train", "--dataset=tiny", f"--data_dir={out}", f"--workdir={work}",
                "--init_from=default", "--set=dataset=oxford", "--set=loss=weak",
                "--set=model.detector_loss=weak", "--set=full_steps=1",
                "--set=optimizer.lr=1e-9", "--progress=false")
    assert r.returncode == 0, r.stderr
    assert "full: steps 0 -> 1 of 1" in r.stderr and "pretrain" not in r.stderr, r.stderr
    assert not phase_dir(work, "pretrain").exists()
    cfg = json.loads((work / "config.json").read_text())
    assert cfg["init_parts"] == "all" and cfg["loss"] == "weak"
    assert Path(cfg["init_from"]).name == "default.msgpack"
    assert cfg["model"]["orientation"] == "pca" and cfg["model"]["num_clusters"] == 16
    trained, _ = restore_variables(work, which="latest")
    shipped, _ = pretrained.load_named("default")
    import jax

    got = jax.tree_util.tree_leaves(trained["params"])
    want = jax.tree_util.tree_leaves(shipped["params"])
    assert len(got) == len(want)
    for x, y in zip(got, want):
        np.testing.assert_allclose(np.asarray(x), np.asarray(y), atol=1e-6)


def test_fine_tune_with_the_gps_tracks_poses(drive_dir, tmp_path):
    """``weak+pose`` on a set of GPS positions with ``track_poses``: the pose term is trained
    from the track's rough poses (one full-phase step from the shipped weights)."""
    out = tmp_path / "track"
    fd.make_training_set(list_scans(drive_dir / "velodyne"), read_trajectory(
        drive_dir / "gps.csv"), out, progress=False, track_poses=True)
    work = tmp_path / "run"
    r = run_cli("train", "--dataset=tiny", f"--data_dir={out}", f"--workdir={work}",
                "--init_from=default", "--set=dataset=oxford", "--set=loss=weak+pose",
                "--set=model.detector_loss=weak", "--set=model.pose_neg_radius=8.0",
                "--set=full_steps=1", "--set=log_every_steps=1", "--progress=false")
    assert r.returncode == 0, r.stderr
    rows = [json.loads(line) for line in (work / "metrics.jsonl").read_text().splitlines()]
    step = [m for m in rows if m.get("phase") == "full"][-1]
    assert np.isfinite(step["pose_loss"]) and step["pose_valid"] > 0, step


def test_init_from_errors_are_one_line(gps_set, tmp_path):
    out, _ = gps_set
    for args, message in [(("--init_from=no_such_weights",), "not the name of shipped weights"),
                          (("--init_from=default", "--phase=both"), "drop --phase=both")]:
        r = run_cli("train", "--dataset=tiny", f"--data_dir={out}",
                    f"--workdir={tmp_path / 'w'}", *args)
        assert r.returncode == 2 and message in r.stderr, r.stderr
        assert r.stderr.startswith("error: ") and r.stderr.count("\n") == 1, r.stderr
