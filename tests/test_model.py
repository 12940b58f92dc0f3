"""Detector / descriptor: shapes, BatchNorm semantics and exact invariances with random weights."""
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from featnet_jax.config import FeatNetConfig
from featnet_jax.grouping import ball_query, group_points, rotate_z
from featnet_jax.layers import pooled_dense
from featnet_jax.model import BatchNorm, FeatNet

CFG = FeatNetConfig(nsample=32)


@pytest.fixture(scope="module")
def net_and_vars():
    net = FeatNet(CFG)
    x = jax.random.normal(jax.random.PRNGKey(0), (4, 8, CFG.nsample, 3))
    variables = net.init(jax.random.PRNGKey(1), x, False)
    # non-trivial running statistics, so eval mode is not the identity normalisation
    _, upd = net.apply(variables, x * 0.5 + 0.1, True, mutable=["batch_stats"])
    return net, {"params": variables["params"], "batch_stats": upd["batch_stats"]}


def test_shapes_and_ranges(net_and_vars):
    net, v = net_and_vars
    x = jax.random.normal(jax.random.PRNGKey(2), (3, 5, CFG.nsample, 3))
    att, ori, desc = net.apply(v, x, False)
    assert att.shape == (3, 5) and ori.shape == (3, 5) and desc.shape == (3, 5, 32)
    assert (att >= 0).all() and (jnp.abs(ori) <= np.pi).all()
    np.testing.assert_allclose(jnp.linalg.norm(desc, axis=-1), 1.0, atol=1e-5)
    assert set(v["params"]) == {"detector", "descriptor"}


def test_wide_descriptor_block():
    net = FeatNet(CFG.replace(descriptor_dim=96))
    v = jax.eval_shape(lambda k, x: net.init(k, x, False), jax.random.PRNGKey(0),
                       jnp.zeros((2, CFG.nsample, 3)))
    assert v["params"]["descriptor"]["mid_kernel"].shape == (128, 256)


def test_batchnorm_matches_numpy():
    x = np.random.default_rng(0).normal(2.0, 3.0, (4, 7, 5)).astype(np.float32)
    bn = BatchNorm(0.9, 1e-3)
    v = bn.init(jax.random.PRNGKey(0), x, False)
    y, upd = bn.apply(v, x, True, mutable=["batch_stats"])
    m, var = x.reshape(-1, 5).mean(0), x.reshape(-1, 5).var(0)
    np.testing.assert_allclose(y, (x - m) / np.sqrt(var + 1e-3), rtol=1e-4, atol=1e-4)
    np.testing.assert_allclose(upd["batch_stats"]["mean"], 0.1 * m, rtol=1e-5)
    np.testing.assert_allclose(upd["batch_stats"]["var"], 0.9 + 0.1 * var, rtol=1e-5)
    y_eval = bn.apply({"params": v["params"], "batch_stats": upd["batch_stats"]}, x, False)
    ref = (x - 0.1 * m) / np.sqrt(0.9 + 0.1 * var + 1e-3)
    np.testing.assert_allclose(y_eval, ref, rtol=1e-4, atol=1e-4)


@pytest.mark.parametrize("chunk_rows", [64, 100, 4096])   # whole groups, padding, one chunk
def test_pooled_dense_matches_direct_computation(chunk_rows):
    rng = np.random.default_rng(3)
    x = jnp.asarray(rng.normal(size=(3, 7, 16, 5)), jnp.float32)
    w = jnp.asarray(rng.normal(size=(5, 6)), jnp.float32)
    t = jnp.asarray(rng.normal(size=(3, 7, 6)), jnp.float32)

    def direct(x, w, t):
        y = np.asarray(x) @ np.asarray(w) + np.asarray(t)[..., None, :]
        return y.max(-2), y.min(-2), y.reshape(-1, 6).mean(0), (y ** 2).reshape(-1, 6).mean(0)

    got = pooled_dense(x, w, t, chunk_rows=chunk_rows)
    for g, r in zip(got, direct(x, w, t)):
        np.testing.assert_allclose(g, r, rtol=1e-5, atol=1e-5)

    # gradients of a scalar function of all four outputs, against the same in plain jnp
    def scalar(outs):
        mx, mn, m1, m2 = outs
        return jnp.sum(jnp.sin(mx)) + jnp.sum(mn ** 2) + jnp.sum(m1 * 3.0) + jnp.sum(jnp.sqrt(m2))

    def ref(x, w, t):
        y = x @ w + t[..., None, :]
        return (jnp.max(y, -2), jnp.min(y, -2), jnp.mean(y.reshape(-1, 6), 0),
                jnp.mean(jnp.square(y).reshape(-1, 6), 0))

    # under vmap: one set of moments per mapped slice, as the direct computation of each
    batched = jax.vmap(lambda a, b: pooled_dense(a, w, b, chunk_rows=chunk_rows))(x, t)
    for i in range(x.shape[0]):
        for g, r in zip(batched, direct(x[i], w, t[i])):
            np.testing.assert_allclose(g[i], r, rtol=1e-5, atol=1e-5)

    g_chunk = jax.jit(jax.grad(lambda *a: scalar(pooled_dense(*a, chunk_rows=chunk_rows)),
                               argnums=(0, 1, 2)))(x, w, t)
    g_ref = jax.grad(lambda *a: scalar(ref(*a)), argnums=(0, 1, 2))(x, w, t)
    for g, r in zip(g_chunk, g_ref):
        np.testing.assert_allclose(g, r, rtol=1e-4, atol=1e-5)


