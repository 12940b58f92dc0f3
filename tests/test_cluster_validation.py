"""The cluster-pair evaluator (FPR@95, paper Table 1): grouping, batching, subsets, rotation
invariance, and the descriptor task going the same route."""
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from featnet_jax.config import FeatNetConfig
from featnet_jax.errors import DatasetError
from featnet_jax.evaluation import protocol
from featnet_jax.evaluation.cluster_validation import ClusterValidation, group_cluster
from featnet_jax.evaluation.fpr import fpr95
from featnet_jax.model import FeatNet

CFG = FeatNetConfig(nsample=16, radius=2.0, orientation="pca")


class _Clusters:
    """A dataset of cluster pairs in memory: ``{name: (N, 3) points}`` and ``[(f0, f1, label)]``."""

    root = "memory"

    def __init__(self, clouds, pairs):
        self.clouds, self.pairs = clouds, pairs

    def cluster_pairs(self):
        return list(self.pairs)

    def load_cluster(self, name):
        return self.clouds[name]


def _dataset(num_pairs=10, seed=0, yaw=0.0, empty=()):
    """Pairs of random clusters (labels alternating 1, 0); the first point of each at the
    origin; every cluster turned by ``yaw`` about z; the pairs in ``empty`` have no point
    within 2 m in their first cluster."""
    rng = np.random.default_rng(seed)
    c, s = np.cos(yaw), np.sin(yaw)
    rz = np.array([[c, -s, 0], [s, c, 0], [0, 0, 1]], np.float32)
    clouds, pairs = {}, []
    for i in range(num_pairs):
        for side in (0, 1):
            p = rng.uniform(-3, 3, (60, 3)).astype(np.float32)
            p[0] = 0.0
            if i in empty and side == 0:
                p = p[np.linalg.norm(p, axis=1) > 2.5]
            clouds[f"{i}_{side}"] = (p @ rz.T).astype(np.float32)
        pairs.append((f"{i}_0", f"{i}_1", 1 - i % 2))
    return _Clusters(clouds, pairs)


@pytest.fixture(scope="module")
def variables():
    return FeatNet(CFG).init(jax.random.PRNGKey(0), jnp.zeros((1, CFG.nsample, 3)), False)


def test_group_cluster_matches_reference():
    rng = np.random.default_rng(0)
    pts = rng.uniform(-3, 3, (200, 3)).astype(np.float32)
    g, ok = group_cluster(pts, 2.0, 8)
    inside = [i for i in range(200) if np.linalg.norm(pts[i]) <= 2.0][:8]
    assert ok and len(inside) == 8
    np.testing.assert_allclose(g, pts[inside] / 2.0)
    g, ok = group_cluster(pts[np.linalg.norm(pts, axis=1) > 2.0][:50], 2.0, 8)
    assert not ok and not g.any()
    few = np.array([[0.5, 0, 0], [3, 3, 3], [0, 0.2, 0]], np.float32)
    g, ok = group_cluster(few, 2.0, 4)
    np.testing.assert_allclose(g, np.array([few[0], few[2], few[0], few[0]]) / 2.0)
    assert ok == 2      # two distinct points in the ball


def test_run_metrics_batches_and_subsets(variables):
    ds = _dataset(18, empty=(3,))
    ev = ClusterValidation(ds, CFG, batch_size=512)
    assert ev.num_pairs == 17 and ev.batch_size == 36   # pair 3 left out; 34 clusters, bucketed
    d = ev.distances(variables)
    out = ev.run(variables)
    lab = ev.labels
    assert out["fpr95"] == fpr95(d[lab], d[~lab])
    assert out["val_dist_match"] == pytest.approx(d[lab].mean())
    # the last batch padded: the same descriptors in batches of 4
    small = ClusterValidation(ds, CFG, batch_size=8)
    np.testing.assert_allclose(small.descriptors(variables), ev.descriptors(variables),
                               rtol=1e-5, atol=1e-6)
    sub = ClusterValidation(ds, CFG, num_pairs=4, seed=1)
    assert sub.num_pairs == 4 and sub.labels.sum() == 2
    assert ClusterValidation(ds, CFG, max_pairs=5).num_pairs == 4
    with pytest.raises(DatasetError, match="both matching and non-matching"):
        ClusterValidation(ds, CFG, max_pairs=1)


def test_rotation_makes_descriptors_yaw_invariant(variables):
    ev = ClusterValidation(_dataset(6), CFG)
    turned = ClusterValidation(_dataset(6, yaw=1.1), CFG)
    np.testing.assert_allclose(turned.descriptors(variables), ev.descriptors(variables),
                               rtol=1e-3, atol=1e-4)
    plain = ev.with_rotation(False)
    assert plain.grouped is ev.grouped and not plain.rotate and ev.rotate
    assert not np.allclose(turned.with_rotation(False).descriptors(variables),
                           plain.descriptors(variables), atol=1e-3)


def test_descriptor_task_takes_the_same_route(variables):
    ds = _dataset(8)
    res = protocol.evaluate_descriptors(ds, variables, CFG, ("ours",), progress=False)["ours"]
    ev = ClusterValidation(ds, CFG)
    np.testing.assert_array_equal(res["distances"], ev.distances(variables))
    assert res["num_pairs"] == 8 and res["fpr95"] == ev.run(variables)["fpr95"]


def test_group_cluster_random_subset_samples_the_whole_ball():
    """Cluster files written in spatial order (x first): the first nsample points are a slab
    of the ball; the random subset (seeded) spreads over all of it."""
    rng = np.random.default_rng(3)
    pts = rng.uniform(-2, 2, (4000, 3)).astype(np.float32)
    pts = pts[np.linalg.norm(pts, axis=1) <= 2.0]
    pts = pts[np.argsort(pts[:, 0])]
    first, n_first = group_cluster(pts, 2.0, 64)
    sub, n_sub = group_cluster(pts, 2.0, 64, np.random.default_rng(0))
    assert n_first == n_sub == 64
    assert first[:, 0].mean() * 2.0 < -1.0            # the slab at the low-x end
    assert abs(sub[:, 0].mean() * 2.0) < 0.4          # a sample of the ball
    rows = {tuple(r) for r in pts / 2.0}
    assert all(tuple(r) in rows for r in sub) and len({tuple(r) for r in sub}) == 64
    again, _ = group_cluster(pts, 2.0, 64, np.random.default_rng(0))
    np.testing.assert_array_equal(sub, again)         # seeded
