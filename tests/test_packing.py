"""Clusters packed by occupancy (featnet_jax.packing): the packing against a NumPy reference, the
tier plan, and the networks and the train step on tiers against the dense layout."""
import functools

import jax
import jax.numpy as jnp
import numpy as np
import optax
import pytest

from featnet_jax.config import FeatNetConfig
from featnet_jax.model import FeatNet
from featnet_jax.packing import (check_sizes, cut_rows, dense_fraction, pack_clusters,
                                 plan_tiers, slot_weights, unpack)
from featnet_jax.training import (batch_cluster_counts, create_train_state, make_train_step)
from tests.test_training import _batch

NS = 16


def _clusters(rng, g, ns=NS, empty=3):
    """(G, ns, 3) clusters laid out as the ball query fills them: ``c`` random points, then copies
    of slot 0; ``empty`` clusters with no point (all zeros). Returns (grouped, counts)."""
    counts = rng.integers(1, ns + 1, g)
    counts[rng.choice(g, empty, replace=False)] = 0
    counts[0] = ns   # at least one full cluster
    grouped = rng.normal(size=(g, ns, 3)).astype(np.float32) * 0.5
    for i, c in enumerate(counts):
        grouped[i, max(c, 1):] = grouped[i, 0]
        if c == 0:
            grouped[i] = 0.0
    return grouped, counts.astype(np.int32)


def _reference_pack(grouped, counts, sizes):
    """Plain NumPy: stable sort by count descending, tier rows and slot multiplicities."""
    ns = grouped.shape[1]
    order = np.argsort(-counts, kind="stable")
    rows, weights, start, fits = [], [], 0, True
    for cap, n in sizes:
        for i in order[start:start + n]:
            m = max(counts[i], 1)
            rows.append(grouped[i, :cap])
            w = np.array([1.0 if s < m else 0.0 for s in range(cap)])
            w[0] += ns - m
            weights.append(w)
            fits &= counts[i] <= cap
        start += n
    return np.concatenate(rows), np.concatenate(weights), order, fits


def test_pack_matches_numpy_reference_and_unpack_inverts():
    rng = np.random.default_rng(0)
    grouped, counts = _clusters(rng, 40)
    sizes = plan_tiers(counts[None], NS, step=4, margin=0.0)
    tiers, order, fits = jax.jit(pack_clusters, static_argnums=2)(grouped, counts, sizes)
    rows, weights, order_ref, fits_ref = _reference_pack(grouped, counts, sizes)
    np.testing.assert_array_equal(np.asarray(order), order_ref)
    np.testing.assert_array_equal(np.asarray(tiers.rows), rows)
    np.testing.assert_array_equal(np.asarray(tiers.weights), weights)
    assert bool(fits) and fits_ref
    # every cluster stands for exactly ns dense slots
    assert float(jnp.sum(tiers.weights)) == 40 * NS
    np.testing.assert_array_equal(np.asarray(unpack(jnp.asarray(counts)[order], order)), counts)
    # the weighted moments are those of the dense layout
    mean, meansq = tiers.moments()
    np.testing.assert_allclose(np.asarray(mean), grouped.reshape(-1, 3).mean(0), atol=1e-6)
    np.testing.assert_allclose(np.asarray(meansq), (grouped.reshape(-1, 3) ** 2).mean(0),
                               atol=1e-6)
    np.testing.assert_array_equal(np.asarray(unpack(tiers.pool(), order)), grouped.max(1))


def test_pack_reports_a_batch_that_does_not_fit_and_works_under_vmap():
    rng = np.random.default_rng(1)
    grouped, counts = _clusters(rng, 24)
    sizes = ((NS, 1), (2, 23))              # only one cluster may hold more than 2 points
    assert not bool(pack_clusters(grouped, counts, sizes)[2])
    small = np.minimum(counts, 2)
    small[0] = NS
    assert bool(pack_clusters(grouped, small, sizes)[2])
    batch = np.stack([grouped, grouped[::-1]])
    cnts = np.stack([counts, counts[::-1]])
    rows = jax.vmap(lambda g, c: pack_clusters(g, c, ((NS, 24),))[0].rows)(batch, cnts)
    assert rows.shape == (2, 24 * NS, 3)
    np.testing.assert_array_equal(np.asarray(rows[1]),
                                  pack_clusters(batch[1], cnts[1], ((NS, 24),))[0].rows)