@pytest.mark.parametrize("weighted", [False, True])
def test_pooled_dense_gradient_shares_tied_maxima(weighted):
    """Rows repeated inside a group (the dense layout's copies of a cluster's first point) tie at
    the max and min: their cotangent is shared equally, as jnp.max's own gradient does."""
    rng = np.random.default_rng(5)
    x = rng.normal(size=(4, 8, 3)).astype(np.float32)
    x[:, 3:] = x[:, :1]                                   # slots 3.. copy slot 0
    x[1] = x[1, :1]                                       # a group of one point, 8 copies
    x = jnp.asarray(x)
    w = jnp.asarray(rng.normal(size=(3, 5)), jnp.float32)
    rw = jnp.asarray(rng.uniform(0.5, 2.0, size=(4, 8)), jnp.float32) if weighted else None

    def ref(x, w):
        y = x @ w
        r = jnp.ones((4, 8)) if rw is None else rw
        m1 = jnp.einsum("gp,gpc->c", r, y) / jnp.sum(r)
        m2 = jnp.einsum("gp,gpc->c", r, y * y) / jnp.sum(r)
        return jnp.max(y, -2), jnp.min(y, -2), m1, m2

    def scalar(outs):
        mx, mn, m1, m2 = outs
        return jnp.sum(jnp.cos(mx)) + jnp.sum(mn ** 3) + jnp.sum(m1 * 2.0) + jnp.sum(m2 ** 2)

    for g, r in zip(pooled_dense(x, w, chunk_rows=16, weights=rw), ref(x, w)):
        np.testing.assert_allclose(g, r, rtol=1e-5, atol=1e-5)
    got = jax.jit(jax.grad(lambda a, b: scalar(pooled_dense(a, b, chunk_rows=16, weights=rw)),
                           argnums=(0, 1)))(x, w)
    want = jax.grad(lambda a, b: scalar(ref(a, b)), argnums=(0, 1))(x, w)
    for g, r in zip(got, want):
        np.testing.assert_allclose(g, r, rtol=1e-4, atol=1e-5)


def test_train_mode_chunking_does_not_change_the_step():
    """The chunked widest layers give the same outputs and batch statistics for any chunk."""
    x = jax.random.normal(jax.random.PRNGKey(4), (2, 6, CFG.nsample, 3))
    outs = []
    for rows in (CFG.nsample, 3 * CFG.nsample, 10 ** 6):
        net = FeatNet(CFG.replace(pool_chunk_rows=rows))
        v = net.init(jax.random.PRNGKey(1), x, False)
        outs.append(net.apply(v, x, True, mutable=["batch_stats"]))
    for o in outs[1:]:
        jax.tree.map(lambda a, b: np.testing.assert_allclose(a, b, rtol=1e-5, atol=1e-5),
                     o, outs[0])


def _cloud(seed, n=400):
    rng = np.random.default_rng(seed)
    return rng.uniform(-3, 3, (n, 3)).astype(np.float32)


def test_descriptor_invariant_to_translation(net_and_vars):
    net, v = net_and_vars
    pts = _cloud(0)
    centres = pts[:6]
    shift = np.array([12.5, -7.25, 3.0], np.float32)
    idx, _ = ball_query(pts, centres, 2.0, CFG.nsample)
    g1 = group_points(pts, centres, idx, 2.0)
    g2 = group_points(pts + shift, centres + shift, idx, 2.0)
    d1 = net.apply(v, g1, False, method=FeatNet.describe)
    d2 = net.apply(v, g2, False, method=FeatNet.describe)
    np.testing.assert_allclose(d1, d2, atol=2e-5)


def test_descriptor_invariant_to_point_permutation(net_and_vars):
    net, v = net_and_vars
    g = jax.random.normal(jax.random.PRNGKey(3), (6, CFG.nsample, 3)) * 0.4
    perm = np.random.default_rng(1).permutation(CFG.nsample)
    d1 = net.apply(v, g, False, method=FeatNet.describe)
    d2 = net.apply(v, g[:, perm], False, method=FeatNet.describe)
    np.testing.assert_allclose(d1, d2, atol=1e-6)
    a1, o1 = net.apply(v, g, False, method=FeatNet.detect)
    a2, o2 = net.apply(v, g[:, perm], False, method=FeatNet.detect)
    np.testing.assert_allclose(a1, a2, atol=1e-6)
    np.testing.assert_allclose(o1, o2, atol=1e-6)


def test_rotation_with_orientation_gives_same_descriptor(net_and_vars):
    net, v = net_and_vars
    pts = _cloud(4)
    centres = pts[:6]
    idx, _ = ball_query(pts, centres, 2.0, CFG.nsample)
    theta = np.linspace(-2.0, 2.5, 6).astype(np.float32)
    phi = np.float32(0.7)
    rot = np.asarray(rotate_z(jnp.asarray(pts), phi))
    rot_c = rot[:6]
    g1 = group_points(pts, centres, idx, 2.0, angles=theta)
    g2 = group_points(rot, rot_c, idx, 2.0, angles=theta + phi)
    np.testing.assert_allclose(g1, g2, atol=1e-5)
    d1 = net.apply(v, g1, False, method=FeatNet.describe)
    d2 = net.apply(v, g2, False, method=FeatNet.describe)
    np.testing.assert_allclose(d1, d2, atol=1e-4)
    # and a plain rotation without the orientation change does change it
    g3 = group_points(rot, rot_c, idx, 2.0, angles=theta)
    d3 = net.apply(v, g3, False, method=FeatNet.describe)
    assert np.abs(np.asarray(d1) - np.asarray(d3)).max() > 1e-2
