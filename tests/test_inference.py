"""detect_and_describe: NumPy/cKDTree references and exact properties, random weights."""
import jax
import jax.numpy as jnp
import numpy as np
import pytest
from scipy.spatial import cKDTree

from featnet_jax.config import MIN_KEYPOINTS, FeatNetConfig, inference_config
from featnet_jax.errors import PointCloudError, UserError
from featnet_jax.grouping import ball_query, group_points
from featnet_jax.inference import (CLOUD_STEPS_PER_OCTAVE, _detect_and_describe, bucket_size,
                                   cloud_bucket_size, describe_candidates, detect,
                                   detect_and_describe, keypoint_candidates, select_keypoints)
from featnet_jax.model import FeatNet
from featnet_jax.suppression import nms
from test_suppression import nms_reference

# beta = 0.5 (paper 0.01) so that the attention threshold really removes points here
CFG = FeatNetConfig(nsample=32, max_keypoints=96, chunk_size=512, beta=0.5)


def _cloud(seed, n=2000, extent=10.0):
    rng = np.random.default_rng(seed)
    p = rng.uniform(-extent, extent, (n, 3)).astype(np.float32)
    p[:, 2] *= 0.2
    return p


@pytest.fixture(scope="module")
def variables():
    net = FeatNet(CFG)
    x = jnp.asarray(_cloud(99, 31 * CFG.nsample).reshape(31, CFG.nsample, 3)) / 5.0

    @jax.jit
    def init(key, x):
        v = net.init(key, x, False)
        # non-trivial running statistics, so that folding BatchNorm into Dense is really tested
        _, upd = net.apply(v, x, True, mutable=["batch_stats"])
        return {"params": v["params"], "batch_stats": upd["batch_stats"]}

    return init(jax.random.PRNGKey(1), x)


@pytest.fixture(scope="module")
def cloud_and_features(variables):
    p = _cloud(0)
    return p, detect_and_describe(variables, p, config=CFG)


def test_detector_matches_model(variables, cloud_and_features):
    p, _ = cloud_and_features
    att, ori = detect(variables, p, config=CFG)
    idx, _ = ball_query(p, p, CFG.radius, CFG.nsample)
    ref_att, ref_ori = FeatNet(CFG).apply(variables, group_points(p, p, idx, CFG.radius), False,
                                          method=FeatNet.detect)
    np.testing.assert_allclose(att, ref_att, rtol=1e-4, atol=1e-5)
    dori = np.angle(np.exp(1j * (np.asarray(ori) - np.asarray(ref_ori))))
    assert np.abs(dori).max() < 1e-3


def test_features_properties(variables, cloud_and_features):
    p, f = cloud_and_features
    m, d = CFG.max_keypoints, CFG.descriptor_dim
    assert f.keypoints.shape == (m, 3) and f.descriptors.shape == (m, d)
    assert f.scores.shape == f.orientations.shape == f.mask.shape == (m,)
    nv = int(f.num_valid)
    assert 0 < nv <= m
    np.testing.assert_array_equal(f.mask, np.arange(m) < nv)
    valid = np.asarray(f.mask)
    norms = np.linalg.norm(f.descriptors, axis=1)
    np.testing.assert_allclose(norms[valid], 1.0, atol=1e-5)
    assert (norms[~valid] == 0).all() and (np.asarray(f.scores)[~valid] == 0).all()
    s = np.asarray(f.scores)[valid]
    assert (np.diff(s) <= 0).all()
    # keypoints are input points
    dist, _ = cKDTree(p).query(np.asarray(f.keypoints)[valid])
    assert (dist == 0).all()
    # NMS respected: no two valid keypoints closer than r_nms
    kp = np.asarray(f.keypoints)[valid]
    pair = cKDTree(kp).query_pairs(CFG.nms_radius)
    assert not pair


