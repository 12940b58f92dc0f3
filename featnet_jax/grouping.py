"""Ball query and grouping of cluster points (PointNet++ semantics, as 3DFeat-Net uses them).

Grouped coordinates are ``(p - centre) / r`` (translation and scale normalised, REFERENCE.md
"Clustering"), optionally rotated about z by ``R(-angle)`` into the detector's canonical frame.
One :func:`ball_query` serves training (a few FPS centres, every centre against every point) and
inference (every point a centre: ``prune=True`` compares each block of centres only with the
points near it, with the same result).
"""
from __future__ import annotations

import functools

import jax
import jax.numpy as jnp


def _bits_below(words: jax.Array, pos: jax.Array) -> jax.Array:
    """Number of set bits of ``words`` (uint32) at positions below ``pos`` (int32 in [0, 32])."""
    below = jnp.where(pos >= 32, jnp.uint32(0xFFFFFFFF),
                      (jnp.uint32(1) << jnp.clip(pos, 0, 31).astype(jnp.uint32)) - jnp.uint32(1))
    return jax.lax.population_count(words & below).astype(jnp.int32)


def _search_sorted_right(cum: jax.Array, targets: jax.Array) -> jax.Array:
    """Per row, the number of entries of ``cum (..., W)`` (non-decreasing) that are <=
    ``targets (..., k)``: a binary search of ceil(log2(W + 1)) gathers of (..., k) entries."""
    w = cum.shape[-1]
    lo = jnp.zeros(targets.shape, jnp.int32)
    hi = jnp.full(targets.shape, w, jnp.int32)
    for _ in range(max(1, int(w).bit_length())):
        mid = (lo + hi) // 2
        go = jnp.take_along_axis(cum, jnp.minimum(mid, w - 1), axis=-1) <= targets
        go = go & (mid < w)
        lo = jnp.where(go, mid + 1, lo)
        hi = jnp.where(go, hi, mid)
    return lo


