"""featnet_jax.pipeline (register two clouds end to end) in-process, with what it uses: cloud
loading and feature files (featnet_jax.io), the example dataset behind the registry, and the
command line's imports (no simulator unless --demo). The preparation of a cloud alone:
tests/test_preparation.py; ICP alone: tests/test_refinement.py; the trust rule alone: tests/test_verification.py."""
from __future__ import annotations

import json
import subprocess
import sys

import numpy as np
import pytest

from _cli import EXAMPLE, REPO, random_variables
from _street import street_pair

from featnet_jax import pipeline
from featnet_jax.acceptance import (ACCEPT_STATISTIC, ACCEPT_THRESHOLD, STATISTICS,
                                    TRUST_STATISTICS, Evidence, calibrated_radius,
                                    rejection_reason)
from featnet_jax.config import RansacConfig
from featnet_jax.datasets import DATASETS, ExampleDataset, get_dataset
from featnet_jax.errors import DatasetError
from featnet_jax.geometry import rre_deg, rte
from featnet_jax.features import Features
from featnet_jax.io import features_array, load_cloud, save_features
from featnet_jax.preparation import Preparation
from featnet_jax.registration import RegistrationResult
from featnet_jax.verification import Verification

SHIFT = np.array([4.0, -3.0, 0.5], np.float32)
RANSAC = RansacConfig(max_iterations=1000)
#: the clouds as given (no VoxelGrid): keypoints are points of the input, shifts stay exact
AS_GIVEN = Preparation(voxel_size=0.0)
#: Points of the test clouds, and of their downsampled copies: both pad to 2,048 points, so
#: that one compiled program serves every test
POINTS, DOWNSAMPLED = 2000, 1990


@pytest.fixture(scope="module")
def model():
    variables, config = random_variables()
    return variables, config.replace(max_keypoints=64)


@pytest.fixture(scope="module")
def pair():
    """A 2,000-point street cloud and its copy shifted by SHIFT: without rotation every cluster
    is the same, so registration must recover the shift."""
    c, _, _ = street_pair(3)
    src = np.ascontiguousarray(c[np.linalg.norm(c, axis=1) < 12.0][:POINTS])
    assert len(src) == POINTS
    return src, src + SHIFT


def test_register_recovers_a_shift_with_icp(model, pair):
    variables, config = model
    src, tgt = pair
    r = pipeline.register(src, tgt, variables, config, RANSAC, seed=0, icp=True,
                          preparation=AS_GIVEN)
    assert r.success and r.failure is None and r.icp is not None
    np.testing.assert_allclose(r.transform[:3, 3], SHIFT, atol=0.05)
    np.testing.assert_allclose(r.transform[:3, :3], np.eye(3), atol=0.01)
    assert r.transform.dtype == np.float64
    if r.icp.kept:
        np.testing.assert_array_equal(r.icp.icp.transform, r.transform)
    assert r.icp.icp.fitness >= r.icp.ransac.fitness or not r.icp.kept
    assert r.keypoints_src <= 64 and r.num_matches == r.keypoints_src
    assert len(r.matches.src) == len(r.matches.tgt) == len(r.matches.inliers) == r.num_matches
    assert r.num_inliers >= 3 and r.matches.inliers.sum() >= 3
    d = r.to_dict()
    assert list(d) == ["success", "failure_reason", "transform", "keypoints_src",
                       "keypoints_tgt", "putative_matches", "num_inliers", "inlier_ratio",
                       "ransac_iterations", "ransac_hit_cap", "ransac_threshold",
                       "null_inliers", "inlier_excess", "preparation",
                       "config", "ransac", "icp", "trust", "timing_s"]
    assert d["inlier_excess"] == r.num_inliers - r.null_inliers == r.evidence.inlier_excess
    both_viewpoints = None not in d["trust"]["viewpoints"]   # the free-space check ran
    assert set(d["timing_s"]) == {"prepare", "features_src", "features_tgt", "ransac", "null",
                                  "distinct_mode", "dense_check"} | (
                                      {"free_space"} if both_viewpoints else set())
    assert (d["trust"]["checks"]["free_space_icp"] is not None) == both_viewpoints
    assert d["trust"]["answer"] == ("icp" if r.icp.kept else "ransac")
    assert set(d["trust"]["statistics"]) == set(TRUST_STATISTICS)
    assert d["trust"]["rule_nms_radius"] == calibrated_radius(d["config"]["nms_radius"])
    assert d["ransac"]["transform"] == r.transform_ransac.tolist()
    assert set(d["ransac"]) == {"transform", "fitness", "inlier_rmse"}
    assert set(d["icp"]) == {"transform", "fitness", "inlier_rmse", "kept", "reason"}
    json.dumps(d)                                          # JSON-able as it is


