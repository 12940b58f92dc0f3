"""Ball query and grouping of cluster points (PointNet++ semantics, as 3DFeat-Net uses them).

Grouped coordinates are ``(p - centre) / r`` (translation and scale normalised, REFERENCE.md
"Clustering"), optionally rotated about z by ``R(-angle)`` into the detector's canonical frame.
"""
from __future__ import annotations

import functools

import jax
import jax.numpy as jnp


def first_true(mask: jax.Array, k: int, piece: int = 64) -> tuple[jax.Array, jax.Array]:
    """Positions of the first ``k`` True entries of each row of ``mask (..., L)``.

    The same as ``searchsorted(cumsum(mask), arange(1, k + 1), side="left")``, which XLA:CPU runs
    slowly (a cumulative sum over a long axis, then a scalar binary search per target: 0.21 s
    against 0.07 s for this on (16,384 x 1,280) rows). Here the row is cut into pieces of
    ``piece`` entries: the running count inside each piece is one small matrix product with an
    upper-triangular matrix of ones (bfloat16 0/1 operands, float32 accumulation: exact integers
    <= 256); target ``j`` (0-based) lies in the first piece whose cumulative total exceeds ``j``,
    and its offset there is the number of that piece's entries whose running count is <=
    ``j - (True entries of the pieces before)``.

    Args:
      mask: (..., L) bool.
      k: how many positions per row (static).
      piece: entries per piece (static, <= 256; no effect on the result).

    Returns:
      positions (..., k) int32, ascending, ``L`` where a row has fewer than ``k`` True entries;
      totals (...,) int32, the number of True entries of each row.
    """
    if not 1 <= piece <= 256:
        raise ValueError(f"first_true: piece must be in [1, 256], got {piece}")
    *lead, n = mask.shape
    p = -(-n // piece)
    if p * piece != n:   # pad with False entries, which are never selected
        mask = jnp.pad(mask, [(0, 0)] * len(lead) + [(0, p * piece - n)])
    x = mask.astype(jnp.bfloat16).reshape(*lead, p, piece)
    upper = jnp.triu(jnp.ones((piece, piece), jnp.bfloat16))
    local = jnp.dot(x, upper, preferred_element_type=jnp.float32).astype(jnp.int32)  # (.., p, piece)
    tot = local[..., -1]
    cum = jnp.cumsum(tot, axis=-1)                                 # inclusive, (..., p)
    j = jnp.arange(k, dtype=jnp.int32)
    kj = jnp.sum(cum[..., None, :] <= j[:, None], axis=-1, dtype=jnp.int32)   # (..., k)
    kc = jnp.minimum(kj, p - 1)
    before = jnp.take_along_axis(cum - tot, kc, axis=-1)
    rows = jnp.take_along_axis(local, kc[..., None], axis=-2)     # (..., k, piece)
    inside = jnp.sum(rows <= (j - before)[..., None], axis=-1, dtype=jnp.int32)
    return jnp.where(kj >= p, n, kc * piece + inside), cum[..., -1]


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
        points = points[perm]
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
