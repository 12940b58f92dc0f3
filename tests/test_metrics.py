"""Metrics (precision curve, ROC, registration aggregation), baselines and plots."""
from __future__ import annotations

import numpy as np
import pytest
from scipy.spatial import cKDTree

from featnet_jax.evaluation import baselines as B
from featnet_jax.evaluation import metrics as M
from featnet_jax.evaluation import plots
from featnet_jax.geometry import make_transform, rotation_z, transform_points


def _rand_T(rng):
    return make_transform(rotation_z(rng.uniform(0, 2 * np.pi)), rng.normal(size=3) * 3)


def test_nearest_descriptor_matches_brute_force():
    rng = np.random.default_rng(0)
    a, b = rng.normal(size=(50, 8)), rng.normal(size=(70, 8))
    ref = np.argmin(((a[:, None] - b[None]) ** 2).sum(-1), axis=1)
    np.testing.assert_array_equal(M.nearest_descriptor(a, b, chunk_size=7), ref)


def test_overlap_mask_brute_force():
    rng = np.random.default_rng(1)
    T = _rand_T(rng)
    kp1 = rng.uniform(-5, 5, size=(100, 3))
    p2 = rng.uniform(-5, 5, size=(300, 3))
    warped = transform_points(T, p2)
    d = np.sqrt(((kp1[:, None] - warped[None]) ** 2).sum(-1)).min(1)
    np.testing.assert_array_equal(M.overlap_mask(kp1, p2, T, 0.75), d <= 0.75)


def test_precision_perfect_descriptors_and_shuffled():
    """Identical descriptors at ground-truth-corresponding keypoints give precision 1 at any x > 0;
    the overlap test excludes the keypoints of cloud 1 that cloud 2 cannot see."""
    rng = np.random.default_rng(2)
    T = _rand_T(rng)                       # maps cloud 2 into cloud 1
    kp1 = rng.uniform(-10, 10, size=(60, 3))
    kp2 = transform_points(np.linalg.inv(T), kp1)
    desc = rng.normal(size=(60, 16))
    far = kp1 + np.array([100.0, 0, 0])    # 10 extra keypoints of cloud 1 outside the overlap
    kp1_all = np.concatenate([kp1, far[:10]])
    desc1 = np.concatenate([desc, rng.normal(size=(10, 16))])
    n, correct = M.keypoint_precision(kp1_all, desc1, kp2, desc, kp2, T)
    assert n == 60
    assert correct[0] == 0                     # strict '<' at x = 0
    assert np.all(correct[1:] == 60)
    # Shuffle cloud 2's descriptors: precision falls to the chance level of the NumPy reference.
    perm = rng.permutation(60)
    errors = M.match_errors(kp1, desc, kp2, desc[perm], T)
    j = np.argmin(((desc[:, None] - desc[perm][None]) ** 2).sum(-1), axis=1)
    ref = np.linalg.norm(kp1 - transform_points(T, kp2[j]), axis=1)
    np.testing.assert_allclose(errors, ref, atol=1e-9)
    curve = M.precision_curve(errors, np.ones(60, bool))
    np.testing.assert_allclose(curve, [(ref < x).mean() for x in M.DEFAULT_THRESHOLDS])


def test_roc_curve_against_thresholds():
    rng = np.random.default_rng(3)
    d = np.round(rng.uniform(size=200), 2)    # ties on purpose
    lab = rng.uniform(size=200) < 0.5
    fpr, tpr = M.roc_curve(d, lab)
    assert fpr[0] == 0 and tpr[0] == 0 and fpr[-1] == 1 and tpr[-1] == 1
    for t, f, p in zip(np.unique(d), fpr[1:], tpr[1:]):
        assert p == pytest.approx(np.mean(d[lab] <= t))
        assert f == pytest.approx(np.mean(d[~lab] <= t))


def test_aggregate_registration():
    recs = [
        dict(rte=0.5, rre=1.0, success=True, iterations=100, time_per_cloud_s=1.0,
             n_overlap=10, correct=np.arange(len(M.DEFAULT_THRESHOLDS)) % 11),
        dict(rte=1.5, rre=3.0, success=True, iterations=300, time_per_cloud_s=3.0,
             n_overlap=0, correct=np.zeros(len(M.DEFAULT_THRESHOLDS))),
        dict(rte=9.0, rre=30.0, success=False, iterations=10000, time_per_cloud_s=2.0,
             n_overlap=30, correct=np.full(len(M.DEFAULT_THRESHOLDS), 3)),
    ]
    r = M.aggregate_registration(recs)
    assert r["num_pairs"] == 3 and r["num_success"] == 2
    assert r["success_rate"] == pytest.approx(2 / 3)
    assert r["rte_mean"] == pytest.approx(1.0) and r["rte_std"] == pytest.approx(0.5)
    assert r["rre_mean"] == pytest.approx(2.0) and r["rre_std"] == pytest.approx(1.0)
    assert r["rte_mean_all"] == pytest.approx(11 / 3)
    assert r["avg_iterations"] == pytest.approx(10400 / 3)
    assert r["time_per_cloud_s"] == pytest.approx(2.0)
    i1 = M.threshold_index(M.DEFAULT_THRESHOLDS, 1.0)
    assert r["precision_1m"] == pytest.approx((i1 % 11 + 3) / 40)
    md = M.results_markdown({"ours": r}, "t")
    assert "arccos" in md and "| 66.67 % [21-94] |" in md          # Wilson 95 %, 2 of 3
    assert M.is_success(1.99, 4.99) and not M.is_success(2.0, 1.0) and not M.is_success(1, 5)