def test_matches_numpy_pipeline(variables, cloud_and_features):
    """Keypoints, scores, orientations and descriptors equal an independent NumPy pipeline."""
    p, f = cloud_and_features
    att, ori = (np.asarray(a) for a in detect(variables, p, config=CFG))
    keep = nms_reference(p, att, CFG.nms_radius, CFG.nms_neighbors)
    cand = np.flatnonzero(keep & (att >= CFG.beta * att.max()))
    assert (keep & (att < CFG.beta * att.max())).any()     # the threshold is exercised
    sel = cand[np.argsort(-att[cand], kind="stable")][:CFG.max_keypoints]
    nv = int(f.num_valid)
    assert nv == len(sel)
    np.testing.assert_array_equal(np.asarray(f.keypoints)[:nv], p[sel])
    np.testing.assert_allclose(np.asarray(f.scores)[:nv], att[sel], rtol=1e-6)
    np.testing.assert_allclose(np.asarray(f.orientations)[:nv], ori[sel], rtol=1e-6)
    idx, _ = ball_query(p, p[sel], CFG.radius, CFG.nsample)
    g = group_points(p, p[sel], idx, CFG.radius, angles=jnp.asarray(ori[sel]))
    desc = FeatNet(CFG).apply(variables, g, False, method=FeatNet.describe)
    np.testing.assert_allclose(np.asarray(f.descriptors)[:nv], desc, atol=2e-5)


def test_vmap_and_jit_equal_single_calls(variables, cloud_and_features):
    clouds = np.stack([cloud_and_features[0], _cloud(2)])
    # callable from other JAX code: under jit and vmap
    batched = jax.jit(jax.vmap(lambda v, q: detect_and_describe(v, q, config=CFG),
                               in_axes=(None, 0)))(variables, clouds)
    assert batched.descriptors.shape == (2, CFG.max_keypoints, CFG.descriptor_dim)
    for i in range(2):
        single = detect_and_describe(variables, clouds[i], config=CFG)
        np.testing.assert_array_equal(batched.num_valid[i], single.num_valid)
        np.testing.assert_array_equal(batched.keypoints[i], single.keypoints)
        np.testing.assert_allclose(batched.scores[i], single.scores, rtol=1e-5)
        np.testing.assert_allclose(batched.descriptors[i], single.descriptors, atol=1e-5)


def test_key_deterministic_and_changes_subsets(variables):
    cfg = CFG.replace(nsample=8)   # balls hold more than 8 points: the subset matters
    p = _cloud(4, 1000, extent=5.0)
    k1, k2 = jax.random.PRNGKey(0), jax.random.PRNGKey(1)
    a = detect_and_describe(variables, p, k1, cfg)
    b = detect_and_describe(variables, p, k1, cfg)
    c = detect_and_describe(variables, p, k2, cfg)
    for x, y in zip(a, b):
        np.testing.assert_array_equal(x, y)
    assert not np.array_equal(a.scores, c.scores)


def test_fewer_keypoints_than_m(variables):
    p = _cloud(5, 80, extent=1.0)              # 80 points (< M), NMS leaves only a few
    f = detect_and_describe(variables, p, config=CFG)
    m = CFG.max_keypoints
    nv = int(f.num_valid)
    assert 0 < nv < 80 and f.keypoints.shape == (m, 3)
    np.testing.assert_array_equal(f.mask, np.arange(m) < nv)
    assert (np.asarray(f.keypoints)[nv:] == 0).all()
    assert (np.asarray(f.descriptors)[nv:] == 0).all()


def test_bucket_size():
    sizes = np.arange(1, 20000)
    b = np.array([bucket_size(n) for n in sizes])
    assert (b >= sizes).all() and (b <= np.ceil(sizes * 1.125)).all()
    assert all(bucket_size(1 << k) == 1 << k for k in range(15))
    for k in range(4, 14):   # 8 shapes a doubling: 2^k + j 2^(k-3), j < 8, and 2^(k+1)
        assert set(b[(sizes >= 1 << k) & (sizes < 2 << k)]) == \
            {(1 << k) + j * (1 << (k - 3)) for j in range(9)}


def test_cloud_buckets_are_few():
    """Clouds are padded to 4 sizes a doubling (at most 25 % padding rows): a prepared cloud of
    any size below the 16,384-point cap lands on one of 4 shapes per octave, 33 from 64 points
    up (against 65 at bucket_size's 8), and the cap itself is kept."""
    assert CLOUD_STEPS_PER_OCTAVE == 4
    sizes = np.arange(64, 16385)
    b = np.array([cloud_bucket_size(n) for n in sizes])
    assert (b >= sizes).all() and (b <= np.ceil(sizes * 1.25)).all()
    assert cloud_bucket_size(16384) == 16384 and cloud_bucket_size(16383) == 16384
    assert len(set(b)) == 4 * 8 + 1 and len({bucket_size(n) for n in sizes}) == 8 * 8 + 1
    assert len(set(b[sizes >= 8192])) == 5       # 8192, 10240, 12288, 14336, 16384
    assert (b == np.array([bucket_size(n, 4) for n in sizes])).all()