def test_cut_rows_equals_slicing_values_and_gradients_under_jit_and_vmap():
    """cut_rows: the pieces are the slices; its concatenating gradient equals slicing's."""
    rows = jax.random.normal(jax.random.PRNGKey(7), (4, 12, 3))          # vmap over axis 0
    lengths = (5, 4, 3)
    w = [jax.random.normal(jax.random.PRNGKey(8 + i), (n, 3)) for i, n in enumerate(lengths)]

    def by_slices(r):
        return (r[:5], r[5:9], r[9:])

    def scalar(cut):
        return lambda r: sum(jnp.sum(jnp.sin(p) * wi) for p, wi in zip(cut(r), w))

    for a, b in zip(cut_rows(rows[0], lengths), by_slices(rows[0])):
        np.testing.assert_array_equal(a, b)
    got = jax.jit(jax.vmap(jax.grad(scalar(lambda r: cut_rows(r, lengths)))))(rows)
    want = jax.vmap(jax.grad(scalar(by_slices)))(rows)
    np.testing.assert_allclose(got, want, rtol=1e-6, atol=1e-7)


def test_slot_weights():
    w = np.asarray(slot_weights(jnp.array([0, 1, 3, 8]), 8, 8))
    np.testing.assert_array_equal(w.sum(1), [8, 8, 8, 8])
    np.testing.assert_array_equal(w[2], [6, 1, 1, 0, 0, 0, 0, 0])
    np.testing.assert_array_equal(w[0], [8, 0, 0, 0, 0, 0, 0, 0])


def test_plan_tiers_holds_its_sample_batches():
    rng = np.random.default_rng(2)
    counts = np.minimum(rng.geometric(0.08, (4, 300)), 64)
    sizes = plan_tiers(counts, 64, step=8, margin=0.02)
    check_sizes(sizes, 300, 64)
    caps = [c for c, _ in sizes]
    assert caps == sorted(caps, reverse=True) and caps[0] == 64
    assert sum(n for _, n in sizes) == 300
    frac = dense_fraction(sizes, 64)
    assert 0 < frac < 0.6
    assert dense_fraction(((64, 300),), 64) == 1.0
    for c in counts:
        grouped = np.zeros((300, 64, 3), np.float32)
        assert bool(pack_clusters(grouped, c, sizes)[2])
    # a wider margin never needs fewer rows
    assert dense_fraction(plan_tiers(counts, 64, 8, 0.1), 64) >= frac
    with pytest.raises(ValueError, match="counts must be"):
        plan_tiers(np.zeros(5), 64)
    with pytest.raises(ValueError, match="step must be"):
        plan_tiers(counts, 64, step=0)
    with pytest.raises(ValueError, match="margin must be"):
        plan_tiers(counts, 64, margin=-0.1)


@pytest.mark.parametrize("sizes,match", [
    ((), "empty"),
    (((8, 10), (16, 30)), "descending"),
    (((17, 40),), "descending"),
    (((16, 10), (8, 20)), "sum to 40"),
    (((16, 40), (8, 0)), "positive"),
])
def test_check_sizes_errors(sizes, match):
    with pytest.raises(ValueError, match=match):
        check_sizes(sizes, 40, 16)


CFG = FeatNetConfig(num_clusters=32, nsample=NS, radius=1.0)


def _perturbed_variables(cfg, seed=0):
    """Random parameters and BatchNorm statistics away from their initial values (so that no
    term of the comparison is trivially zero)."""
    net = FeatNet(cfg)
    v = jax.jit(lambda k: net.init(k, jnp.zeros((1, cfg.nsample, 3)), False))(
        jax.random.PRNGKey(seed))
    rng = np.random.default_rng(seed)
    v = jax.tree_util.tree_map(
        lambda x: np.asarray(x) + 0.1 * rng.normal(size=x.shape).astype(np.float32), v)
    return net, {**v, "batch_stats": jax.tree_util.tree_map(np.abs, v["batch_stats"])}


