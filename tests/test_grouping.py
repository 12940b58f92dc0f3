"""Ball query and grouping against brute-force NumPy references."""
import subprocess
import sys
import textwrap

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from featnet_jax.grouping import ball_query, first_true, group_points, rotate_z


def ball_query_reference(points, centres, radius, nsample):
    r2 = np.float32(radius) ** 2
    idx = np.full((len(centres), nsample), -1, np.int32)
    cnt = np.zeros(len(centres), np.int32)
    for m, c in enumerate(centres):
        d2 = ((points[:, 0] - c[0]) ** 2 + (points[:, 1] - c[1]) ** 2
              + (points[:, 2] - c[2]) ** 2)
        inside = np.nonzero(d2 <= r2)[0][:nsample]
        cnt[m] = len(inside)
        if len(inside):
            idx[m, :] = inside[0]
            idx[m, :len(inside)] = inside
    return idx, cnt


def _cloud(seed, n=600, scale=4.0):
    return np.random.default_rng(seed).uniform(-scale, scale, (n, 3)).astype(np.float32)


@pytest.mark.parametrize("chunk", [7, 64, 1024])
def test_ball_query_matches_reference(chunk):
    pts = _cloud(0)
    rng = np.random.default_rng(1)
    centres = np.concatenate([pts[:50], rng.uniform(-4, 4, (40, 3)),
                              np.full((3, 3), 100.0)]).astype(np.float32)  # 3 empty balls
    idx, cnt = ball_query(pts, centres, 1.0, 16, chunk_size=chunk)
    ridx, rcnt = ball_query_reference(pts, centres, 1.0, 16)
    np.testing.assert_array_equal(np.asarray(idx), ridx)
    np.testing.assert_array_equal(np.asarray(cnt), rcnt)
    assert (np.asarray(cnt)[-3:] == 0).all() and (np.asarray(idx)[-3:] == -1).all()


def test_centre_in_own_ball():
    # Large coordinates and a tiny radius: a point is still in its own ball.
    pts = (_cloud(2, 300) * 1e4).astype(np.float32)
    idx, cnt = ball_query(pts, pts, 1e-3, 4)
    idx = np.asarray(idx)
    assert (np.asarray(cnt) >= 1).all()
    assert all(i in idx[i] for i in range(len(pts)))


def test_random_subset_is_in_ball_and_uniform():
    pts = _cloud(3, 400, 1.0)
    centres = np.zeros((1, 3), np.float32)
    ridx, rcnt = ball_query_reference(pts, centres, 0.8, 400)
    in_ball = set(ridx[0, :rcnt[0]].tolist())
    ns = 8
    hits = np.zeros(len(pts))
    for s in range(200):
        idx, cnt = ball_query(pts, centres, 0.8, ns, key=jax.random.PRNGKey(s))
        row = np.asarray(idx)[0]
        assert int(cnt[0]) == min(ns, len(in_ball))
        assert len(set(row.tolist())) == ns and set(row.tolist()) <= in_ball
        hits[row] += 1
    # each in-ball point is drawn with probability ns / |ball| (loose binomial bound)
    p = ns / len(in_ball)
    members = np.array(sorted(in_ball))
    assert abs(hits[members].mean() - 200 * p) < 1e-9
    assert hits[members].max() < 200 * p + 6 * np.sqrt(200 * p)
    assert hits.sum() == hits[members].sum()


def test_random_subset_small_ball_padding():
    pts = np.array([[0, 0, 0], [5, 0, 0], [0.1, 0, 0], [9, 9, 9]], np.float32)
    idx, cnt = ball_query(pts, pts[:1], 0.5, 6, key=jax.random.PRNGKey(0))
    row = np.asarray(idx)[0]
    assert int(cnt[0]) == 2 and set(row.tolist()) == {0, 2}
    assert (row[2:] == row[0]).all()


