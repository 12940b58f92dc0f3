"""nms (featnet_jax.suppression) against a cKDTree reference, and exact small cases."""
import numpy as np
import pytest
from scipy.spatial import cKDTree

from featnet_jax.suppression import nms


def nms_reference(points, scores, radius, k):
    """Kept iff no stronger point (ties: lower index) among the k nearest within radius."""
    n = len(points)
    tree = cKDTree(points.astype(np.float64))
    dist, nb = tree.query(points.astype(np.float64), k=min(k, n), distance_upper_bound=radius)
    dist, nb = dist.reshape(n, -1), nb.reshape(n, -1)
    keep = np.ones(n, bool)
    for i in range(n):
        for j in nb[i][np.isfinite(dist[i])]:
            if j != i and (scores[j] > scores[i] or (scores[j] == scores[i] and j < i)):
                keep[i] = False
                break
    return keep


@pytest.mark.parametrize("n, extent, k, ties, tiling", [
    (2000, 10.0, 50, False, {}),
    (3000, 4.0, 8, False, {}),                    # dense: the k-nearest limit matters
    (1500, 4.0, 50, True, {}),                    # tied scores: broken by index
    (2500, 6.0, 20, False, dict(block_size=8, window=16, chunk_size=64)),  # many pieces
    (7, 1.0, 50, False, {}),                      # fewer points than a block
])
def test_nms_matches_kdtree_reference(n, extent, k, ties, tiling):
    rng = np.random.default_rng(n)
    p = rng.uniform(-extent, extent, (n, 3)).astype(np.float32)
    s = rng.random(n).astype(np.float32)
    if ties:
        s = np.round(s * 4) / 4
    keep = np.asarray(nms(p, s, 0.5, k, **tiling))
    ref = nms_reference(p, s, 0.5, k)
    assert 0 < ref.sum() < n or n < 10
    np.testing.assert_array_equal(keep, ref)


def test_nms_simple_cases():
    p = np.array([[0, 0, 0], [0.3, 0, 0], [0.7, 0, 0], [5, 5, 5]], np.float32)
    s = np.array([0.5, 0.9, 0.6, 0.1], np.float32)
    # 1 suppresses 0 (0.3 m) and 2 (0.4 m); 3 is isolated
    np.testing.assert_array_equal(nms(p, s, 0.5, 50), [False, True, False, True])
    # with r = 0.35 m, point 2 (0.4 m from 1) survives
    np.testing.assert_array_equal(nms(p, s, 0.35, 50), [False, True, True, True])
    # equal scores: the lower index wins
    np.testing.assert_array_equal(nms(p, np.ones(4, np.float32), 0.5, 50),
                                  [True, False, False, True])