@pytest.mark.parametrize("train", [True, False])
def test_networks_on_tiers_equal_the_dense_layout(train):
    """Detector and descriptor outputs, new batch statistics and the gradients of a random
    functional of the outputs: the same on tiers (incl. empty clusters) as on the dense layout."""
    net, v = _perturbed_variables(CFG)
    rng = np.random.default_rng(3)
    grouped, counts = _clusters(rng, 60, empty=5)
    sizes = plan_tiers(counts[None], NS, step=8, margin=0.0)   # two tiers: 16 and 8 slots
    tiers, order, fits = pack_clusters(grouped, counts, sizes)
    assert bool(fits) and len(sizes) == 2 and dense_fraction(sizes, NS) < 0.8
    r = jnp.asarray(rng.normal(size=(60, CFG.descriptor_dim)), jnp.float32)

    @functools.partial(jax.jit, static_argnums=2)
    def run(params, x, tiered):
        def fw(m):
            att, ang = m.detect(x, train)
            desc = m.describe(x, train)
            if tiered:
                att, ang, desc = (unpack(t, order) for t in (att, ang, desc))
            return att, ang, desc

        def functional(p):
            (att, ang, desc), bs = net.apply({**v, "params": p}, method=fw,
                                             mutable=["batch_stats"])
            return jnp.sum(att * r[:, 0]) + jnp.sum(ang * r[:, 1]) + jnp.sum(desc * r), (
                (att, ang, desc), bs)

        return jax.grad(functional, has_aux=True)(params)

    g_d, ((att, ang, desc), bs_d) = run(v["params"], grouped, False)
    g_t, ((att_t, ang_t, desc_t), bs_t) = run(v["params"], tiers, True)
    np.testing.assert_allclose(np.asarray(att_t), att, rtol=1e-5, atol=1e-6)
    np.testing.assert_allclose(np.asarray(ang_t), ang, atol=1e-4)  # radians
    np.testing.assert_allclose(np.asarray(desc_t), desc, atol=2e-5)
    scale = float(optax.tree.norm(g_d))
    for a, b in zip(jax.tree_util.tree_leaves(g_d), jax.tree_util.tree_leaves(g_t)):
        np.testing.assert_allclose(np.asarray(b), np.asarray(a), atol=1e-5 * scale)
    # running statistics moved by the same batch moments (unchanged in inference)
    for a, b in zip(jax.tree_util.tree_leaves(bs_d), jax.tree_util.tree_leaves(bs_t)):
        np.testing.assert_allclose(np.asarray(b), np.asarray(a), rtol=1e-4, atol=1e-5)


# a radius at which the test clouds' clusters are mostly not full, as in training (module doc)
STEP_CFG = CFG.replace(radius=0.6)


def _sizes_for(batch, cfg, use_pose, key):
    counts = np.asarray(batch_cluster_counts(batch, key, cfg, use_pose))
    return plan_tiers(counts.reshape(1, -1), cfg.nsample, step=8, margin=0.0)


_step_fn = functools.lru_cache(maxsize=None)(make_train_step)   # one compile per variant


def _scaled_batch(scale=1.0, seed=4):
    """``_batch(seed)`` with every coordinate (and the poses' translations) times ``scale``:
    denser clusters for ``scale < 1``."""
    batch = dict(_batch(seed=seed))
    for k in ("anchor", "positive", "negative"):
        batch[k] = batch[k] * np.float32(scale)
    T = batch["T_pos_to_anchor"].copy()
    T[:, :3, 3] *= scale
    batch["T_pos_to_anchor"] = T
    return batch


