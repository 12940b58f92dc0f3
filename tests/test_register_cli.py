"""experiments.register end to end (subprocess): demo, files, outputs, and the error paths."""
from __future__ import annotations

import json
import os
import subprocess
import sys

import numpy as np
import pytest

from _cli import CACHE, EXAMPLE, REPO, run_cli
from _street import street_pair
from featnet_jax.datasets import get_dataset
from featnet_jax.evaluation.metrics import is_success
from featnet_jax.geometry import rre_deg, rte
SMALL = ["--max_keypoints=64", "--ransac_max_iterations=1000"]
#: the clouds as given: keypoints are points of the files, a shifted copy stays exact
AS_GIVEN = ["--voxel_size=0"]
#: exit status of a failed / untrusted registration (bad input: 2)
FAILED = 3

@pytest.fixture(scope="module")
def clouds(tmp_path_factory):
    """A small street cloud (6 columns, 2,048 points) and its copy shifted by t = (4, -3, 0.5):
    without rotation every cluster is the same, so registration must recover t exactly."""
    d = tmp_path_factory.mktemp("clouds")
    c1, _, _ = street_pair(3)
    c1 = c1[np.linalg.norm(c1, axis=1) < 12.0][:2048]
    t = np.array([4.0, -3.0, 0.5], np.float32)
    src = np.c_[c1, np.zeros_like(c1)].astype(np.float32)
    tgt = src.copy()
    tgt[:, :3] += t
    src.tofile(d / "src.bin")
    tgt.tofile(d / "tgt.bin")
    return d, t


def test_register_files_outputs(checkpoint, clouds, tmp_path):
    d, t = clouds
    out, feat, viz = tmp_path / "r.json", tmp_path / "feat", tmp_path / "viz.png"
    r = run_cli("register", f"--src={d / 'src.bin'}", f"--tgt={d / 'tgt.bin'}",
                f"--checkpoint={checkpoint}", f"--output={out}", f"--save_features={feat}",
                f"--viz={viz}", "--icp", *SMALL, *AS_GIVEN)
    assert r.returncode == 0, r.stderr
    assert "2048 points" in r.stdout and "ICP (point-to-plane" in r.stdout
    assert "transform (source -> target frame)" in r.stdout and "keypoints" in r.stdout
    res = json.loads(out.read_text())
    T = np.array(res["transform"])
    np.testing.assert_allclose(T[:3, 3], t, atol=0.05)
    np.testing.assert_allclose(T[:3, :3], np.eye(3), atol=0.01)
    assert res["success"] and res["keypoints_src"] <= 64 and res["num_inliers"] >= 3
    assert set(res["timing_s"]) >= {"features_src", "features_tgt", "ransac", "dense_check"}
    f_src = np.fromfile(feat / "src.bin", np.float32).reshape(-1, 35)   # x y z f_1..f_32
    f_tgt = np.fromfile(feat / "tgt.bin", np.float32).reshape(-1, 35)
    assert len(f_src) == res["keypoints_src"]
    np.testing.assert_allclose(np.linalg.norm(f_src[:, 3:], axis=1), 1.0, atol=1e-4)
    pts = np.fromfile(d / "src.bin", np.float32).reshape(-1, 6)[:, :3]
    assert np.isin(f_src[:, :3].view("V12"), pts.view("V12")).all()   # keypoints are points
    np.testing.assert_allclose(f_tgt[:, 3:], f_src[:, 3:], atol=1e-4)  # translation invariant
    assert viz.read_bytes()[:4] == b"\x89PNG"


@pytest.fixture(scope="module")
def raw_scans(tmp_path_factory):
    """A dense raw-like scan (the street cloud with 4 jittered copies of every point, 2 cm
    noise, ~10k points) and its copy shifted by t = (4, -3, 0.4) (a multiple of the 0.2 m
    voxel: both VoxelGrids alike), as a 4-column .bin (x y z reflectance), .ply and .pcd."""
    import open3d as o3d

    d = tmp_path_factory.mktemp("raw")
    rng = np.random.default_rng(0)
    c, _, _ = street_pair(3)
    c = c[np.linalg.norm(c, axis=1) < 12.0][:2048].astype(np.float64)
    dense = np.concatenate([c] + [c + rng.normal(0, 0.02, c.shape) for _ in range(4)])[:-1]
    t = np.array([4.0, -3.0, 0.4])
    files = {}
    for name, pts in (("src", dense), ("tgt", dense + t)):
        np.c_[pts, rng.uniform(0, 1, len(pts))].astype(np.float32).tofile(d / f"{name}.bin")
        pc = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(pts))
        for ext in ("ply", "pcd"):
            o3d.io.write_point_cloud(str(d / f"{name}.{ext}"), pc)
    for ext in ("bin", "ply", "pcd"):
        files[ext] = (d / f"src.{ext}", d / f"tgt.{ext}")
    return files, t, len(dense)


