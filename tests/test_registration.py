"""Matching, Kabsch and RANSAC against NumPy/SciPy references and exact properties."""
import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from featnet_jax.config import RansacConfig
from featnet_jax.features import Features
from featnet_jax.geometry import make_transform, rre_deg, rte
from featnet_jax.registration import (MIN_INLIERS, _fit_minimal, kabsch, match_descriptors,
                                      null_inliers, ransac, register_features,
                                      registration_null)


def _random_rigid(rng):
    R = Rotation.random(random_state=rng.integers(1 << 31)).as_matrix()
    return make_transform(R, rng.uniform(-10, 10, 3))


def _problem(rng, C=1024, outlier_ratio=0.7, extent=30.0, noise=0.0):
    """Correspondences with a known src->dst transform; outliers are uniform in the volume."""
    T = _random_rigid(rng)
    src = rng.uniform(-extent, extent, (C, 3))
    dst = src @ T[:3, :3].T + T[:3, 3] + rng.normal(scale=noise, size=(C, 3))
    outlier = np.zeros(C, bool)
    outlier[rng.permutation(C)[: int(round(outlier_ratio * C))]] = True
    dst[outlier] = rng.uniform(-extent, extent, (outlier.sum(), 3)) + T[:3, 3]
    return src.astype(np.float32), dst.astype(np.float32), T, ~outlier


def _rot_err_deg(T_est, T_gt):
    """Rotation error in degrees, well conditioned near 0 (geometry.rre_deg's arccos form
    cannot resolve below ~0.03 deg for float32 matrices)."""
    R = np.asarray(T_gt, np.float64)[:3, :3].T @ np.asarray(T_est, np.float64)[:3, :3]
    return float(np.degrees(Rotation.from_matrix(R).magnitude()))


def _numpy_kabsch(src, dst, w):
    w = w / w.sum()
    cs, cd = w @ src, w @ dst
    H = (src - cs).T @ ((dst - cd) * w[:, None])
    U, _, Vt = np.linalg.svd(H)
    d = np.sign(np.linalg.det(Vt.T @ U.T))
    R = Vt.T @ np.diag([1, 1, d]) @ U.T
    return R, cd - R @ cs


def _expected_iterations(w, cfg=RansacConfig()):
    n = math.ceil(math.log(1 - cfg.confidence) / math.log(1 - w ** 3))
    return min(max(n, cfg.min_iterations), cfg.max_iterations)


# ---------------------------------------------------------------------------------------------

def test_kabsch_matches_numpy_and_scipy():
    rng = np.random.default_rng(0)
    src = rng.normal(size=(40, 3)) * 5
    T = _random_rigid(rng)
    dst = src @ T[:3, :3].T + T[:3, 3] + rng.normal(scale=0.3, size=src.shape)
    w = rng.uniform(0, 2, 40)
    R, t = kabsch(jnp.asarray(src, jnp.float32), jnp.asarray(dst, jnp.float32), jnp.asarray(w))
    R_ref, t_ref = _numpy_kabsch(src, dst, w)
    np.testing.assert_allclose(np.asarray(R), R_ref, atol=1e-5)
    np.testing.assert_allclose(np.asarray(t), t_ref, atol=1e-4)
    # Independent reference: SciPy's weighted Wahba solution on the centred points.
    wn = w / w.sum()
    rot, _ = Rotation.align_vectors(dst - wn @ dst, src - wn @ src, weights=w)
    np.testing.assert_allclose(np.asarray(R), rot.as_matrix(), atol=1e-5)


def test_kabsch_fixes_reflection_and_zero_weights():
    rng = np.random.default_rng(1)
    src = rng.normal(size=(30, 3))
    dst = src * np.array([1.0, 1.0, -1.0])  # a mirror image: the unconstrained fit is a reflection
    R, t = kabsch(src, dst, None)
    assert np.linalg.det(np.asarray(R)) == pytest.approx(1.0, abs=1e-5)
    R_ref, _ = _numpy_kabsch(src, dst, np.ones(30))
    np.testing.assert_allclose(np.asarray(R), R_ref, atol=1e-5)
    R0, _ = kabsch(src, dst, jnp.zeros(30))
    np.testing.assert_allclose(np.asarray(R0), np.eye(3))


