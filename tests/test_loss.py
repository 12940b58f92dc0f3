"""Losses against NumPy references; zero / positive cases; jit, vmap and finite gradients."""
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from featnet_jax.loss import alignment_triplet_loss, matchability_loss, pose_contrastive_loss


def _unit(x):
    return (x / np.linalg.norm(x, axis=-1, keepdims=True)).astype(np.float32)


def _desc(seed, shape=(3, 10, 8)):
    return _unit(np.random.default_rng(seed).normal(size=shape))


def triplet_reference(a, p, n, att, margin):
    def dist(x, y, w):
        d2 = ((x[:, None, :] - y[None, :, :]) ** 2).sum(-1).min(1)
        w = np.full(len(x), 1.0 / len(x)) if w is None else w / w.sum()
        return (w * d2).sum()
    losses, dps, dns = [], [], []
    for b in range(len(a)):
        w = None if att is None else att[b]
        dp, dn = dist(a[b], p[b], w), dist(a[b], n[b], w)
        losses.append(max(0.0, dp - dn + margin))
        dps.append(dp)
        dns.append(dn)
    return np.mean(losses), np.mean(dps), np.mean(dns)


@pytest.mark.parametrize("with_att", [False, True])
def test_triplet_matches_reference(with_att):
    a, p, n = _desc(0), _desc(1), _desc(2)
    att = np.random.default_rng(3).uniform(0.1, 2, (3, 10)).astype(np.float32) if with_att \
        else None
    for margin in (0.2, 5.0):
        loss, aux = jax.jit(alignment_triplet_loss, static_argnums=4)(a, p, n, att, margin)
        rl, rdp, rdn = triplet_reference(a, p, n, att, margin)
        np.testing.assert_allclose(loss, rl, rtol=1e-5, atol=1e-6)
        np.testing.assert_allclose(aux["d_pos"], rdp, rtol=1e-5)
        np.testing.assert_allclose(aux["d_neg"], rdn, rtol=1e-5)


def test_triplet_zero_and_positive():
    a = _desc(4)
    # each negative descriptor points away from the anchor cloud's mean direction
    far = _unit(np.broadcast_to(-a.mean(1, keepdims=True), a.shape).copy() + 0.0)
    loss, aux = alignment_triplet_loss(a, a, far, None, 0.2)
    assert float(aux["d_pos"]) < 1e-6 and float(aux["d_neg"]) > 0.2
    assert float(loss) == 0.0 and float(aux["satisfied"]) == 1.0
    loss2, _ = alignment_triplet_loss(a, _desc(5), a, None, 0.2)  # negative == anchor
    assert float(loss2) > 0.2


def test_triplet_positive_mask_and_vmap_and_grad():
    a, p, n = _desc(6), _desc(7), _desc(8)
    mask = np.ones((3, 10), bool)
    mask[:, 5:] = False
    l1, _ = alignment_triplet_loss(a, p, n, None, 0.2, positive_mask=mask)
    l2, _ = alignment_triplet_loss(a, p[:, :5], n, None, 0.2)
    np.testing.assert_allclose(l1, l2, rtol=1e-6)
    # vmap over an extra leading axis equals the loop
    stack = lambda x: np.stack([x, x[::-1]])
    vl, _ = jax.vmap(lambda x, y, z: alignment_triplet_loss(x, y, z, None, 0.5))(
        stack(a), stack(p), stack(n))
    np.testing.assert_allclose(vl[1], alignment_triplet_loss(a[::-1], p[::-1], n[::-1], None,
                                                             0.5)[0], rtol=1e-6)
    att = np.ones((3, 10), np.float32)
    g = jax.grad(lambda x, w: alignment_triplet_loss(x, p, n, w, 0.5)[0], argnums=(0, 1))(
        jnp.asarray(a), jnp.asarray(att))
    assert all(np.isfinite(np.asarray(x)).all() for x in g)
    assert np.abs(np.asarray(g[0])).sum() > 0