@pytest.mark.parametrize("ext", ["bin", "ply", "pcd"])
def test_register_raw_scans_without_flags(checkpoint, raw_scans, tmp_path, ext):
    """Raw dense scans register with no preparation flag (and no --cols: 10,239 rows of 4
    columns fit no other column count): each step's counts are printed, the VoxelGrid thins
    the cloud, and the shift is recovered."""
    files, t, n = raw_scans
    src, tgt = files[ext]
    out = tmp_path / "r.json"
    r = run_cli("register", f"--src={src}", f"--tgt={tgt}", f"--checkpoint={checkpoint}",
                f"--output={out}", "--max_keypoints=64")
    assert r.returncode == 0, r.stderr
    assert f"{n} points -> " in r.stdout and "after VoxelGrid" in r.stdout
    res = json.loads(out.read_text())
    assert res["preparation"]["src"]["voxel_grid"] < n
    T = np.array(res["transform"])
    np.testing.assert_allclose(T[:3, 3], t, atol=0.1)
    assert rre_deg(T, np.eye(4)) < 1.0


def test_register_demo(checkpoint, tmp_path):
    cache = tmp_path / "xla_cache"
    r = run_cli("register", "--demo", f"--checkpoint={checkpoint}", "--num_points=2048", *SMALL,
                f"--compilation_cache={cache}")
    assert r.returncode in (0, FAILED), r.stderr
    assert any(cache.iterdir()), "--compilation_cache: no compiled executable was stored"
    assert "error vs ground truth: RTE" in r.stdout and "VoxelGrid" in r.stdout   # applied or skipped
    if r.returncode == FAILED:   # random weights may fail; then the message says why
        assert "registration failed:" in r.stderr and "Traceback" not in r.stderr


def test_register_failure_exit_code(checkpoint, clouds, tmp_path):
    """A source cloud packed into 20 cm yields a handful of keypoints at one spot: registration
    fails with its own exit status (3, bad input is 2) and a one-line message, and --output
    still records the failure."""
    d, _ = clouds
    src = tmp_path / "blob.bin"
    blob = np.random.default_rng(0).uniform(0, 0.2, size=(2048, 3))
    np.c_[blob, np.zeros_like(blob)].astype(np.float32).tofile(src)
    out = tmp_path / "r.json"
    r = run_cli("register", f"--src={src}", f"--tgt={d / 'tgt.bin'}", f"--output={out}",
                f"--checkpoint={checkpoint}", *SMALL, *AS_GIVEN)
    assert r.returncode == FAILED
    assert r.stderr.startswith(("registration failed: RANSAC found no model",
                                "registration failed: too few keypoints",
                                "registration failed: registration not trusted"))
    assert "Traceback" not in r.stderr and len(r.stderr.strip().splitlines()) == 1
    res = json.loads(out.read_text())
    assert not res["success"] and res["failure_reason"] in r.stderr


def _shift(t) -> np.ndarray:
    T = np.eye(4)
    T[:3, 3] = t
    return T