def test_minimal_fit_equals_kabsch_on_three_points():
    rng = np.random.default_rng(2)
    B = 64
    s = rng.normal(size=(B, 3, 3)) * 5
    Ts = [_random_rigid(rng) for _ in range(B)]
    d = np.stack([s[b] @ Ts[b][:3, :3].T + Ts[b][:3, 3] for b in range(B)])
    d += rng.normal(scale=0.1, size=d.shape)
    split = lambda a, i: tuple(jnp.asarray(a[:, i, k], jnp.float32) for k in range(3))
    R, t, deg = _fit_minimal(*(split(s, i) for i in range(3)), *(split(d, i) for i in range(3)))
    R = np.stack([np.asarray(r) for r in R], -1).reshape(B, 3, 3)
    t = np.stack([np.asarray(x) for x in t], -1)
    assert not np.asarray(deg).any()
    for b in range(B):
        R_ref, t_ref = _numpy_kabsch(s[b], d[b], np.ones(3))
        np.testing.assert_allclose(R[b], R_ref, atol=2e-4)
        np.testing.assert_allclose(t[b], t_ref, atol=2e-3)


def test_minimal_fit_flags_degenerate_samples():
    p = np.array([[0.0, 0, 0], [1, 0, 0], [2, 0, 0]])  # collinear
    q = np.array([[0.0, 0, 0], [0, 0, 0], [1, 1, 0]])  # repeated point
    good = np.array([[0.0, 0, 0], [1, 0, 0], [0, 1, 0]])
    pairs = [(p, good), (good, q), (good, good)]
    col = lambda i, k: jnp.asarray([a[i, k] for a, _ in pairs], jnp.float32)
    cold = lambda i, k: jnp.asarray([b[i, k] for _, b in pairs], jnp.float32)
    _, _, deg = _fit_minimal(*(tuple(col(i, k) for k in range(3)) for i in range(3)),
                             *(tuple(cold(i, k) for k in range(3)) for i in range(3)))
    assert np.asarray(deg).tolist() == [True, True, False]


def test_match_descriptors_matches_brute_force():
    rng = np.random.default_rng(3)
    d1 = rng.normal(size=(50, 8)).astype(np.float32)
    d2 = rng.normal(size=(70, 8)).astype(np.float32)
    mask2 = rng.random(70) < 0.6
    idx, sq = match_descriptors(d1, d2, mask2)
    D = ((d1[:, None] - d2[None]) ** 2).sum(-1)
    D[:, ~mask2] = np.inf
    np.testing.assert_array_equal(np.asarray(idx), D.argmin(1))
    np.testing.assert_allclose(np.asarray(sq), D.min(1), rtol=1e-4, atol=1e-4)
    idx_all, _ = match_descriptors(d1, d2)
    Dall = ((d1[:, None] - d2[None]) ** 2).sum(-1)
    np.testing.assert_array_equal(np.asarray(idx_all), Dall.argmin(1))


# ---------------------------------------------------------------------------------------------

def test_ransac_recovers_transform_with_70_percent_outliers():
    rng = np.random.default_rng(4)
    src, dst, T, inl = _problem(rng)
    res = ransac(src, dst, jax.random.key(0))
    assert bool(res.success)
    assert rte(np.asarray(res.transform), T) < 1e-3
    assert _rot_err_deg(res.transform, T) < 1e-2
    np.testing.assert_array_equal(np.asarray(res.inlier_mask), inl)
    assert int(res.num_inliers) == inl.sum()
    # Sequential adaptive count for w = 0.3 (the first all-inlier sample comes well before it).
    assert int(res.iterations) == _expected_iterations(inl.mean())


def test_ransac_refit_with_noisy_inliers():
    rng = np.random.default_rng(5)
    src, dst, T, _ = _problem(rng, C=1024, outlier_ratio=0.5, noise=0.05)
    res = ransac(src, dst, jax.random.key(1))
    assert bool(res.success)
    assert rte(np.asarray(res.transform), T) < 0.03
    assert rre_deg(np.asarray(res.transform), T) < 0.1


def test_ransac_fails_on_pure_outliers():
    rng = np.random.default_rng(6)
    C = 1024
    src = rng.uniform(-100, 100, (C, 3)).astype(np.float32)
    dst = rng.uniform(-100, 100, (C, 3)).astype(np.float32)
    res = ransac(src, dst, jax.random.key(2))
    assert not bool(res.success)
    assert int(res.num_inliers) < MIN_INLIERS
    assert int(res.iterations) == RansacConfig().max_iterations


#: A cap that keeps the chance-consensus tests quick (the null always runs to the cap).
_NULL_RANSAC = RansacConfig(max_iterations=2000)