def pose_reference(fa, fp, c, valid, pm, nm, nr):
    total, nv = 0.0, max(valid.sum(), 1)
    for b in range(len(fa)):
        d = np.sqrt(((fa[b][:, None] - fp[b][None]) ** 2).sum(-1))
        cd = np.sqrt(((c[b][:, None] - c[b][None]) ** 2).sum(-1))
        far = (cd > nr) & valid[b][None, :] & valid[b][:, None]
        for k in range(len(fa[b])):
            if not valid[b, k]:
                continue
            t = max(d[k, k] - pm, 0) ** 2
            neg = 0.0
            if far[k].any():
                neg += max(nm - d[k, far[k]].min(), 0) ** 2
            if far[:, k].any():
                neg += max(nm - d[far[:, k], k].min(), 0) ** 2
            total += t + 0.5 * neg
    return total / nv


def test_pose_loss_matches_reference():
    rng = np.random.default_rng(9)
    fa, fp = _desc(10), _desc(11)
    c = rng.uniform(-10, 10, (3, 10, 3)).astype(np.float32)
    valid = rng.uniform(size=(3, 10)) > 0.3
    loss, aux = jax.jit(pose_contrastive_loss)(fa, fp, c, valid, 0.1, 1.4, 4.0)
    np.testing.assert_allclose(loss, pose_reference(fa, fp, c, valid, 0.1, 1.4, 4.0),
                               rtol=1e-5)
    assert 0 < float(aux["valid"]) < 1
    g = jax.grad(lambda x, y: pose_contrastive_loss(x, y, c, valid)[0], argnums=(0, 1))(
        jnp.asarray(fa), jnp.asarray(fa))  # identical inputs: distance 0 on the diagonal
    assert all(np.isfinite(np.asarray(x)).all() for x in g)


def test_pose_loss_zero_when_aligned_and_negatives_far():
    # descriptors of far-apart clusters are antipodal pairs / orthogonal: distance >= 1.41 > 1.4
    fa = np.eye(8, dtype=np.float32)[None]  # 8 orthonormal descriptors, pairwise sqrt(2)
    c = (np.arange(8, dtype=np.float32)[:, None] * np.array([10, 0, 0], np.float32))[None]
    valid = np.ones((1, 8), bool)
    loss, _ = pose_contrastive_loss(fa, fa, c, valid, 0.1, 1.4, 4.0)
    assert float(loss) == 0.0
    loss2, _ = pose_contrastive_loss(fa, fa[:, ::-1], c, valid, 0.1, 1.4, 4.0)
    assert float(loss2) > 0.0
    none_valid, aux = pose_contrastive_loss(fa, fa[:, ::-1], c, ~valid)
    assert float(none_valid) == 0.0 and float(aux["valid"]) == 0.0


def matchability_reference(att, fq, fc, c, valid, radius):
    total, nv = 0.0, max(valid.sum(), 1)
    for b in range(len(fq)):
        d = ((fq[b][:, None] - fc[b][None]) ** 2).sum(-1)
        d[:, ~valid[b]] = np.inf
        for k in range(len(fq[b])):
            if not valid[b, k]:
                continue
            j = int(np.argmin(d[k]))
            y = float(np.linalg.norm(c[b, j] - c[b, k]) < radius)
            p = 1.0 - np.exp(-max(float(att[b, k]), 1e-6))
            total += -y * np.log(p) - (1 - y) * np.log(1 - p)
    return total / nv