@functools.lru_cache(maxsize=None)
def _one_step(cfg, mode, loss, tiers, scale=1.0, key=7, lr=1.0):
    """(metrics, gradients, batch stats) of one SGD step (params move by -lr * grad) on
    ``_scaled_batch(scale)`` with ``PRNGKey(key)``; cached (tests compare with one dense step)."""
    batch, key = _scaled_batch(scale), jax.random.PRNGKey(key)
    state = create_train_state(jax.random.PRNGKey(0), cfg, optax.sgd(lr))
    p0 = jax.tree_util.tree_map(np.asarray, state.params)
    state, m = _step_fn(cfg, mode, loss, tiers=tiers)(state, batch, key)
    grads = jax.tree_util.tree_map(lambda a, b: (a - np.asarray(b)) / lr, p0, state.params)
    return m, grads, jax.tree_util.tree_map(np.asarray, state.batch_stats)


def _assert_same_step(dense, packed, grad_tol=1e-4):
    (m_d, g_d, bs_d), (m_t, g_t, bs_t) = dense, packed
    for k, v in m_d.items():
        np.testing.assert_allclose(float(m_t[k]), float(v), rtol=1e-4, atol=1e-6, err_msg=k)
    scale = float(m_d["grad_norm"])
    assert scale > 0
    for a, b in zip(jax.tree_util.tree_leaves(g_d), jax.tree_util.tree_leaves(g_t)):
        np.testing.assert_allclose(b, a, atol=grad_tol * scale + 1e-6)
    for a, b in zip(jax.tree_util.tree_leaves(bs_d), jax.tree_util.tree_leaves(bs_t)):
        np.testing.assert_allclose(b, a, rtol=1e-4, atol=1e-5)


def test_train_step_on_tiers_equals_dense_and_falls_back():
    """The same loss, metrics, gradients and batch statistics with the clusters packed as on the
    dense layout (pose + match losses; angles that do not depend on the parameters: with the
    learned orientation, float-level differences in the angles move max-pool argmaxes, see the
    next test). A denser batch that does not fit the tiers runs dense in the same compiled step
    (``packed`` 0), with the dense step's results."""
    cfg = STEP_CFG.replace(margin=1.0, orientation="pca", detector_loss="match")
    sizes = _sizes_for(_scaled_batch(), cfg, True, jax.random.PRNGKey(7))
    assert dense_fraction(sizes, NS) < 0.8 and len(sizes) == 2, sizes
    dense, packed = (_one_step(cfg, "full", "weak+pose", t) for t in (None, sizes))
    assert float(packed[0]["packed"]) == 1.0 and "packed" not in dense[0]
    _assert_same_step(dense, ({k: v for k, v in packed[0].items() if k != "packed"},
                              packed[1], packed[2]))
    dense, fallback = (_one_step(cfg, "full", "weak+pose", t, scale=0.5) for t in (None, sizes))
    assert float(fallback[0]["packed"]) == 0.0
    _assert_same_step(dense, ({k: v for k, v in fallback[0].items() if k != "packed"},
                              fallback[1], fallback[2]), grad_tol=1e-6)


def test_train_step_on_tiers_learned_orientation():
    """Learned orientation (the default): the same loss and metrics, gradients within a few per
    cent.

    The detector's angle is atan2 of a 2-vector; with fresh weights some clusters' vectors are
    near zero, so float-level differences of the packed forward (angles differ by up to ~1e-4
    rad) move the steep atan2 gradient and the argmaxes of the rotated clusters' max-pools.
    Given the same angles, both networks' gradients on tiers are exact (the tests above).
    """
    cfg = STEP_CFG.replace(margin=1.0)
    sizes = _sizes_for(_scaled_batch(), cfg, False, jax.random.PRNGKey(7))
    m_d, g_d, _ = _one_step(cfg, "full", "weak", None)
    m_t, g_t, _ = _one_step(cfg, "full", "weak", sizes)
    assert float(m_t["packed"]) == 1.0
    for k in ("loss", "d_pos", "d_neg", "attention_mean", "attention_max"):
        np.testing.assert_allclose(float(m_t[k]), float(m_d[k]), rtol=1e-4, err_msg=k)
    diff = float(optax.tree.norm(jax.tree_util.tree_map(np.subtract, g_t, g_d)))
    assert diff < 0.05 * float(m_d["grad_norm"]), diff