def test_register_downsamples_with_its_seed(model, pair):
    """num_points: both clouds downsampled by one generator of ``seed``, source first."""
    variables, config = model
    src, tgt = pair
    r = pipeline.register(src, tgt, variables, config, RANSAC, seed=7,
                          preparation=Preparation(voxel_size=0, num_points=DOWNSAMPLED))
    rng = np.random.default_rng(7)
    np.testing.assert_array_equal(r.points_src, src[rng.permutation(len(src))[:DOWNSAMPLED]])
    np.testing.assert_array_equal(r.points_tgt, tgt[rng.permutation(len(tgt))[:DOWNSAMPLED]])
    assert dict(r.src.steps) == {"input": POINTS, "random_subset": DOWNSAMPLED}
    assert "icp" not in r.to_dict() and r.icp is None
    np.testing.assert_array_equal(r.transform, r.transform_ransac)


@pytest.mark.parametrize("icp", [False, True])
def test_georeferenced_offset_gives_the_same_transform(model, pair, icp):
    """1e6 m added to x (and 2e5 to y) of both clouds, float64: mapped back to the unshifted
    frame, the transform equals the one without the offset (mm, 0.01 deg), RANSAC and ICP."""
    variables, config = model
    src, tgt = pair
    offset = np.array([1e6, 2e5, 0.0])
    r0 = pipeline.register(src.astype(np.float64), tgt.astype(np.float64), variables, config,
                           RANSAC, icp=icp)
    r1 = pipeline.register(src + offset, tgt + offset, variables, config, RANSAC, icp=icp)
    assert r0.success and r1.success
    np.testing.assert_array_equal(r1.src.origin, offset)
    S = np.eye(4)
    S[:3, 3] = offset
    back = np.linalg.inv(S) @ r1.transform @ S
    assert rte(back, r0.transform) < 3e-3 and rre_deg(back, r0.transform) < 0.01
    np.testing.assert_allclose(r0.transform[:3, 3], SHIFT, atol=0.1)


def test_register_with_an_initial_guess(model, pair):
    """``init`` (caller's frames, here georeferenced: 1e6 m offset, so the guess is converted
    into the local frames): the true transform keeps every match and registers as without it;
    a guess 30 m off keeps none, and RANSAC finds no model, saying why."""
    variables, config = model
    src, tgt = pair
    offset = np.array([1e6, 2e5, 0.0])
    T_true = np.eye(4)
    T_true[:3, 3] = SHIFT
    r = pipeline.register(src + offset, tgt + offset, variables, config, RANSAC,
                          preparation=AS_GIVEN, init=T_true)
    assert r.success, r.failure
    assert r.init.kept == r.init.total == r.num_matches == r.keypoints_src
    S = np.eye(4)
    S[:3, 3] = offset                # at 1e6 m, float32's rotation residue moves t: compare at 0
    np.testing.assert_allclose((np.linalg.inv(S) @ r.transform @ S)[:3, 3], SHIFT, atol=0.05)
    d = r.to_dict()
    assert d["init"] == {"transform": T_true.tolist(), "radius_m": pipeline.INIT_RADIUS,
                         "matches_kept": r.init.kept, "matches_total": r.init.total}
    far = T_true.copy()
    far[0, 3] += 30.0
    r = pipeline.register(src, tgt, variables, config, RANSAC, preparation=AS_GIVEN, init=far)
    assert not r.success and r.init.kept == 0 and r.num_matches == 0
    assert r.keypoints_src == r.init.total > 0                  # the keypoints are all there
    assert r.failure.startswith("RANSAC found no model (0 inliers among 0 matches)")
    assert r.failure.endswith(f"(0 of {r.init.total} putative matches within 5 m of the "
                              "initial guess)")
    assert len(r.matches.src) == 0
    with pytest.raises(ValueError, match="init_radius"):
        pipeline.register(src, tgt, variables, config, RANSAC, init=far, init_radius=0.0)


def _verification(shift_m: float, fitness_icp: float) -> Verification:
    T_icp = np.eye(4)
    T_icp[0, 3] = shift_m
    return Verification(second_inliers=5, second_transform=np.eye(4), inlier_spread=5.0,
                        keypoint_spread=8.0,
                        fitness_ransac=0.7, fitness_icp=fitness_icp, rmse_ransac=0.3,
                        rmse_icp=0.1, icp_transform=T_icp, icp_shift_m=shift_m,
                        icp_shift_deg=0.0, icp_inliers=30, timing_s={})


def test_decide_answers_with_the_better_fit_and_judges_it():
    """``--icp``: ICP's transform is the answer when it fits the dense clouds better, however
    far it moved (no fixed limit; the trust rule judges it with ICP's own keypoint support);
    without ``--icp`` RANSAC's transform is the answer and ICP's move is evidence."""
    v = _verification(3.0, 0.96)
    T_r = np.eye(4)
    T, outcome, trust = pipeline.decide(v, 27, 800, 5, T_r, icp=True)
    assert outcome.kept and trust.answer == "icp" and trust.num_inliers == 30
    np.testing.assert_array_equal(T, v.icp_transform)
    assert "ICP's transform kept" in outcome.reason and "3.00 m" in outcome.reason
    T, outcome, trust = pipeline.decide(v, 27, 800, 5, T_r, icp=False)
    assert outcome is None and trust.answer == "ransac" and trust.num_inliers == 27
    np.testing.assert_array_equal(T, T_r)
    T, outcome, trust = pipeline.decide(_verification(0.1, 0.6), 27, 800, 5, T_r, icp=True)
    assert not outcome.kept and trust.answer == "ransac" and "below RANSAC's" in outcome.reason