def test_null_inliers_of_a_true_pairing_is_far_below_its_consensus():
    """Matches with a known transform (30 % inliers): re-paired at random they lose it."""
    src, dst, _, inl = _problem(np.random.default_rng(4), C=512)
    key = jax.random.key(0)
    real = int(ransac(src, dst, key, config=_NULL_RANSAC).num_inliers)
    null = int(null_inliers(src, dst, key, config=_NULL_RANSAC))
    assert real == inl.sum()
    assert MIN_INLIERS - 1 <= null and real / max(null, 1) > 10


def test_null_inliers_of_shuffled_matches_is_their_own_consensus():
    """Matches with no true pairing in a compact volume (chance consensus is high): the real
    count is itself chance, so its lift over the null is near 1."""
    rng = np.random.default_rng(7)
    src, dst, _, _ = _problem(rng, C=512, outlier_ratio=1.0, extent=2.0)
    key = jax.random.key(3)
    real = int(ransac(src, dst, key, config=_NULL_RANSAC).num_inliers)
    null = int(null_inliers(src, dst, key, config=_NULL_RANSAC))
    assert null > 30
    assert 0.8 < real / null < 1.25


def test_null_inliers_ignores_masked_rows_and_is_deterministic():
    src, dst, _, _ = _problem(np.random.default_rng(8), C=256, outlier_ratio=1.0, extent=4.0)
    mask = np.arange(256) % 3 != 0
    key = jax.random.key(5)
    a = int(null_inliers(src, dst, key, mask, _NULL_RANSAC))
    moved = np.where(mask[:, None], dst, 1e3).astype(np.float32)
    assert int(null_inliers(src, moved, key, mask, _NULL_RANSAC)) == a
    assert int(null_inliers(src, dst, key, mask, _NULL_RANSAC)) == a


def test_registration_null_uses_the_registration_matches():
    rng = np.random.default_rng(9)
    M, d = 64, 8
    desc = rng.normal(size=(M, d)).astype(np.float32)
    kp = rng.uniform(-4, 4, (M, 3)).astype(np.float32)
    mask = np.arange(M) < 50
    f = Features(kp, desc, np.zeros(M, np.float32), np.zeros(M, np.float32), mask, np.int32(50))
    key = jax.random.key(1)
    res = register_features(f, f, key, _NULL_RANSAC)
    expect = null_inliers(kp, kp[np.asarray(res.tgt_idx)], key, mask, _NULL_RANSAC)
    assert int(registration_null(f, f, res, key, _NULL_RANSAC)) == int(expect)


# Small configs shared by several tests (each distinct config/shape compiles once).
_SMALL = RansacConfig(batch_size=7, max_iterations=25)


@pytest.mark.parametrize("batch_size", [4, 7])
def test_ransac_iterations_follow_sequential_rule_across_batches(batch_size):
    rng = np.random.default_rng(7)
    src, dst, T, _ = _problem(rng, C=200, outlier_ratio=0.0)
    cfg = _SMALL.replace(batch_size=batch_size)
    res = ransac(src, dst, jax.random.key(3), config=cfg)
    assert int(res.iterations) == cfg.min_iterations  # w = 1 -> N = 0 -> at least 10
    assert rte(np.asarray(res.transform), T) < 1e-3
    src, dst, _, _ = _problem(rng, C=200, outlier_ratio=1.0, extent=100.0)
    assert int(ransac(src, dst, jax.random.key(3), config=cfg).iterations) == 25


def test_batched_ransac_equals_sequential_ransac():
    """Hypothesis i's sample depends only on (key, i); batching must not change the outcome:
    batch_size 1 is a plain sequential RANSAC with the adaptive stop after every hypothesis."""
    rng = np.random.default_rng(12)
    src, dst, _, _ = _problem(rng, C=1024, outlier_ratio=0.75, noise=0.4)  # counts vary
    seq = ransac(src, dst, jax.random.key(11), config=RansacConfig(batch_size=1))
    bat = ransac(src, dst, jax.random.key(11))
    assert int(seq.iterations) > RansacConfig().batch_size // 10  # a non-trivial adaptive stop
    for x, y in zip(seq, bat):
        np.testing.assert_array_equal(np.asarray(x), np.asarray(y))


def test_ransac_deterministic_for_a_key():
    rng = np.random.default_rng(8)
    src, dst, _, _ = _problem(rng, C=1024, outlier_ratio=0.8, noise=0.2)
    a = ransac(src, dst, jax.random.key(9))
    b = ransac(src, dst, jax.random.key(9))
    for x, y in zip(a, b):
        np.testing.assert_array_equal(np.asarray(x), np.asarray(y))


