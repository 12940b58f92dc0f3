"""Clusters packed by occupancy: the same training computation on fewer rows.

A ball query returns ``nsample`` slots per cluster, and a cluster with ``c < nsample`` in-radius
points fills slots ``c..nsample-1`` with copies of its first point (PointNet++ semantics, which
the original keeps). In training clouds of 4,096 points most clusters are far from full (the
simulator's: 21 of 64 points on average), so most of the per-point layers' work is on copies.
Copies change nothing a max-pool sees, and BatchNorm's batch statistics only count them: so the
clusters are sorted by their count and cut into *tiers* of equal capacity ``cap`` (e.g. 64, 56,
..., 8 slots), each slot weighted by how many dense slots it stands for (slot 0 of a cluster with
``c`` points: ``1 + nsample - c``). The networks then compute exactly the dense function (the
same BatchNorm moments, max-pools, outputs and gradients, up to float summation order) on
``sum(n_t * cap_t)`` rows instead of ``clusters * nsample``.

The tier sizes are static (compiled shapes); :func:`plan_tiers` picks them from the counts of a
few batches, with a margin, and :func:`pack_clusters` reports whether a batch fits (the train
step falls back to the dense layout when it does not).
"""
from __future__ import annotations

import functools
import math
from typing import Sequence

import flax.struct
import jax
import jax.numpy as jnp
import numpy as np

from featnet_jax.grouping import rotate_z

TierSizes = tuple[tuple[int, int], ...]   # ((capacity, number of clusters), ...), capacity desc.


@flax.struct.dataclass
class Tiers:
    """Per-point data of G clusters in tiers (clusters in tier order, see :func:`pack_clusters`).

    rows: (R, C), R = sum of n_t * cap_t: tier by tier, cluster by cluster, ``cap_t`` slots each.
    weights: (R,) float32, the number of dense slots each row stands for (0 for slots past a
      cluster's count); None = every row counts once.
    sizes: static ((cap_t, n_t), ...), capacities descending.
    """

    rows: jax.Array
    weights: jax.Array | None
    sizes: TierSizes = flax.struct.field(pytree_node=False)

    @property
    def num_clusters(self) -> int:
        return sum(n for _, n in self.sizes)

    @property
    def channels(self) -> int:
        return self.rows.shape[-1]

    def map(self, fn) -> "Tiers":
        """``fn`` applied to the rows (a per-point operation): (R, C) -> (R, C')."""
        return self.replace(rows=fn(self.rows))

    def parts(self, rows: jax.Array | None = None) -> list[jax.Array]:
        """``rows (R, ...)`` (default: this tiers' rows) cut into ``(n_t, cap_t, ...)`` views."""
        rows = self.rows if rows is None else rows
        pieces = cut_rows(rows, tuple(n * cap for cap, n in self.sizes))
        return [p.reshape((n, cap) + rows.shape[1:]) for p, (cap, n) in zip(pieces, self.sizes)]

    def split(self, per_cluster: jax.Array) -> list[jax.Array]:
        """``per_cluster (G, ...)`` in tier order -> one ``(n_t, ...)`` slice per tier."""
        out, start = [], 0
        for _, n in self.sizes:
            out.append(per_cluster[start:start + n])
            start += n
        return out

    def broadcast(self, per_cluster: jax.Array) -> jax.Array:
        """``per_cluster (G, ...)`` in tier order -> ``(R, ...)``, each cluster's value on each of
        its rows."""
        return jnp.concatenate([jnp.repeat(v, cap, axis=0)
                                for v, (cap, _) in zip(self.split(per_cluster), self.sizes)])

    def moments(self) -> tuple[jax.Array, jax.Array]:
        """``E[x]``, ``E[x^2]`` (C,) over the rows of the dense layout (weighted by slot)."""
        x = self.rows
        if self.weights is None:
            return jnp.mean(x, axis=0), jnp.mean(jnp.square(x), axis=0)
        w = self.weights[:, None]
        total = jnp.sum(w)
        # weighted column sums as reductions: XLA:CPU ran ``w @ x`` (a (1, R) @ (R, C) product)
        # at ~1 GFLOP/s
        return jnp.sum(w * x, axis=0) / total, jnp.sum(w * (x * x), axis=0) / total

    def pool(self, use_max: jax.Array | None = None) -> jax.Array:
        """Max over each cluster's slots -> ``(G, C)`` in tier order; where ``use_max (C,)`` is
        False, the min instead."""
        out = []
        for p in self.parts():
            mx = jnp.max(p, axis=-2)
            out.append(mx if use_max is None else jnp.where(use_max, mx, jnp.min(p, axis=-2)))
        return jnp.concatenate(out)


