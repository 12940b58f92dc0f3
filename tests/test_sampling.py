"""Farthest point sampling against a NumPy reference."""
import jax
import numpy as np
import pytest

from featnet_jax.sampling import farthest_point_sample


def fps_reference(points: np.ndarray, k: int) -> np.ndarray:
    x, y, z = (points[:, i].astype(np.float32) for i in range(3))
    min_d2 = np.full(len(points), np.inf, np.float32)
    idx = np.zeros(k, np.int32)
    last = 0
    for i in range(1, k):
        d2 = (x - x[last]) ** 2 + (y - y[last]) ** 2 + (z - z[last]) ** 2
        min_d2 = np.minimum(min_d2, d2)
        last = int(np.argmax(min_d2))
        idx[i] = last
    return idx


@pytest.mark.parametrize("n,k,seed", [(500, 64, 0), (2048, 256, 1), (37, 37, 2)])
def test_fps_matches_reference(n, k, seed):
    pts = np.random.default_rng(seed).normal(size=(n, 3)).astype(np.float32) * 5
    got = np.asarray(farthest_point_sample(pts, k))
    assert got.dtype == np.int32 and got.shape == (k,)
    np.testing.assert_array_equal(got, fps_reference(pts, k))
    assert got[0] == 0
    assert len(np.unique(got)) == k  # distinct while k <= N


def test_fps_vmap():
    pts = np.random.default_rng(3).normal(size=(3, 300, 3)).astype(np.float32)
    got = np.asarray(jax.vmap(lambda p: farthest_point_sample(p, 20))(pts))
    for b in range(3):
        np.testing.assert_array_equal(got[b], fps_reference(pts[b], 20))


def test_fps_bad_shape():
    with pytest.raises(ValueError, match=r"\(N, 3\)"):
        farthest_point_sample(np.zeros((10, 2), np.float32), 4)