def test_matchability_loss_matches_reference_jit_vmap_grad():
    rng = np.random.default_rng(3)
    fq = _desc(20)
    fc = _unit(fq + rng.normal(0, 0.6, fq.shape).astype(np.float32))  # some wrong matches
    c = rng.uniform(-3, 3, (3, 10, 3)).astype(np.float32)              # some neighbours < 1 m
    valid = rng.uniform(size=(3, 10)) > 0.2
    att = rng.uniform(0.01, 3.0, (3, 10)).astype(np.float32)
    ref = matchability_reference(att, fq, fc, c, valid, 1.0)
    loss, aux = jax.jit(matchability_loss)(att, fq, fc, c, valid, 1.0)
    np.testing.assert_allclose(loss, ref, rtol=1e-5)
    assert 0 < float(aux["correct"]) < 1
    # vmap over an extra leading axis equals the per-slice losses
    stack = lambda x: np.stack([x, x[::-1]])  # noqa: E731
    lv, _ = jax.vmap(matchability_loss, in_axes=(0, 0, 0, 0, 0, None))(
        stack(att), stack(fq), stack(fc), stack(c), stack(valid), 1.0)
    np.testing.assert_allclose(lv[1], matchability_reference(att[::-1], fq[::-1], fc[::-1],
                                                             c[::-1], valid[::-1], 1.0), rtol=1e-5)
    # gradient reaches the attention only (descriptors are stop-gradient) and is finite
    ga, gq = jax.grad(lambda a, f: matchability_loss(a, f, fc, c, valid)[0], argnums=(0, 1))(
        jnp.asarray(att), jnp.asarray(fq))
    assert np.isfinite(np.asarray(ga)).all() and np.abs(np.asarray(ga)).sum() > 0
    assert float(np.abs(np.asarray(gq)).sum()) == 0.0


def test_matchability_loss_rewards_attention_on_matchable_clusters():
    fa = np.eye(8, dtype=np.float32)[None]
    c = (np.arange(8, dtype=np.float32)[:, None] * np.array([10, 0, 0], np.float32))[None]
    fc = fa.copy()
    fc[0, [0, 1]] = fc[0, [1, 0]]          # clusters 0 and 1 match each other's place: wrong
    valid = np.ones((1, 8), bool)
    good = np.full((1, 8), 3.0, np.float32)
    good[0, :2] = 0.01                    # low attention where matching fails
    bad = good[:, ::-1].copy()
    l_good, aux = matchability_loss(good, fa, fc, c, valid)
    l_bad, _ = matchability_loss(bad, fa, fc, c, valid)
    assert float(aux["correct"]) == 0.75
    assert float(l_good) < float(l_bad)
    zero, _ = matchability_loss(good, fa, fc, c, ~valid)
    assert float(zero) == 0.0



def pose_terms_reference(fa, fp, c, valid, pm, nm, nr):
    """(B, K) per-cluster terms of the pose loss (zero for invalid clusters)."""
    terms = np.zeros(valid.shape)
    for b in range(len(fa)):
        d = np.sqrt(((fa[b][:, None] - fp[b][None]) ** 2).sum(-1))
        cd = np.sqrt(((c[b][:, None] - c[b][None]) ** 2).sum(-1))
        far = (cd > nr) & valid[b][None, :] & valid[b][:, None]
        for k in np.nonzero(valid[b])[0]:
            neg = 0.0
            if far[k].any():
                neg += max(nm - d[k, far[k]].min(), 0) ** 2
            if far[:, k].any():
                neg += max(nm - d[far[:, k], k].min(), 0) ** 2
            terms[b, k] = max(d[k, k] - pm, 0) ** 2 + 0.5 * neg
    return terms


def test_pose_loss_weights_give_the_weighted_mean():
    rng = np.random.default_rng(5)
    fa, fp = _desc(30), _desc(31)
    c = rng.uniform(-10, 10, (3, 10, 3)).astype(np.float32)
    valid = rng.uniform(size=(3, 10)) > 0.3
    w = rng.uniform(0, 1, (3, 10)).astype(np.float32)
    terms = pose_terms_reference(fa, fp, c, valid, 0.1, 1.4, 4.0)
    np.testing.assert_allclose(terms.sum() / valid.sum(),
                               pose_reference(fa, fp, c, valid, 0.1, 1.4, 4.0), rtol=1e-6)
    loss, _ = jax.jit(pose_contrastive_loss)(fa, fp, c, valid, 0.1, 1.4, 4.0, w)
    np.testing.assert_allclose(loss, (w * terms).sum() / (w * valid).sum(), rtol=1e-5)
    ones, _ = pose_contrastive_loss(fa, fp, c, valid, 0.1, 1.4, 4.0, np.ones_like(w))
    plain, _ = pose_contrastive_loss(fa, fp, c, valid, 0.1, 1.4, 4.0)
    np.testing.assert_allclose(ones, plain, rtol=1e-6)