@functools.partial(jax.custom_vjp, nondiff_argnums=(1,))
def cut_rows(rows: jax.Array, lengths: tuple[int, ...]) -> tuple[jax.Array, ...]:
    """``rows (R, ...)`` cut into consecutive pieces of ``lengths`` rows (static, summing to R).

    Same as slicing; the gradient concatenates the pieces' cotangents in one pass. (Slices'
    own transposes pad each cotangent to R rows and add them: with a tier's several uses, XLA:CPU
    fused ~28 padded operands into one pass that tested every operand for every element.)
    """
    out, start = [], 0
    for n in lengths:
        out.append(jax.lax.slice_in_dim(rows, start, start + n, axis=0))
        start += n
    return tuple(out)


def _cut_rows_fwd(rows, lengths):
    return cut_rows(rows, lengths), None


def _cut_rows_bwd(lengths, _, cotangents):
    return (jnp.concatenate(cotangents, axis=0),)


cut_rows.defvjp(_cut_rows_fwd, _cut_rows_bwd)


def slot_weights(counts: jax.Array, capacity: int, nsample: int) -> jax.Array:
    """``counts (n,)`` in-radius points (<= nsample) -> ``(n, capacity)`` float32 multiplicities.

    Slots ``0..max(c, 1)-1`` are real (an empty ball has one all-zero slot); slot 0 also stands
    for the ``nsample - max(c, 1)`` copies of it that fill the dense layout.
    """
    m = jnp.maximum(counts, 1)[:, None]
    s = jnp.arange(capacity, dtype=jnp.int32)[None, :]
    return ((s < m).astype(jnp.float32)
            + jnp.where(s == 0, (nsample - m).astype(jnp.float32), 0.0))


def pack_clusters(grouped: jax.Array, counts: jax.Array, sizes: TierSizes
                  ) -> tuple[Tiers, jax.Array, jax.Array]:
    """Sort clusters by count (descending) and cut them into tiers.

    Args:
      grouped: (G, ns, 3) float32 clusters as the ball query filled them (slots past a cluster's
        count repeat its slot 0).
      counts: (G,) int32 in-radius points per cluster (<= ns).
      sizes: ((cap_t, n_t), ...) with descending caps and sum of n_t = G (:func:`plan_tiers`).

    Returns:
      tiers: the clusters in tier order (``order``), slot weights set.
      order: (G,) int32, tier position -> cluster index.
      fits: () bool, whether every cluster's count is within its tier's capacity; when False
        the tiers do not hold the batch (use the dense layout).
    """
    g, ns = grouped.shape[0], grouped.shape[1]
    check_sizes(sizes, g, ns)
    order = jnp.argsort(-counts, stable=True).astype(jnp.int32)
    sorted_counts = counts[order]
    rows, weights, fits, start = [], [], jnp.bool_(True), 0
    for cap, n in sizes:
        ids = order[start:start + n]
        rows.append(grouped[ids, :cap].reshape(n * cap, grouped.shape[-1]))
        weights.append(slot_weights(sorted_counts[start:start + n], cap, ns).reshape(-1))
        fits = fits & (sorted_counts[start] <= cap)   # the tier's largest cluster
        start += n
    return Tiers(jnp.concatenate(rows), jnp.concatenate(weights), tuple(sizes)), order, fits