def test_register_gt_init_and_outputs(checkpoint, clouds, tmp_path):
    """For scripts, in one run: --gt (one line of 12 numbers) prints the error and writes
    rte_m / rre_deg; --init with the true transform (JSON, as --save_pair writes) keeps every
    match and registers; the transform text files beside --output and at --transform_out give
    the JSON's transform back exactly; --save_aligned writes the source as read mapped by it."""
    d, t = clouds
    T_true = _shift(t)
    gt, init = tmp_path / "gt.txt", tmp_path / "ground_truth.json"
    gt.write_text(" ".join(repr(float(v)) for v in T_true[:3].ravel()) + "\n")
    init.write_text(json.dumps({"transform": T_true.tolist()}))
    out, t_out, aligned = tmp_path / "r.json", tmp_path / "T" / "T.txt", tmp_path / "al.ply"
    r = run_cli("register", f"--src={d / 'src.bin'}", f"--tgt={d / 'tgt.bin'}",
                f"--checkpoint={checkpoint}", f"--gt={gt}", f"--init={init}",
                f"--output={out}", f"--transform_out={t_out}", f"--save_aligned={aligned}",
                *SMALL, *AS_GIVEN)
    assert r.returncode == 0, r.stderr
    assert "error vs ground truth: RTE" in r.stdout and "(success: RTE < 2 m" in r.stdout
    assert f"initial guess {init}:" in r.stdout and "kept for RANSAC" in r.stdout
    res = json.loads(out.read_text())
    T = np.array(res["transform"])
    assert res["success"] and res["within_success_bounds"] and res["ground_truth_file"] == str(gt)
    assert res["rte_m"] == rte(T, T_true) < 0.05 and res["rre_deg"] == rre_deg(T, T_true) < 1
    g = res["init"]
    assert g["file"] == str(init) and g["radius_m"] == 5.0 and g["transform"] == T_true.tolist()
    assert g["matches_kept"] == g["matches_total"] == res["putative_matches"] >= 3
    beside = tmp_path / "r_transform.txt"
    assert res["transform_file"] == str(beside) and res["aligned_file"] == str(aligned)
    for path in (beside, t_out):
        assert f"transform written: {path}" in r.stdout
        np.testing.assert_array_equal(np.loadtxt(path), T)
        assert len(path.read_text().splitlines()) == 4
    import open3d as o3d

    src = np.fromfile(d / "src.bin", np.float32).reshape(-1, 6)[:, :3].astype(np.float64)
    got = np.asarray(o3d.io.read_point_cloud(str(aligned)).points)
    np.testing.assert_allclose(got, src @ T[:3, :3].T + T[:3, 3], rtol=0, atol=1e-9)
    assert len(got) == 2048


def test_register_far_initial_guess_fails(checkpoint, clouds, tmp_path):
    """A guess 30 m from the truth: no putative match agrees with it, so RANSAC finds no model
    (exit 3, one line saying so); the outputs are still written."""
    d, t = clouds
    far = tmp_path / "far.txt"
    np.savetxt(far, _shift(t + np.array([30.0, 0, 0])))
    out = tmp_path / "r.json"
    r = run_cli("register", f"--src={d / 'src.bin'}", f"--tgt={d / 'tgt.bin'}",
                f"--checkpoint={checkpoint}", f"--init={far}", "--init_radius=4",
                f"--output={out}", *SMALL, *AS_GIVEN)
    assert r.returncode == FAILED, r.stderr
    assert r.stderr.startswith("registration failed: RANSAC found no model (0 inliers among 0 "
                               "matches)")
    assert "putative matches within 4 m of the initial guess)" in r.stderr
    assert "Traceback" not in r.stderr and len(r.stderr.strip().splitlines()) == 1
    res = json.loads(out.read_text())
    assert not res["success"] and res["init"]["matches_kept"] == 0
    assert res["init"]["matches_total"] == res["keypoints_src"] > 0
    np.testing.assert_array_equal(np.loadtxt(tmp_path / "r_transform.txt"), res["transform"])


def test_register_bad_transform_file_exit_2(clouds, tmp_path):
    """A --gt file that is not a transform: exit status 2 and one line naming the file and the
    problem, before any weights are loaded or clouds read."""
    d, _ = clouds
    bad = tmp_path / "gt.txt"
    bad.write_text("1 0 0\n0 1 0\n")
    r = run_cli("register", f"--src={d / 'src.bin'}", f"--tgt={d / 'tgt.bin'}", f"--gt={bad}")
    assert r.returncode == 2, r.stderr
    lines = r.stderr.strip().splitlines()
    assert len(lines) == 1 and "Traceback" not in r.stderr
    assert f"{bad}: 2 row(s) of 3 numbers (expected a 4x4 matrix" in lines[0]


ERROR_DRIVER = """
import json, sys
from absl import flags
import experiments.register as R
from featnet_jax.errors import UserError
out = []
for argv in json.loads(sys.argv[1]):
    flags.FLAGS.unparse_flags()
    flags.FLAGS(["register"] + argv)
    try:
        R.main(["register"])
        out.append([0, ""])
    except UserError as e:
        out.append([2, str(e)])
print("RESULT " + json.dumps(out))
"""


