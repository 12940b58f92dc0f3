"""Ball query and grouping of cluster points (PointNet++ semantics, as 3DFeat-Net uses them).

Grouped coordinates are ``(p - centre) / r`` (translation and scale normalised, REFERENCE.md
"Clustering"), optionally rotated about z by ``R(-angle)`` into the detector's canonical frame.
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


def _ball_query_chunk(xyz_t, cx, cy, cz, r2, nsample):
    """Deterministic ball query for a chunk of C centres.

    xyz_t: (3, N) points (separate coordinate rows); cx, cy, cz: (C,). Returns (C, nsample) int32
    indices (first nsample in-radius points in index order, padded with the first; -1 when
    empty) and (C,) int32 counts (number of distinct valid indices, <= nsample).
    """
    x, y, z = xyz_t[0], xyz_t[1], xyz_t[2]
    d2 = ((x[None, :] - cx[:, None]) ** 2 + (y[None, :] - cy[:, None]) ** 2
          + (z[None, :] - cz[:, None]) ** 2)
    idx, total = first_true(d2 <= r2, nsample)            # (C, nsample), N past the count
    count = jnp.minimum(total, nsample).astype(jnp.int32)
    slot = jnp.arange(nsample, dtype=jnp.int32)[None, :]
    idx = jnp.where(slot < count[:, None], idx, idx[:, :1])  # pad with the first found
    idx = jnp.where(count[:, None] > 0, idx, -1)
    return idx, count


@functools.partial(jax.jit, static_argnames=("nsample", "chunk_size"))
def ball_query(points: jax.Array, centres: jax.Array, radius: float, nsample: int,
               key: jax.Array | None = None, chunk_size: int = 1024):
    """Up to ``nsample`` points within ``radius`` of each centre.

    Without a key: PointNet++ semantics, the first ``nsample`` in-radius points in index order,
    padded by repeating the first one found. With a key: a uniformly random subset of the
    in-radius points (the cloud is randomly permuted once, then the first ``nsample`` in the
    permuted order are taken, which is what the original's input shuffling achieves), padded the
    same way. Squared distances are compared with ``<= radius**2``, computed per coordinate so
    that a centre that is one of the points has distance exactly 0 and is in its own ball.

    Args:
      points: (N, 3) float32, metres.
      centres: (M, 3) float32, metres.
      radius: ball radius, metres (paper 2.0).
      nsample: points per ball (static; original 64).
      key: optional PRNG key for the random subset.
      chunk_size: centres processed at once (static; bounds memory to ~chunk_size * N * 12 bytes,
        no effect on the result).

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
    n = points.shape[0]
    m = centres.shape[0]
    perm = None
    if key is not None:
        perm = jax.random.permutation(key, n).astype(jnp.int32)
        # stored once: fused into the distance computation, the gather ran per (centre, point)
        # pair (2.7x slower ball query in the train step)
        points = jax.lax.optimization_barrier(points[perm])
    r2 = jnp.asarray(radius, jnp.float32) ** 2
    xyz_t = points.T
    c = min(chunk_size, m)
    n_chunks = -(-m // c)
    pad = n_chunks * c - m
    cen = jnp.pad(centres, ((0, pad), (0, 0))) if pad else centres
    cen = cen.reshape(n_chunks, c, 3)
    fn = lambda cc: _ball_query_chunk(xyz_t, cc[:, 0], cc[:, 1], cc[:, 2], r2, nsample)
    if n_chunks == 1:
        idx, count = fn(cen[0])
    else:
        idx, count = jax.lax.map(fn, cen)
        idx = idx.reshape(n_chunks * c, nsample)[:m]
        count = count.reshape(n_chunks * c)[:m]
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