def test_group_points_and_rotation():
    pts = _cloud(4, 200)
    centres = np.concatenate([pts[:5], np.full((1, 3), 50.0, np.float32)])
    idx, _ = ball_query(pts, centres, 2.0, 8)
    ang = np.linspace(-3, 3, 6).astype(np.float32)
    g = np.asarray(group_points(pts, centres, idx, 2.0))
    gr = np.asarray(group_points(pts, centres, idx, 2.0, angles=ang))
    i = np.asarray(idx)
    ref = (pts[np.maximum(i, 0)] - centres[:, None]) / 2.0
    ref[i < 0] = 0
    np.testing.assert_allclose(g, ref, atol=1e-6)
    assert (g[-1] == 0).all() and (gr[-1] == 0).all()
    c, s = np.cos(-ang)[:, None], np.sin(-ang)[:, None]
    np.testing.assert_allclose(gr[..., 0], c * ref[..., 0] - s * ref[..., 1], atol=1e-5)
    np.testing.assert_allclose(gr[..., 1], s * ref[..., 0] + c * ref[..., 1], atol=1e-5)
    # rotate_z composes: R(a) R(-a) = I
    back = np.asarray(rotate_z(jnp.asarray(gr), jnp.asarray(ang)[:, None]))
    np.testing.assert_allclose(back, g, atol=1e-5)


def test_ball_query_memory_bounded():
    code = textwrap.dedent("""
        import resource, numpy as np, jax
        from featnet_jax.grouping import ball_query
        pts = np.random.default_rng(0).uniform(-30, 30, (16384, 3)).astype(np.float32)
        idx, cnt = ball_query(pts, pts, 2.0, 64)
        jax.block_until_ready(idx)
        assert (np.asarray(cnt) >= 1).all()
        print(resource.getrusage(resource.RUSAGE_SELF).ru_maxrss)
    """)
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True,
                         check=True, timeout=300)
    peak_kib = int(out.stdout.strip().splitlines()[-1])
    assert peak_kib < 2 * 1024 * 1024, f"peak RSS {peak_kib / 1024:.0f} MiB"


@pytest.mark.parametrize("shape, k, density", [
    ((3, 4, 256), 64, 0.1),     # words of 32; some rows with fewer than k
    ((7, 1280), 64, 0.3),       # the ball query's capacity
    ((5, 100), 16, 0.5),        # length not a multiple of the word
    ((6, 192), 200, 0.9),       # k > L
])
def test_first_true_matches_numpy(shape, k, density):
    m = np.array(jax.random.bernoulli(jax.random.PRNGKey(sum(shape)), density, shape))
    m[0] = True                                                    # a full row
    m.reshape(-1, shape[-1])[-1] = False                           # an empty row
    pos, tot = jax.jit(first_true, static_argnums=1)(jnp.asarray(m), k)
    flat = m.reshape(-1, shape[-1])
    ref = np.full((flat.shape[0], k), shape[-1])
    for i, row in enumerate(flat):
        hits = np.flatnonzero(row)[:k]
        ref[i, :len(hits)] = hits
    np.testing.assert_array_equal(np.asarray(pos).reshape(-1, k), ref)
    np.testing.assert_array_equal(tot, m.sum(-1))


def _street(seed, n=2000, extent=10.0):
    """A flat cloud (z spread a fifth of x, y): many rows of the pruned query hold points."""
    p = np.random.default_rng(seed).uniform(-extent, extent, (n, 3)).astype(np.float32)
    p[:, 2] *= 0.2
    return p


@pytest.mark.parametrize("n_centres, nsample, key, capacity", [
    (None, 32, None, 1280),
    (300, 16, 3, 1280),            # other centres, random subsets
    (None, 32, None, 64),          # blocks overflow the capacity: dense fallback
])
def test_ball_query_pruned_equals_ball_query(n_centres, nsample, key, capacity):
    p = _street(8)
    c = p if n_centres is None else p[:n_centres] + 0.3
    k = None if key is None else jax.random.PRNGKey(key)
    ref = ball_query(p, c, 2.0, nsample, key=k)
    got = ball_query(p, c, 2.0, nsample, k, prune=True, capacity=capacity)
    np.testing.assert_array_equal(got[0], ref[0])
    np.testing.assert_array_equal(got[1], ref[1])