@pytest.mark.parametrize("n, extent", [(1900, 10.0), (700, 3.0)])
def test_padding_to_a_bucket_leaves_the_result(variables, n, extent):
    """Padded to cloud_bucket_size (the default) = unpadded: same keypoints, descriptors,
    scores; and clouds of different sizes in one bucket share one compiled program."""
    p = _cloud(7, n, extent)
    assert cloud_bucket_size(n) > n
    a = detect_and_describe(variables, p, config=CFG, pad=False)
    b = detect_and_describe(variables, p, config=CFG)
    assert int(a.num_valid) == int(b.num_valid) > 0
    np.testing.assert_array_equal(a.mask, b.mask)
    np.testing.assert_array_equal(a.keypoints, b.keypoints)
    np.testing.assert_allclose(b.scores, a.scores, rtol=1e-5, atol=1e-6)
    np.testing.assert_allclose(b.orientations, a.orientations, atol=1e-4)
    np.testing.assert_allclose(b.descriptors, a.descriptors, atol=1e-5)
    compiled = _detect_and_describe._cache_size()
    for m in (n - 3, n + 1):
        assert cloud_bucket_size(m) == cloud_bucket_size(n)
        detect_and_describe(variables, _cloud(m, m, extent), config=CFG)
    assert _detect_and_describe._cache_size() == compiled


def test_candidates_then_selection_equals_detect_and_describe(variables):
    """keypoint_candidates + nms + select_keypoints + describe_candidates (the study of
    benchmarks/keypoint_budget.py) gives detect_and_describe's keypoints and descriptors, on a
    padded cloud; and NMS at a larger radius keeps a subset (what the study's cache relies on)."""
    p = _cloud(8, 1900)
    c = keypoint_candidates(variables, p, config=CFG)
    assert c.points.shape[0] == cloud_bucket_size(1900)
    assert np.isneginf(np.asarray(c.attention)[1900:]).all()
    keep = nms(c.centres, c.attention, CFG.nms_radius, CFG.nms_neighbors)
    rows, scores, mask = select_keypoints(c.attention, keep, CFG.beta, CFG.max_keypoints)
    angles, desc = describe_candidates(variables, c, rows, CFG)
    f = detect_and_describe(variables, p, config=CFG)
    np.testing.assert_array_equal(np.asarray(mask), np.asarray(f.mask))
    m = np.asarray(mask)
    np.testing.assert_array_equal(np.asarray(c.points)[np.asarray(rows)][m],
                                  np.asarray(f.keypoints)[m])
    np.testing.assert_allclose(np.asarray(desc)[m], np.asarray(f.descriptors)[m], atol=1e-5)
    np.testing.assert_allclose(np.asarray(angles)[m], np.asarray(f.orientations)[m], atol=1e-5)
    wide = np.asarray(nms(c.centres, c.attention, 2 * CFG.nms_radius, CFG.nms_neighbors))
    assert wide.sum() < np.asarray(keep).sum() and not (wide & ~np.asarray(keep)).any()


def test_bad_input_errors(variables):
    with pytest.raises(PointCloudError, match="30 points, fewer than the 64"):
        detect_and_describe(variables, _cloud(6, 30), config=CFG)
    with pytest.raises(PointCloudError, match=r"\(N, 3\)"):
        detect_and_describe(variables, np.zeros((100, 2), np.float32), config=CFG)
    bad = _cloud(7, 200)
    bad[[3, 9]] = np.nan
    with pytest.raises(PointCloudError, match="2 of 200 points are NaN or Inf"):
        detect_and_describe(variables, bad, config=CFG)


