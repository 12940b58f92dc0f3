"""Cluster orientation about z: the detector's learned angle, or a geometric one.

3DFeat-Net (Yew & Lee, ECCV 2018, Sec. 3.2) learns an orientation per cluster with the detector and
rotates the cluster by ``R(-theta)`` before describing it, so that the descriptor is invariant to
yaw. ``FeatNetConfig.orientation`` chooses where ``theta`` comes from:

* ``"learned"`` (the paper): the detector's orientation head, ``atan2(v1, v0)``;
* ``"pca"``: the principal axis of the cluster's horizontal spread, signed by the third moment
  along it. It is yaw-equivariant by construction (rotating the cluster by ``phi`` adds ``phi``),
  needs no training, and was measured to transfer from simulated to real Oxford scans far better
  than the learned angle (BUILD_NOTES.md).
"""
from __future__ import annotations

import jax
import jax.numpy as jnp

ORIENTATIONS = ("learned", "pca")


def pca_orientation(grouped: jax.Array, counts: jax.Array | None = None) -> jax.Array:
    """Yaw of each cluster from the principal axis of its x-y spread.

    Args:
      grouped: (..., ns, 3) cluster points relative to the centre (any common scale).
      counts: optional (...,) int, valid points per cluster (the first ``counts`` of ``ns``);
        all ``ns`` points are used when None.

    Returns:
      (...,) float32 radians in (-pi, pi]: ``theta`` with ``rotate_z(grouped, -theta)`` putting
      the principal axis on +x, its heavier-tailed side (positive third moment) forward.
      A cluster rotated by ``phi`` about z gets ``theta + phi`` (mod 2 pi); isotropic clusters
      have no defined axis and get an arbitrary but deterministic angle. No gradient flows.
    """
    g = jax.lax.stop_gradient(grouped.astype(jnp.float32))
    ns = g.shape[-2]
    if counts is None:
        w = jnp.ones(g.shape[:-1], jnp.float32)
    else:
        w = (jnp.arange(ns) < counts[..., None]).astype(jnp.float32)
    n = jnp.maximum(jnp.sum(w, axis=-1, keepdims=True), 1.0)
    x, y = g[..., 0], g[..., 1]
    mx = jnp.sum(w * x, axis=-1, keepdims=True) / n
    my = jnp.sum(w * y, axis=-1, keepdims=True) / n
    dx, dy = (x - mx) * w, (y - my) * w
    sxx, syy, sxy = (jnp.sum(dx * dx, -1), jnp.sum(dy * dy, -1), jnp.sum(dx * dy, -1))
    axis = 0.5 * jnp.arctan2(2.0 * sxy, sxx - syy)           # principal axis, mod pi
    proj = dx * jnp.cos(axis)[..., None] + dy * jnp.sin(axis)[..., None]
    skew = jnp.sum(w * proj ** 3, axis=-1)
    theta = jnp.where(skew < 0, axis + jnp.pi, axis)
    return jnp.arctan2(jnp.sin(theta), jnp.cos(theta))


def cluster_angles(learned: jax.Array | None, grouped: jax.Array, counts: jax.Array | None,
                   mode: str, use_rotation: bool = True) -> jax.Array:
    """The angle each cluster is rotated by before the descriptor (``R(-angle)``).

    Args:
      learned: (...,) detector orientation, radians (may be None when ``mode != "learned"``).
      grouped: (..., ns, 3) cluster points relative to the centre.
      counts: optional (...,) valid points per cluster.
      mode: ``"learned"`` or ``"pca"`` (:data:`ORIENTATIONS`).
      use_rotation: False gives zeros (the pretraining phase, no rotation).
    Returns:
      (...,) float32 radians.
    """
    if mode not in ORIENTATIONS:
        raise ValueError(f"orientation must be one of {ORIENTATIONS}, got {mode!r}")
    if not use_rotation:
        return jnp.zeros(grouped.shape[:-2], jnp.float32)
    if mode == "pca":
        return pca_orientation(grouped, counts)
    if learned is None:
        raise ValueError("orientation='learned' needs the detector's orientation")
    return learned
