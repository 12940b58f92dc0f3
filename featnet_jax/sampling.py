"""Iterative farthest point sampling (FPS) of cluster centres.

3DFeat-Net (Yew & Lee, ECCV 2018, Sec. 4) samples K = 512 cluster centres per training cloud with
FPS, the first centre being point 0 (as PointNet++'s sampling op does).
"""
from __future__ import annotations

import functools

import jax
import jax.numpy as jnp


@functools.partial(jax.jit, static_argnames=("k",))
def farthest_point_sample(points: jax.Array, k: int) -> jax.Array:
    """Iterative farthest point sampling starting at index 0.

    At each step the point whose squared distance to the set chosen so far is largest is added
    (ties: the lowest index, as ``argmax``).

    Args:
      points: (N, 3) float32, metres.
      k: number of samples (static), 1 <= k; if k > N indices repeat once all points are chosen.

    Returns:
      (k,) int32 indices into ``points``; ``indices[0] == 0``.
    """
    points = jnp.asarray(points, jnp.float32)
    if points.ndim != 2 or points.shape[-1] != 3:
        raise ValueError(f"farthest_point_sample: points must be (N, 3), got {points.shape}")
    x, y, z = points[:, 0], points[:, 1], points[:, 2]
    n = points.shape[0]
    iota = jnp.arange(n, dtype=jnp.int32)

    def body(i, carry):
        min_d2, idx, last = carry
        d2 = (x - x[last]) ** 2 + (y - y[last]) ** 2 + (z - z[last]) ** 2
        min_d2 = jnp.minimum(min_d2, d2)
        # argmax as two plain reductions (max, then the lowest index holding it): XLA:CPU
        # vectorises these, not the (value, index) pair reduction of argmax (18 clouds x 4,096
        # points x 511 steps: 94 vs 144 ms)
        top = jnp.max(min_d2)
        nxt = jnp.min(jnp.where(min_d2 == top, iota, n)).astype(jnp.int32)
        return min_d2, idx.at[i].set(nxt), nxt

    init = (jnp.full((n,), jnp.inf, jnp.float32), jnp.zeros((k,), jnp.int32), jnp.int32(0))
    _, idx, _ = jax.lax.fori_loop(1, k, body, init)
    return idx