def test_ransac_ignores_masked_correspondences():
    rng = np.random.default_rng(9)
    C = 1024
    src = rng.uniform(-30, 30, (C, 3)).astype(np.float32)
    T1, T2 = _random_rigid(rng), _random_rigid(rng)
    use_t2 = np.arange(C) < 600  # the majority follows T2 but is masked out
    dst = np.where(use_t2[:, None], src @ T2[:3, :3].T + T2[:3, 3],
                   src @ T1[:3, :3].T + T1[:3, 3]).astype(np.float32)
    mask = ~use_t2
    res = ransac(src, dst, jax.random.key(4), mask=mask)
    assert bool(res.success) and rte(np.asarray(res.transform), T1) < 1e-3
    assert not np.asarray(res.inlier_mask)[use_t2].any()
    assert int(res.num_inliers) == mask.sum()
    # Fewer than 3 valid correspondences: no model.
    few = ransac(src, dst, jax.random.key(4), mask=np.arange(C) < 2)
    assert not bool(few.success) and int(few.iterations) == 0 and int(few.num_inliers) == 0
    np.testing.assert_array_equal(np.asarray(few.transform), np.eye(4))


def test_ransac_all_degenerate_is_failure():
    C = 200
    src = np.zeros((C, 3), np.float32)
    src[:, 0] = np.arange(C)  # all on a line
    res = ransac(src, src.copy(), jax.random.key(5), config=_SMALL)
    assert not bool(res.success)
    assert int(res.iterations) == _SMALL.max_iterations


def test_ransac_under_vmap_equals_single_calls():
    rng = np.random.default_rng(10)
    probs = [_problem(rng, C=1024, outlier_ratio=0.6, noise=0.05) for _ in range(2)]
    src = np.stack([p[0] for p in probs])
    dst = np.stack([p[1] for p in probs])
    keys = jax.random.split(jax.random.key(6), 2)
    batched = jax.vmap(lambda s, d, k: ransac(s, d, k))(src, dst, keys)
    for i in range(2):
        single = ransac(src[i], dst[i], keys[i])
        for x, y in zip(batched, single):
            np.testing.assert_allclose(np.asarray(x)[i], np.asarray(y), atol=1e-5)
        assert rte(np.asarray(single.transform), probs[i][2]) < 0.05


# ---------------------------------------------------------------------------------------------

def test_register_features_end_to_end():
    rng = np.random.default_rng(11)
    M, d = 128, 16
    T = _random_rigid(rng)
    kp_src = rng.uniform(-30, 30, (M, 3))
    perm = rng.permutation(M)  # target row perm[i] holds the image of source row i
    kp_tgt = np.empty_like(kp_src)
    kp_tgt[perm] = kp_src @ T[:3, :3].T + T[:3, 3]
    desc_src = rng.normal(size=(M, d))
    desc_src /= np.linalg.norm(desc_src, axis=1, keepdims=True)
    desc_tgt = np.empty_like(desc_src)
    desc_tgt[perm] = desc_src
    wrong = rng.random(M) < 0.5  # half the source descriptors are replaced: wrong matches
    desc_src[wrong] = rng.normal(size=(wrong.sum(), d))
    n_src, n_tgt = 100, 120  # trailing rows are padding
    mask_src, mask_tgt = np.arange(M) < n_src, np.arange(M) < n_tgt

    def feats(kp, desc, mask):
        desc = np.where(mask[:, None], desc, 0.0)
        return Features(jnp.asarray(kp, jnp.float32), jnp.asarray(desc, jnp.float32),
                        jnp.linspace(1.0, 0.0, M), jnp.zeros(M), jnp.asarray(mask),
                        jnp.int32(mask.sum()))

    res = register_features(feats(kp_src, desc_src, mask_src),
                            feats(kp_tgt, desc_tgt, mask_tgt), jax.random.key(7))
    assert bool(res.success)
    assert int(res.num_matches) == n_src
    assert rte(np.asarray(res.transform), T) < 1e-3
    assert _rot_err_deg(res.transform, T) < 1e-2
    np.testing.assert_array_equal(np.asarray(res.src_idx), np.arange(M))
    tgt_idx = np.asarray(res.tgt_idx)
    assert mask_tgt[tgt_idx].all()  # padded target rows are never matched
    good = mask_src & ~wrong & mask_tgt[perm]
    np.testing.assert_array_equal(tgt_idx[good], perm[good])
    assert int(res.num_inliers) >= good.sum()
