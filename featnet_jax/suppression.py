"""Non-maximum suppression of detector attention (REFERENCE.md "Inference protocol").

3DFeat-Net (Yew & Lee, ECCV 2018) keeps a point as a keypoint candidate only where its attention
is the largest among its neighbours within ``r_nms``; the original looks at the 50 nearest
neighbours and ignores those farther than r_nms (0.5 m on Oxford and KITTI, 0.3 m on ETH).

Implementation note (no effect on the result): :func:`nms` sorts the points along x and compares
each block of points only with the contiguous run of sorted points whose x lies within ``r_nms``
(processed in fixed-width pieces, as many as the densest block needs), instead of all N^2 pairs.
"""
from __future__ import annotations

import functools

import jax
import jax.numpy as jnp

__all__ = ["nms"]


def _nms_group(x, y, z, s, ids, qx, qy, qz, qs, qid, lo, hi, r2, num_neighbors, window):
    """NMS for a group of G blocks of B query points (sorted by x).

    x, y, z, s, ids: (N,) sorted cloud; q*: (G, B) query blocks; lo, hi: (G,) window of sorted
    positions holding every point within r of the block. Returns (G, B) bool suppressed.
    """
    n = x.shape[0]
    width = jnp.max(hi - lo)
    n_pieces = (width + window - 1) // window
    offs = jnp.arange(window, dtype=jnp.int32)

    def gather(p):
        pos = lo[:, None] + p * window + offs[None, :]                     # (G, W)
        valid = pos < hi[:, None]
        pos = jnp.minimum(pos, n - 1)
        d2 = ((qx[:, :, None] - x[pos][:, None, :]) ** 2
              + (qy[:, :, None] - y[pos][:, None, :]) ** 2
              + (qz[:, :, None] - z[pos][:, None, :]) ** 2)                 # (G, B, W)
        return d2, valid[:, None, :], pos

    def pass_min(p, dmin):
        # distance to the nearest stronger point within r (ties: the lower index is stronger)
        d2, valid, pos = gather(p)
        sj, idj = s[pos][:, None, :], ids[pos][:, None, :]
        stronger = (sj > qs[:, :, None]) | ((sj == qs[:, :, None]) & (idj < qid[:, :, None]))
        cand = jnp.where(valid & stronger & (d2 <= r2), d2, jnp.inf)
        return jnp.minimum(dmin, jnp.min(cand, axis=-1))

    def pass_count(p, cnt):
        # how many points (the query itself included) are strictly closer than that one
        d2, valid, _ = gather(p)
        return cnt + jnp.sum(valid & (d2 < dmin[:, :, None]), axis=-1, dtype=jnp.int32)

    dmin = jax.lax.fori_loop(0, n_pieces, pass_min, jnp.full(qx.shape, jnp.inf, jnp.float32))
    cnt = jax.lax.fori_loop(0, n_pieces, pass_count, jnp.zeros(qx.shape, jnp.int32))
    # suppressed iff the nearest stronger neighbour within r is among the num_neighbors nearest
    return (dmin <= r2) & (cnt < num_neighbors)


@functools.partial(jax.jit, static_argnames=("num_neighbors", "block_size", "window",
                                             "chunk_size"))
def nms(points: jax.Array, scores: jax.Array, radius: float, num_neighbors: int = 50, *,
        block_size: int = 16, window: int = 128, chunk_size: int = 4096) -> jax.Array:
    """Non-maximum suppression of detector attention (REFERENCE.md "Inference protocol").

    A point is kept iff its score is the largest among its ``num_neighbors`` nearest neighbours
    (the point itself counted, as a KD-tree query with ``k = num_neighbors`` returns it) that lie
    within ``radius``: the original looks at the 50 nearest neighbours and ignores those farther
    than r_nms. Ties are broken by index: of equal scores, the lower index counts as larger, so
    exactly one of a group of tied neighbours survives and the result is deterministic.

    Args:
      points: (N, 3) float32, metres.
      scores: (N,) float32, e.g. detector attention.
      radius: r_nms, metres (Oxford/KITTI 0.5, ETH 0.3).
      num_neighbors: k nearest neighbours looked at (static; original 50).
      block_size, window, chunk_size: static tiling (query points per block, window width of
        candidate points per piece, query points per ``lax.map`` step; memory is about
        ``chunk_size * window * 16`` bytes). No effect on the result.

    Returns:
      keep: (N,) bool.
    """
    points = jnp.asarray(points, jnp.float32)
    scores = jnp.asarray(scores, jnp.float32)
    n = points.shape[0]
    b = max(1, min(block_size, n))
    n_blocks = -(-n // b)
    g = max(1, min(chunk_size // b, n_blocks))
    n_groups = -(-n_blocks // g)
    npad = n_groups * g * b

    order = jnp.argsort(points[:, 0], stable=True).astype(jnp.int32)
    ps = points[order]
    x, y, z = ps[:, 0], ps[:, 1], ps[:, 2]
    s = scores[order]
    r = jnp.asarray(radius, jnp.float32)
    r2 = r * r
    # query blocks (padded by repeating the last point; their results are discarded)
    qpos = jnp.minimum(jnp.arange(npad, dtype=jnp.int32), n - 1)
    qx, qy, qz, qs, qid = (a[qpos].reshape(n_groups, g, b) for a in (x, y, z, s, order))
    # window of sorted positions whose x is within r of the block (a little wider: exact
    # distances decide membership)
    margin = r * (1.0 + 1e-5) + 1e-6
    lo = jnp.searchsorted(x, qx[:, :, 0] - margin, side="left").astype(jnp.int32)
    hi = jnp.searchsorted(x, qx[:, :, -1] + margin, side="right").astype(jnp.int32)

    def fn(args):
        return _nms_group(x, y, z, s, order, *args, r2, num_neighbors, window)

    sup = jax.lax.map(fn, (qx, qy, qz, qs, qid, lo, hi))
    keep_sorted = ~sup.reshape(npad)[:n]
    return jnp.zeros((n,), bool).at[order].set(keep_sorted, unique_indices=True)