def _detector_samples_reference(idx, counts, num):
    out = np.empty((len(idx), num), np.int64)
    for i, (row, c) in enumerate(zip(idx, counts)):
        pos = [j * c // num if c > num else j for j in range(num)]
        out[i] = row[pos]
    return out


def test_detector_samples_spread_over_the_ball():
    from featnet_jax.inference import detector_samples
    rng = np.random.default_rng(3)
    counts = np.array([32, 31, 9, 1, 0, 17], np.int32)
    idx = np.stack([np.concatenate([rng.permutation(100)[:c], np.full(32 - c, -1 if c == 0
                                                                       else 7)])
                    for c in counts]).astype(np.int32)
    for num in (8, 16):
        ref = _detector_samples_reference(idx, counts, num)
        got = jax.jit(detector_samples, static_argnums=2)(idx, counts, num)
        np.testing.assert_array_equal(got, ref)
        # a full ball gives distinct samples from all over it, not only its first num
        row = set(np.asarray(got)[0].tolist())
        assert len(row) == num and row & set(idx[0, num:].tolist())
    batched = jax.vmap(detector_samples, in_axes=(0, 0, None))(idx[None], counts[None], 8)
    np.testing.assert_array_equal(batched[0], _detector_samples_reference(idx, counts, 8))
    assert detector_samples(idx, counts, 0) is idx


@pytest.mark.parametrize("num, stride", [(16, 1), (0, 2), (16, 3)])
def test_less_detector_work_matches_numpy_pipeline(variables, num, stride):
    """detector_nsample / detector_stride: the same pipeline as an independent NumPy one with
    the detector on every stride-th point and num evenly spread samples per ball."""
    cfg = CFG.replace(detector_nsample=num, detector_stride=stride)
    p = _cloud(0)
    f = detect_and_describe(variables, p, config=cfg, pad=False)
    pc = p - p.mean(axis=0)
    cand = np.arange(0, len(p), stride)
    idx, counts = (np.asarray(a) for a in ball_query(pc, pc[cand], CFG.radius, CFG.nsample))
    idx_d = _detector_samples_reference(idx, counts, num) if num else idx
    att, ori = (np.asarray(a) for a in FeatNet(CFG).apply(
        variables, group_points(pc, pc[cand], jnp.asarray(idx_d), CFG.radius), False,
        method=FeatNet.detect))
    keep = nms_reference(p[cand], att, CFG.nms_radius, CFG.nms_neighbors)
    sel = np.flatnonzero(keep & (att >= CFG.beta * att.max()))
    sel = sel[np.argsort(-att[sel], kind="stable")][:CFG.max_keypoints]
    nv = int(f.num_valid)
    assert nv == len(sel)
    np.testing.assert_array_equal(np.asarray(f.keypoints)[:nv], p[cand[sel]])
    np.testing.assert_allclose(np.asarray(f.scores)[:nv], att[sel], rtol=1e-4, atol=1e-6)
    # the descriptor still sees every sample of the keypoint's ball
    g = group_points(pc, pc[cand[sel]], jnp.asarray(idx[sel]), CFG.radius,
                     angles=jnp.asarray(np.asarray(f.orientations)[:nv]))
    desc = FeatNet(CFG).apply(variables, g, False, method=FeatNet.describe)
    np.testing.assert_allclose(np.asarray(f.descriptors)[:nv], desc, atol=2e-5)


def test_detector_work_settings_checked():
    with pytest.raises(ValueError, match="detector_nsample"):
        CFG.replace(detector_nsample=CFG.nsample + 1)
    with pytest.raises(ValueError, match="detector_stride"):
        CFG.replace(detector_stride=0)


def test_detector_work_flags_out_of_range_are_user_errors():
    """``--detector_nsample`` / ``--detector_stride`` reach the config through inference_config,
    which names the bad setting instead of raising from deep inside."""
    from featnet_jax.config import inference_config
    from featnet_jax.errors import UserError
    for kw in ({"detector_stride": 0}, {"detector_nsample": CFG.nsample + 1},
               {"detector_nsample": -1}):
        with pytest.raises(UserError, match="detector_"):
            inference_config(CFG, **kw)
    assert inference_config(CFG, detector_stride=2).detector_stride == 2


@pytest.mark.parametrize("kw", [dict(nms_radius=0.0), dict(nms_radius=-0.3),
                                dict(nms_radius=float("nan")), dict(nms_radius=float("inf")),
                                dict(beta=-0.1), dict(beta=float("nan")),
                                dict(radius=0.0), dict(radius=float("nan")),
                                dict(max_keypoints=MIN_KEYPOINTS - 1)])
def test_inference_settings_out_of_range_are_user_errors(kw):
    """--nms_radius / --beta / --max_keypoints out of range (NaN included) name the setting,
    before anything reaches the detector or the trust rule's choice of budget."""
    with pytest.raises(UserError, match=r"invalid inference settings .*" + next(iter(kw))):
        inference_config(CFG, **kw)
    assert inference_config(CFG, nms_radius=0.3, beta=0.0).nms_radius == 0.3
    assert inference_config(CFG, radius=4.0).radius == 4.0       # --cluster_radius
    assert inference_config(CFG).radius == CFG.radius             # None keeps the config's