def test_register_bad_input(checkpoint, clouds, tmp_path):
    """Every user error is a UserError whose message names the file and the problem (main() of
    the CLI called with parsed flags, all cases in one process; run_main turns it into exit
    status 2, see test_register_failure_exit_code)."""
    d, _ = clouds
    tgt, ck = str(d / "tgt.bin"), f"--checkpoint={checkpoint}"
    bytes_ = tmp_path / "x.bin"            # 1,001 x 3 floats: 12,012 bytes fit 3 columns only
    np.zeros((1001, 3), np.float32).tofile(bytes_)
    nan = tmp_path / "nan.bin"
    np.full((500, 6), np.nan, np.float32).tofile(nan)
    empty = tmp_path / "empty.bin"
    empty.write_bytes(b"")
    bad_json = tmp_path / "bad.json"
    bad_json.write_text('{"pose": [1, 2, 3]}')
    cases = {
        "missing": ([f"--src={tmp_path / 'nope.bin'}", f"--tgt={tgt}", ck],
                    ["nope.bin", "no such file"]),
        "bytes": ([f"--src={bytes_}", f"--tgt={tgt}", "--cols=4", ck],
                  ["x.bin", "[3]", "--cols"]),
        "nan": ([f"--src={nan}", f"--tgt={tgt}", ck], ["nan.bin", "valid (finite) points"]),
        "empty": ([f"--src={empty}", f"--tgt={tgt}", ck], ["empty.bin", "empty"]),
        "checkpoint": ([f"--src={tgt}", f"--tgt={tgt}",
                        f"--checkpoint={tmp_path / 'none.msgpack'}"],
                       ["none.msgpack", "no such checkpoint"]),
        "noargs": ([ck], ["--src"]),
        "settings": ([f"--src={tgt}", f"--tgt={tgt}", "--ransac_threshold=-1", ck],
                     ["threshold"]),
        "gt_missing": ([f"--src={tgt}", f"--tgt={tgt}", f"--gt={tmp_path / 'gt.txt'}", ck],
                       ["gt.txt", "no such transform file"]),
        "init_json": ([f"--src={tgt}", f"--tgt={tgt}", f"--init={bad_json}", ck],
                      ["bad.json", 'no "transform" key']),
        "gt_demo": (["--demo", f"--gt={bad_json}", ck], ["--demo has its own ground truth"]),
        "radius": ([f"--src={tgt}", f"--tgt={tgt}", "--init_radius=3", ck], ["--init FILE"]),
        "aligned": ([f"--src={tgt}", f"--tgt={tgt}", "--save_aligned=out.las", ck],
                    ["out.las", "unknown point cloud extension '.las'"]),
    }
    r = subprocess.run([sys.executable, "-c", ERROR_DRIVER,
                        json.dumps([a for a, _ in cases.values()])], cwd=REPO,
                       capture_output=True, text=True, timeout=600,
                       env=dict(os.environ, JAX_PLATFORMS="cpu", **CACHE))
    assert r.returncode == 0, r.stderr
    res = json.loads(r.stdout.split("RESULT ")[-1])
    for (name, (_, expect)), (code, msg) in zip(cases.items(), res):
        assert code == 2, name
        for e in expect:
            assert e in msg, (name, msg)
    assert "removed 500 of 500 points with NaN/Inf" in r.stderr     # the warning


def test_register_example_pair(tmp_path):
    """The shipped weights register the real pair (all 16,384 points, 1,024 keypoints; ~20 s):
    the command succeeds and its transform is within the paper's success bounds of the ground
    truth (measured: RTE 0.09 m, RRE 0.37 deg, 142 inliers, 1,921 iterations)."""
    if not (EXAMPLE / "oxford_270.bin").is_file():
        pytest.skip(f"{EXAMPLE} not present (the real Oxford example pair)")
    out = tmp_path / "r.json"
    r = run_cli("register", f"--src={EXAMPLE / 'oxford_456.bin'}",
                f"--tgt={EXAMPLE / 'oxford_270.bin'}", f"--output={out}")
    assert r.returncode == 0, r.stderr
    res = json.loads(out.read_text())
    assert res["success"] and res["failure_reason"] is None
    assert res["keypoints_src"] > 3 and res["putative_matches"] == res["keypoints_src"]
    (_, _, T_gt), = get_dataset("example", EXAMPLE).test_pairs()   # maps 456 into 270
    T = np.array(res["transform"])
    assert is_success(rte(T, T_gt), rre_deg(T, T_gt)), (rte(T, T_gt), rre_deg(T, T_gt))