def unpack(per_cluster: jax.Array, order: jax.Array) -> jax.Array:
    """``per_cluster (G, ...)`` in tier order -> cluster order (inverse of ``order``)."""
    inverse = jnp.zeros_like(order).at[order].set(jnp.arange(order.shape[0], dtype=order.dtype))
    return per_cluster[inverse]


def rotate_tiers(tiers: Tiers, angles: jax.Array) -> Tiers:
    """Rotate each cluster's ``(x, y, z)`` rows by ``R(-angle)`` about z; ``angles (G,)``
    radians in tier order (the descriptor's canonical frame, as ``grouping.group_points``)."""
    return tiers.map(lambda r: rotate_z(r, -tiers.broadcast(angles)))


def check_sizes(sizes: TierSizes, num_clusters: int, nsample: int) -> None:
    """Raise ValueError unless ``sizes`` is a valid tier plan for G clusters of ns slots."""
    if not sizes:
        raise ValueError("tier sizes: empty")
    caps = [c for c, _ in sizes]
    if any(not 1 <= c <= nsample for c in caps) or any(a <= b for a, b in zip(caps, caps[1:])):
        raise ValueError(f"tier sizes {sizes}: capacities must be descending within "
                         f"[1, nsample={nsample}]")
    if any(n <= 0 for _, n in sizes) or sum(n for _, n in sizes) != num_clusters:
        raise ValueError(f"tier sizes {sizes}: cluster numbers must be positive and sum to "
                         f"{num_clusters}")


def plan_tiers(counts: np.ndarray, nsample: int, step: int = 8, margin: float = 0.03
               ) -> TierSizes:
    """Tier sizes for batches like the ones whose cluster counts are given.

    Capacities ``nsample, nsample - step, ..., step`` (then dropped where empty); the
    ``N_t`` largest clusters go to the tiers with capacity >= cap_t, with ``N_t`` the largest
    fraction over the sample batches of clusters with more than cap_t points, plus ``margin``
    (fraction of all clusters) so that other batches fit too.

    Args:
      counts: (batches, G) int in-radius points of every cluster of a few sample batches.
      nsample: slots per cluster.
      step: capacity step (slots).
      margin: safety margin, as a fraction of G, added to each tier boundary.

    Returns:
      ((cap, n), ...) with descending capacities and sum of n = G.
    """
    counts = np.asarray(counts)
    if counts.ndim != 2 or counts.shape[1] == 0:
        raise ValueError(f"plan_tiers: counts must be (batches, clusters), got {counts.shape}")
    if not 1 <= step <= nsample:
        raise ValueError(f"plan_tiers: step must be in [1, nsample={nsample}] slots, got {step}")
    if not 0.0 <= margin <= 1.0:
        raise ValueError(f"plan_tiers: margin must be a fraction in [0, 1], got {margin}")
    g = counts.shape[1]
    caps = list(range(nsample, 0, -step))
    # fraction of clusters with more than cap points, worst sample batch, plus the margin
    need = [min(1.0, float(np.max(np.mean(counts > c, axis=1))) + (margin if c < nsample else 0))
            for c in caps]
    bounds = [min(g, math.ceil(f * g)) for f in need] + [g]
    bounds = np.maximum.accumulate(bounds).tolist()
    sizes = [(c, bounds[i + 1] - bounds[i]) for i, c in enumerate(caps)]
    return tuple((c, n) for c, n in sizes if n > 0)


def dense_fraction(sizes: Sequence[tuple[int, int]], nsample: int) -> float:
    """Rows of the tiers over rows of the dense layout (the per-point work that remains)."""
    g = sum(n for _, n in sizes)
    return sum(c * n for c, n in sizes) / (g * nsample)