def test_untrusted_evidence_is_a_failure():
    """Few inliers at the iteration cap (as two clouds of different places give): rejected by
    the calibrated rule, with the evidence in the message."""
    ev = Evidence(6, 1024, 10_000, 10_000, 5)
    assert ev.hit_cap and ev.inlier_ratio == 6 / 1024
    assert ev.inlier_excess == 1 and ev.inlier_lift == 6 / 5
    msg = rejection_reason(ev)
    assert msg.startswith("registration not trusted: 6 RANSAC inliers among 1024 matches")
    assert ACCEPT_STATISTIC in msg and "at the iteration cap" in msg and "5 by chance" in msg
    strong = Evidence(300, 1024, 200, 10_000, 5)
    assert rejection_reason(strong) is None
    assert strong.statistic(ACCEPT_STATISTIC) >= ACCEPT_THRESHOLD > ev.statistic(ACCEPT_STATISTIC)
    # Chance consensus as high as the inliers (a dense, compact pair): not trusted either.
    assert rejection_reason(Evidence(300, 1024, 10_000, 10_000, 300)) is not None
    assert Evidence(3, 8, 10, 10, 0).inlier_lift == 3.0
    assert set(STATISTICS) >= {ACCEPT_STATISTIC, "inlier_excess", "inlier_lift"}


def _features(num_valid: int) -> Features:
    m = np.arange(8) < num_valid
    return Features(np.zeros((8, 3), np.float32), np.zeros((8, 4), np.float32),
                    np.zeros(8, np.float32), np.zeros(8, np.float32), m, np.int32(num_valid))


def _result(success: bool, inliers: int = 2, matches: int = 8) -> RegistrationResult:
    return RegistrationResult(np.eye(4, dtype=np.float32), np.int32(inliers), np.int32(10),
                              np.bool_(success), np.int32(matches), np.arange(8),
                              np.zeros(8, int))


def test_registration_failure_messages():
    strong = _result(True, 900, 1000)
    assert pipeline.registration_failure(_features(8), _features(8), strong, 4) is None
    msg = pipeline.registration_failure(_features(8), _features(8), _result(True, 4, 1000), 4)
    assert msg.startswith("registration not trusted: 4 RANSAC inliers among 1000 matches")
    msg = pipeline.registration_failure(_features(8), _features(8), strong, 900)
    assert msg.startswith("registration not trusted: 900 RANSAC inliers")
    msg = pipeline.registration_failure(_features(2), _features(8), _result(True), 0)
    assert msg.startswith("too few keypoints (source 2, target 8")
    msg = pipeline.registration_failure(_features(8), _features(8), _result(False), 0)
    assert msg.startswith("RANSAC found no model (2 inliers among 8 matches)")


def test_load_cloud_and_feature_files(tmp_path, pair):
    src, _ = pair
    path = tmp_path / "a.bin"
    np.c_[src, np.zeros_like(src)].astype(np.float32).tofile(path)
    pts = load_cloud(path, min_points=64)
    assert pts.dtype == np.float32 and pts.flags.c_contiguous
    np.testing.assert_array_equal(pts, src)
    f = _features(3)._replace(keypoints=np.arange(24, dtype=np.float32).reshape(8, 3))
    rows = features_array(f)
    assert rows.shape == (3, 7) and rows.dtype == np.float32
    np.testing.assert_array_equal(rows[:, :3], f.keypoints[:3])
    paths = save_features(tmp_path / "feat", [f, f], ["x/scan.bin", "y/scan.ply"])
    assert [p.split("/")[-1] for p in paths] == ["scan_0.bin", "scan_1.bin"]    # stems clash
    np.testing.assert_array_equal(np.fromfile(paths[1], np.float32).reshape(-1, 7), rows)


def test_example_dataset_is_registered(tmp_path):
    assert DATASETS["example"] is ExampleDataset
    with pytest.raises(DatasetError, match="oxford_270.bin: missing file"):
        get_dataset("example", tmp_path)
    if not (EXAMPLE / "oxford_270.bin").is_file():
        pytest.skip(f"{EXAMPLE} not present (the real Oxford example pair)")
    ds = get_dataset("example", EXAMPLE)
    (i1, i2, T), = ds.test_pairs()
    assert (i1, i2) == (270, 456) and ds.load_test_cloud(i2).shape[1] == 6
    np.testing.assert_allclose(T[:3, :3] @ T[:3, :3].T, np.eye(3), atol=1e-9)


def test_register_command_imports_no_simulator():
    """``register`` without --demo needs no simulator: importing the command and running its
    imports of a plain registration leaves featnet_jax.sim unimported."""
    code = ("import sys, experiments.register, featnet_jax.pipeline\n"
            "print(sorted(m for m in sys.modules if m.startswith('featnet_jax.sim')))")
    r = subprocess.run([sys.executable, "-c", code], cwd=REPO, capture_output=True, text=True,
                       timeout=300)
    assert r.returncode == 0, r.stderr
    assert r.stdout.strip() == "[]"