def test_random_sphere_cover_set_properties():
    rng = np.random.default_rng(4)
    pts = rng.uniform(-5, 5, size=(2000, 3))
    idx = B.random_sphere_cover_set(pts, 1.0, np.random.default_rng(0))
    kept = pts[idx]
    d, _ = cKDTree(kept).query(pts)
    assert d.max() <= 1.0 + 1e-9                       # a cover
    dk, _ = cKDTree(kept).query(kept, k=2)
    assert dk[:, 1].min() > 1.0                        # kept points are > r apart
    np.testing.assert_array_equal(idx, B.random_sphere_cover_set(pts, 1.0,
                                                                 np.random.default_rng(0)))
    assert len(B.random_sphere_cover_set(pts, 1.0, np.random.default_rng(0), max_points=5)) == 5
    rs = B.random_sampling(pts, 100, np.random.default_rng(0))
    assert len(np.unique(rs)) == 100


def _planes(rng, n=1500):
    """A ground plane, two walls and a box, seen from the origin 1.5 m above the ground (so that
    normals oriented towards the origin are well defined): a shape with corners for ISS."""
    g = rng.uniform(-6, 6, size=(n, 2))
    a = np.c_[g, np.full(n, -1.5)]
    b = np.c_[g[:, 0], np.full(n, -6.0), np.abs(g[:, 1]) / 2 - 1.5]
    c = np.c_[np.full(n, -6.0), g[:, 1], np.abs(g[:, 0]) / 2 - 1.5]
    box = rng.uniform(0, 1, size=(n // 2, 3)) * [1.5, 1.5, 1.5] + [2, 2, -1.5]
    return np.concatenate([a, b, c, box]).astype(np.float32)


def test_iss_fpfh_rotation_invariant():
    """ISS + FPFH are features of the geometry: rotating the cloud about z (with its origin) leaves
    the FPFH of corresponding keypoints (nearly) unchanged and they match each other."""
    rng = np.random.default_rng(5)
    pts = _planes(rng)
    idx = B.iss_keypoints(pts, np.random.default_rng(0), 200)
    assert 0 < len(idx) <= 200 and np.all(idx < len(pts))
    R = make_transform(rotation_z(1.0), np.zeros(3))
    rot = transform_points(R, pts.astype(np.float64)).astype(np.float32)
    d0 = B.fpfh_descriptors(pts, idx)
    d1 = B.fpfh_descriptors(rot, idx)
    assert d0.shape == (len(idx), 33)
    np.testing.assert_allclose(d0, d1, atol=1.0)       # histogram bins sum to 100 per block
    f = B.compute_features("iss_fpfh", pts, config=B.FeatNetConfig(max_keypoints=64))
    assert f.keypoints.shape == (64, 3) and int(f.num_valid) == f.mask.sum() <= 64


def test_plots_write_files(tmp_path):
    rng = np.random.default_rng(6)
    p = rng.uniform(-5, 5, size=(500, 3))
    T = _rand_T(rng)
    out = [
        plots.plot_precision_curves(M.DEFAULT_THRESHOLDS,
                                    {"a": np.linspace(0, 0.5, 41)}, tmp_path / "p.png"),
        plots.plot_roc({"a": M.roc_curve(rng.uniform(size=50), np.arange(50) % 2 == 0)},
                       tmp_path / "r.png", {"a": 0.4}),
        plots.plot_registration(p, transform_points(T, p), T, tmp_path / "g.png",
                                p[:20], transform_points(T, p[:20]), np.arange(20) < 15),
        plots.plot_attention(p, rng.uniform(size=500), tmp_path / "a.png", p[:10]),
    ]
    for f in out:
        with open(f, "rb") as fh:
            assert fh.read(8) == b"\x89PNG\r\n\x1a\n"


def test_describe_at_equals_detect_and_describe():
    """Our descriptor at given keypoints (used by rs/rscs/iss + ours) is the descriptor that
    detect_and_describe computes at its own keypoints, with the same orientation."""
    import jax
    import jax.numpy as jnp

    from featnet_jax.config import FeatNetConfig
    from featnet_jax.inference import detect_and_describe
    from featnet_jax.model import FeatNet

    cfg = FeatNetConfig(nsample=16, max_keypoints=24, chunk_size=256)
    v = FeatNet(cfg).init(jax.random.PRNGKey(1), jnp.zeros((1, 4, cfg.nsample, 3)), False)
    pts = _planes(np.random.default_rng(7), n=200)
    f = detect_and_describe(v, jnp.asarray(pts), config=cfg)
    m = np.asarray(f.mask)
    g = B.describe_at(v, pts, np.asarray(f.keypoints)[m], None, cfg)
    k = int(m.sum())
    assert k >= 3 and int(g.num_valid) == k
    np.testing.assert_allclose(g.descriptors[:k], np.asarray(f.descriptors)[m], atol=2e-3)
    np.testing.assert_allclose(g.scores[:k], np.asarray(f.scores)[m], rtol=1e-3, atol=1e-5)
    assert np.all(g.descriptors[k:] == 0) and not g.mask[k:].any()