def first_true(mask: jax.Array, k: int) -> tuple[jax.Array, jax.Array]:
    """Positions of the first ``k`` True entries of each row of ``mask (..., L)``.

    The same as ``searchsorted(cumsum(mask), arange(1, k + 1), side="left")``, which XLA:CPU runs
    slowly (a cumulative sum over a long axis, then a scalar binary search per target). Here each
    row is packed into 32-bit words (one pass over the mask, which XLA fuses with the comparison
    that makes it, so the mask itself is never stored); a cumulative count of the words' set bits
    (``population_count``, a small exact float32 product with a triangular matrix of ones) gives
    by binary search the word that holds target ``j`` (0-based), and a 5-step binary search over
    the bits of that word, by population counts of its low bits, gives the offset. In the train
    step's ball query (18 clouds x 512 centres x 4,096 points) this was 4.7x faster than cutting
    rows into 64-entry pieces with a running count per piece (129 vs 609 ms, interleaved runs).

    Args:
      mask: (..., L) bool.
      k: how many positions per row (static).

    Returns:
      positions (..., k) int32, ascending, ``L`` where a row has fewer than ``k`` True entries;
      totals (...,) int32, the number of True entries of each row.
    """
    *lead, n = mask.shape
    w = -(-n // 32)
    if w * 32 != n:   # pad with False entries, which are never selected
        mask = jnp.pad(mask, [(0, 0)] * len(lead) + [(0, w * 32 - n)])
    bit = jnp.arange(32, dtype=jnp.uint32)
    words = jnp.sum(mask.reshape(*lead, w, 32).astype(jnp.uint32) << bit, axis=-1,
                    dtype=jnp.uint32)                                  # (..., W), distinct bits
    pop = jax.lax.population_count(words).astype(jnp.int32)
    upper = jnp.triu(jnp.ones((w, w), jnp.float32))                    # sums <= L < 2**24: exact
    cum = jnp.dot(pop.astype(jnp.float32), upper).astype(jnp.int32)   # inclusive, (..., W)
    total = cum[..., -1]
    j = jnp.broadcast_to(jnp.arange(k, dtype=jnp.int32), (*lead, k))
    wj = jnp.minimum(_search_sorted_right(cum, j), w - 1)            # word of target j
    rank = j - jnp.take_along_axis(cum - pop, wj, axis=-1)            # 0-based, inside the word
    v = jnp.take_along_axis(words, wj, axis=-1)
    lo, hi = jnp.zeros_like(rank), jnp.full_like(rank, 31)            # smallest b with
    for _ in range(5):                                                # bits_below(v, b+1) > rank
        mid = (lo + hi) // 2
        go = _bits_below(v, mid + 1) <= rank
        lo = jnp.where(go, mid + 1, lo)
        hi = jnp.where(go, hi, mid)
    return jnp.where(j < total[..., None], wj * 32 + lo, n), total


def _padded_ball(idx: jax.Array, total: jax.Array, nsample: int) -> tuple[jax.Array, jax.Array]:
    """``idx (..., nsample)``: the first in-radius points of each ball (entries past the ball's
    ``total (...)`` in-radius points are arbitrary) -> PointNet++ indices, padded by repeating the
    first one found, all -1 for an empty ball; and the counts ``min(total, nsample)`` int32."""
    count = jnp.minimum(total, nsample).astype(jnp.int32)
    slot = jnp.arange(nsample, dtype=jnp.int32)
    idx = jnp.where(slot < count[..., None], idx, idx[..., :1])   # pad with the first found
    idx = jnp.where(count[..., None] > 0, idx, -1)
    return idx.astype(jnp.int32), count


def _ball_query_chunk(xyz_t, cx, cy, cz, r2, nsample):
    """Deterministic ball query for a chunk of C centres, against all N points.

    xyz_t: (3, N) points (separate coordinate rows); cx, cy, cz: (C,). Returns (C, nsample) int32
    indices and (C,) int32 counts (:func:`_padded_ball`).
    """
    x, y, z = xyz_t[0], xyz_t[1], xyz_t[2]
    d2 = ((x[None, :] - cx[:, None]) ** 2 + (y[None, :] - cy[:, None]) ** 2
          + (z[None, :] - cz[:, None]) ** 2)
    idx, total = first_true(d2 <= r2, nsample)            # (C, nsample), N past the count
    return _padded_ball(idx, total, nsample)


def _ball_query_dense(points, centres, radius, nsample, chunk_size):
    """Every centre against every point, ``chunk_size`` centres at a time (``lax.map``)."""
    m = centres.shape[0]
    r2 = jnp.asarray(radius, jnp.float32) ** 2
    xyz_t = points.T
    c = min(chunk_size, m)
    n_chunks = -(-m // c)
    pad = n_chunks * c - m
    cen = jnp.pad(centres, ((0, pad), (0, 0))) if pad else centres
    cen = cen.reshape(n_chunks, c, 3)
    fn = lambda cc: _ball_query_chunk(xyz_t, cc[:, 0], cc[:, 1], cc[:, 2], r2, nsample)
    if n_chunks == 1:
        return fn(cen[0])
    idx, count = jax.lax.map(fn, cen)
    return idx.reshape(n_chunks * c, nsample)[:m], count.reshape(n_chunks * c)[:m]


_XBITS = 24          # x quantisation of the sort key: row * 2**25 + x_q, x_q < 2**24 + 1


def _row_keys(xyz, ymin, row_h, xmin, xq, max_rows):
    """Row (strip along y of height ``row_h``) of each point of ``xyz (N, 3)``, and its sort
    key ``row * 2**(_XBITS + 1) + x quantised by xq``: (N,) int32 each."""
    row = jnp.clip(jnp.floor((xyz[:, 1] - ymin) / row_h), 0, max_rows - 1).astype(jnp.int32)
    xk = jnp.clip(jnp.floor((xyz[:, 0] - xmin) / xq), 0, 2 ** _XBITS).astype(jnp.int32)
    return row, row * (2 ** (_XBITS + 1)) + xk


def _ball_query_pruned(points, centres, radius, nsample, capacity, block_size, max_rows,
                       group_size):
    """The dense ball query's result, comparing each centre only with candidate points near it.

    Points and centres are sorted by (row, x), rows being strips of height >= r along y; a block
    of up to ``block_size`` centres of one row needs only the points of the rows above, at and
    below it whose x lies within r of the block: three contiguous runs of the sorted points,
    ``capacity`` candidates in all, put in index order by one sort per block. Returns
    (indices (M, nsample), counts (M,), overflow ()): where some block has more candidates than
    ``capacity``, ``overflow`` is True and the result is invalid (the caller falls back).
    """
    n, m = points.shape[0], centres.shape[0]
    b, cap, rmax = block_size, capacity, max_rows
    r = jnp.asarray(radius, jnp.float32)
    r2 = r * r
    both = jnp.concatenate([points, centres])
    lo_xyz, hi_xyz = jnp.min(both, axis=0), jnp.max(both, axis=0)
    row_h = jnp.maximum(r, (hi_xyz[1] - lo_xyz[1]) / (rmax - 1)) * (1 + 1e-6)
    xq = jnp.maximum((hi_xyz[0] - lo_xyz[0]) / 2 ** _XBITS, 1e-30)
    _, pkey = _row_keys(points, lo_xyz[1], row_h, lo_xyz[0], xq, rmax)
    crow, ckey = _row_keys(centres, lo_xyz[1], row_h, lo_xyz[0], xq, rmax)
    porder = jnp.argsort(pkey, stable=True).astype(jnp.int32)
    pkey_s = pkey[porder]
    corder = jnp.argsort(ckey, stable=True).astype(jnp.int32)
    crow_s = crow[corder]
    # blocks of up to b centres that never straddle two rows
    rows = jnp.arange(rmax + 1, dtype=jnp.int32)
    rstart = jnp.searchsorted(crow_s, rows, side="left").astype(jnp.int32)
    nblk_row = (rstart[1:] - rstart[:-1] + b - 1) // b
    blk_off = jnp.concatenate([jnp.zeros((1,), jnp.int32), jnp.cumsum(nblk_row)[:-1]])
    t = jnp.arange(m, dtype=jnp.int32)
    pos_in_row = t - rstart[crow_s]
    bid = blk_off[crow_s] + pos_in_row // b
    nb = -(-m // b) + rmax
    ng = -(-nb // group_size)
    nb = ng * group_size
    table = jnp.full((nb, b), -1, jnp.int32).at[bid, pos_in_row % b].set(corder)
    brow = jnp.full((nb,), -10, jnp.int32).at[bid].set(crow_s)
    valid_c = table >= 0
    cx = centres[jnp.maximum(table, 0), 0]
    margin = r * 1e-5 + 1e-6
    bx_lo = jnp.min(jnp.where(valid_c, cx, jnp.inf), axis=1) - r - margin
    bx_hi = jnp.max(jnp.where(valid_c, cx, -jnp.inf), axis=1) + r + margin
    k_lo = jnp.clip(jnp.floor((bx_lo - lo_xyz[0]) / xq) - 2, 0, 2 ** _XBITS).astype(jnp.int32)
    k_hi = jnp.clip(jnp.floor((bx_hi - lo_xyz[0]) / xq) + 2, 0, 2 ** _XBITS).astype(jnp.int32)
    los, lens = [], []
    for d in (-1, 0, 1):
        rr = brow + d
        ok = (rr >= 0) & (rr < rmax)
        base = jnp.clip(rr, 0, rmax - 1) * (2 ** (_XBITS + 1))
        lo = jnp.searchsorted(pkey_s, base + k_lo, side="left").astype(jnp.int32)
        hi = jnp.searchsorted(pkey_s, base + k_hi, side="right").astype(jnp.int32)
        los.append(lo)
        lens.append(jnp.where(ok, jnp.maximum(hi - lo, 0), 0))
    total = lens[0] + lens[1] + lens[2]
    overflow = jnp.any(total > cap)
    # candidate slots: the three runs one after another, then sorted into index order
    s = jnp.arange(cap, dtype=jnp.int32)[None, :]
    l0, l1 = lens[0][:, None], lens[1][:, None]
    spos = jnp.where(s < l0, los[0][:, None] + s,
                     jnp.where(s < l0 + l1, los[1][:, None] + s - l0,
                               los[2][:, None] + s - l0 - l1))
    cand = jnp.where(s < total[:, None], porder[jnp.clip(spos, 0, n - 1)], n)
    cand = jnp.sort(cand, axis=1)                              # (nb, cap), index order
    far = jnp.full((1, 3), 1e18, jnp.float32)
    pts_pad = jnp.concatenate([points, far])

    def group(args):
        tab, cnd = args                                        # (G, b), (G, cap)
        c = centres[jnp.maximum(tab, 0)]                       # (G, b, 3)
        p = pts_pad[cnd]                                       # (G, cap, 3)
        d2 = ((c[:, :, None, 0] - p[:, None, :, 0]) ** 2
              + (c[:, :, None, 1] - p[:, None, :, 1]) ** 2
              + (c[:, :, None, 2] - p[:, None, :, 2]) ** 2)    # (G, b, cap)
        slot, total = first_true(d2 <= r2, nsample)
        idx = jnp.take_along_axis(cnd[:, None, :], jnp.minimum(slot, cap - 1), axis=-1)
        return _padded_ball(idx, total, nsample)

    idx, cnt = jax.lax.map(group, (table.reshape(ng, group_size, b),
                                   cand.reshape(ng, group_size, cap)))
    dest = jnp.where(valid_c, table, m).reshape(-1)
    out_idx = jnp.full((m, nsample), -1, jnp.int32).at[dest].set(
        idx.reshape(-1, nsample), mode="drop", unique_indices=True)
    out_cnt = jnp.zeros((m,), jnp.int32).at[dest].set(cnt.reshape(-1), mode="drop",
                                                      unique_indices=True)
    return out_idx, out_cnt, overflow


@functools.partial(jax.jit, static_argnames=("nsample", "chunk_size", "prune", "capacity",
                                             "block_size", "max_rows", "group_size"))
def ball_query(points: jax.Array, centres: jax.Array, radius: float, nsample: int,
               key: jax.Array | None = None, chunk_size: int = 1024, *, prune: bool = False,
               capacity: int = 1280, block_size: int = 64, max_rows: int = 32,
               group_size: int = 16) -> tuple[jax.Array, jax.Array]:
    """Up to ``nsample`` points within ``radius`` of each centre.

    Without a key: PointNet++ semantics, the first ``nsample`` in-radius points in index order,
    padded by repeating the first one found. With a key: a uniformly random subset of the
    in-radius points (the cloud is randomly permuted once, then the first ``nsample`` in the
    permuted order are taken, which is what the original's input shuffling achieves), padded the
    same way. Squared distances are compared with ``<= radius**2``, computed per coordinate so
    that a centre that is one of the points has distance exactly 0 and is in its own ball.

    Two ways to the same result: by default every centre is compared with all N points,
    ``chunk_size`` centres at a time; with ``prune`` (faster for many centres, e.g. every point
    of a cloud at inference) each block of ``block_size`` centres is compared only with the
    points near it (:func:`_ball_query_pruned`), and where a block has more than ``capacity``
    candidate points (very dense clouds) the dense comparison is used instead, so the result
    never changes. Under ``vmap`` both paths of ``prune`` run (``lax.cond`` becomes a select).

    Args:
      points: (N, 3) float32, metres.
      centres: (M, 3) float32, metres.
      radius: ball radius, metres (paper 2.0).
      nsample: points per ball (static; original 64).
      key: optional PRNG key for the random subset.
      chunk_size: centres compared with all points at once (static; bounds memory to
        ~chunk_size * N * 12 bytes, no effect on the result).
      prune: compare each centre only with nearby points (static; no effect on the result).
      capacity, block_size, max_rows, group_size: static tiling of ``prune`` (candidate points
        per block, centres per block, strips along y, blocks per ``lax.map`` step; memory ~
        group_size * block_size * capacity * 12 bytes; no effect on the result).

    Returns:
      indices: (M, nsample) int32 into ``points``; rows of empty balls are all -1.
      counts: (M,) int32, number of distinct valid indices per ball (min(in-radius, nsample));
        0 for an empty ball.
    """
    points = jnp.asarray(points, jnp.float32)
    centres = jnp.asarray(centres, jnp.float32)
    if points.ndim != 2 or points.shape[-1] != 3:
        raise ValueError(f"ball_query: points must be (N, 3), got {points.shape}")
    if centres.ndim != 2 or centres.shape[-1] != 3:
        raise ValueError(f"ball_query: centres must be (M, 3), got {centres.shape}")
    perm = None
    if key is not None:
        perm = jax.random.permutation(key, points.shape[0]).astype(jnp.int32)
        # stored once: fused into the distance computation, the gather ran per (centre, point)
        # pair (2.7x slower ball query in the train step)
        points = jax.lax.optimization_barrier(points[perm])
    if prune:
        idx, count, overflow = _ball_query_pruned(points, centres, radius, nsample, capacity,
                                                  block_size, max_rows, group_size)
        idx, count = jax.lax.cond(
            overflow, lambda: _ball_query_dense(points, centres, radius, nsample, chunk_size),
            lambda: (idx, count))
    else:
        idx, count = _ball_query_dense(points, centres, radius, nsample, chunk_size)
    if perm is not None:
        idx = jnp.where(idx >= 0, perm[jnp.maximum(idx, 0)], -1)
    return idx, count


def rotate_z(xyz: jax.Array, angle: jax.Array) -> jax.Array:
    """Rotate by ``angle`` radians about z (counter-clockwise, right-handed).

    Args:
      xyz: (..., 3).
      angle: broadcastable to xyz[..., 0], radians.

    Returns:
      (..., 3): ``R_z(angle) @ p`` for each point.
    """
    c, s = jnp.cos(angle), jnp.sin(angle)
    x, y, z = xyz[..., 0], xyz[..., 1], xyz[..., 2]
    return jnp.stack([c * x - s * y, s * x + c * y, z], axis=-1)


def group_points(points: jax.Array, centres: jax.Array, indices: jax.Array, radius: float,
                 angles: jax.Array | None = None) -> jax.Array:
    """Gather ball members as normalised local coordinates.

    Args:
      points: (N, 3) float32, metres.
      centres: (M, 3) float32, metres.
      indices: (M, nsample) int32 from :func:`ball_query` (-1 = empty ball).
      radius: ball radius, metres; coordinates are divided by it.
      angles: optional (M,) radians; the cluster is rotated by ``R(-angle)`` about z (into the
        canonical frame of the descriptor).

    Returns:
      (M, nsample, 3) float32 ``(p - c) / r`` (rotated); rows of empty balls are zeros.
    """
    valid = indices >= 0
    g = points[jnp.maximum(indices, 0)] - centres[:, None, :]
    g = g * (1.0 / radius)
    if angles is not None:
        g = rotate_z(g, -angles[:, None])
    return jnp.where(valid[..., None], g, 0.0)
