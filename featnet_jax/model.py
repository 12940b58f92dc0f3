"""3DFeat-Net detector and descriptor networks (Yew & Lee, ECCV 2018, Sec. 3; REFERENCE.md).

Both networks act on grouped clusters ``(..., M, nsample, 3)`` of normalised coordinates
``(p - c) / r``. Every layer is a shared per-point (1x1-conv) ``Dense`` followed by BatchNorm and
(mostly) ReLU, built from one block, :class:`SharedMLP`. :meth:`FeatNet.orient_and_describe` is
the one "rotate into the canonical frame, then describe" step that inference, training and
evaluation share; :func:`detect_all_points` is the detector with every point of a cloud as a
centre (inference), on weights with BatchNorm folded in, beside the parameter names it reads.

Implementation notes (no effect on the function computed):
- A ``Dense`` directly followed by BatchNorm has no bias: BN subtracts the batch mean, so such a
  bias is cancelled exactly in training and folded into the running mean in evaluation.
- :class:`BatchNorm` is a small module with flax's variable layout (``params: scale, bias``;
  ``batch_stats: mean, var``) and TF semantics (decay 0.9, epsilon 1e-3, biased batch variance,
  ``running = decay * running + (1 - decay) * batch``). It computes the statistics of a
  ``(rows, channels)`` view in one pass (E[x], E[x^2]), which XLA:CPU differentiates without the
  transposes flax's generic BatchNorm produced.
- The descriptor's Dense on ``concat(point feature, pooled feature)`` is computed as
  ``h @ W[:64] + (pooled @ W[64:])`` broadcast over the points: the same product, half the FLOPs.
- Both networks also take :class:`~featnet_jax.packing.Tiers`: the clusters of a training batch
  sorted by occupancy into tiers of fewer slots, each slot weighted by the dense slots it stands
  for (copies of a cluster's first point fill the rest of the dense layout): same BatchNorm
  moments, pools and outputs on fewer rows.
- Every per-point product goes through :func:`featnet_jax.layers.matmul`, which with
  ``matmul_dtype="bfloat16"`` rounds its operands to bfloat16 and accumulates in float32
  (forward and backward); the pooled widest layers in training go through
  :func:`featnet_jax.layers.pooled_dense`.
"""
from __future__ import annotations

from typing import Sequence

import flax.linen as nn
import jax
import jax.numpy as jnp

from featnet_jax.config import FeatNetConfig
from featnet_jax.grouping import rotate_z
from featnet_jax.layers import PooledMoments, matmul, pooled_dense, pooled_dense_tiers
from featnet_jax.orientation import cluster_angles
from featnet_jax.packing import Tiers, rotate_tiers, unpack

_INIT = nn.initializers.variance_scaling(2.0, "fan_in", "truncated_normal")  # He init


class BatchNorm(nn.Module):
    """BatchNorm over all axes but the last, with running statistics in ``batch_stats``.

    Attributes:
      momentum: running-average decay (TF default 0.9).
      epsilon: added to the variance (1e-3).
    """

    momentum: float = 0.9
    epsilon: float = 1e-3

    @nn.compact
    def __call__(self, x: jax.Array | Tiers | None, train: bool, relu: bool = False,
                 pool: bool = False, pooled: PooledMoments | None = None):
        """Normalise ``x (..., C)``; optionally ReLU, then max-pool over axis -2.

        ``x`` may be :class:`~featnet_jax.packing.Tiers` (clusters packed by occupancy): the
        moments are those of the dense layout, the result is Tiers, or ``(G, C)`` pooled.

        With ``pool``, ``max_p act(a * x_p + b) = act(a * max_p x_p + b)`` for a >= 0 (and with
        the min for a < 0), act being identity or ReLU (both non-decreasing): the result is
        exact, and the normalised per-point tensor is never formed.

        ``pooled``: instead of ``x``, the max/min over axis -2 and the batch moments of a tensor
        that was never materialised (:func:`pooled_dense`); then ``x`` is ignored (pass None) and
        the result is the pooled one.
        """
        tiers = isinstance(x, Tiers)
        if pooled is not None:
            c = pooled.max.shape[-1]
        else:
            c = x.channels if tiers else x.shape[-1]
        scale = self.param("scale", nn.initializers.ones, (c,), jnp.float32)
        bias = self.param("bias", nn.initializers.zeros, (c,), jnp.float32)
        ra_mean = self.variable("batch_stats", "mean", lambda: jnp.zeros((c,), jnp.float32))
        ra_var = self.variable("batch_stats", "var", lambda: jnp.ones((c,), jnp.float32))
        if train:
            if pooled is not None:
                mean, meansq = pooled.mean, pooled.meansq
            elif tiers:
                mean, meansq = x.moments()
            else:
                x2 = x.reshape(-1, c)
                mean, meansq = jnp.mean(x2, axis=0), jnp.mean(jnp.square(x2), axis=0)
            var = jnp.maximum(meansq - jnp.square(mean), 0.0)
            if not self.is_initializing():
                m = self.momentum
                ra_mean.value = m * ra_mean.value + (1.0 - m) * jax.lax.stop_gradient(mean)
                ra_var.value = m * ra_var.value + (1.0 - m) * jax.lax.stop_gradient(var)
        else:
            mean, var = ra_mean.value, ra_var.value
        mul = scale * jax.lax.rsqrt(var + self.epsilon)
        shift = bias - mean * mul
        act = nn.relu if relu else (lambda v: v)
        if pooled is not None:
            x = jnp.where(mul >= 0, pooled.max, pooled.min)
        elif pool:
            x = (x.pool(mul >= 0) if tiers
                 else jnp.where(mul >= 0, jnp.max(x, axis=-2), jnp.min(x, axis=-2)))
        elif tiers:
            return x.map(lambda p: act(p * mul + shift))
        return act(x * mul + shift)


def _matmul2d(x: jax.Array | Tiers, kernel: jax.Array, dtype: str = "float32"):
    """``x (..., C_in) @ kernel (C_in, C_out)`` on the (rows, channels) view (each part of
    Tiers).

    XLA:CPU differentiates a 2-D matmul with two plain GEMMs; on (..., P, C) inputs the weight
    gradient contracts several axes and was measured 2x slower.
    """
    if isinstance(x, Tiers):
        return x.map(lambda r: matmul(r, kernel, dtype))
    y = matmul(x.reshape(-1, x.shape[-1]), kernel, dtype)
    return y.reshape(x.shape[:-1] + (kernel.shape[-1],))


class DenseKernel(nn.Module):
    """The ``kernel`` of a bias-free Dense layer, whose product is computed by :func:`matmul`
    or :func:`pooled_dense` (same name, shape and initialiser as
    ``nn.Dense(features, use_bias=False)``)."""

    features: int

    @nn.compact
    def __call__(self, in_features: int) -> jax.Array:
        return self.param("kernel", _INIT, (in_features, self.features), jnp.float32)


class SharedMLP(nn.Module):
    """Shared per-point layers: ``Dense -> BatchNorm -> ReLU`` for each width.

    Attributes:
      widths: output channels of each layer.
      final_relu: apply ReLU after the last layer (the original's ``final_relu=False`` drops it).
      bn_decay, bn_epsilon: BatchNorm settings.
      pool: max-pool the last layer's output over axis -2.
      chunk_rows: rows per step of a pooled last layer in training (:func:`pooled_dense`).
      matmul_dtype: operand type of the products (:func:`matmul`).
    """

    widths: Sequence[int]
    final_relu: bool = True
    bn_decay: float = 0.9
    bn_epsilon: float = 1e-3
    pool: bool = False
    chunk_rows: int = 4096
    matmul_dtype: str = "float32"

    @nn.compact
    def __call__(self, x: jax.Array | Tiers, train: bool):
        """x (..., C_in) -> (..., widths[-1]); with ``pool``, the last layer's output is
        max-pooled over axis -2: (..., P, C_in) -> (..., widths[-1]). Tiers in, Tiers out (or
        ``(G, widths[-1])`` pooled, in tier order).

        In training, a pooled last layer is computed chunk by chunk (:func:`pooled_dense`)."""
        n = len(self.widths)
        for i, w in enumerate(self.widths):
            last = i + 1 == n
            bn = BatchNorm(self.bn_decay, self.bn_epsilon, name=f"bn_{i}")
            relu = self.final_relu or not last
            c_in = x.channels if isinstance(x, Tiers) else x.shape[-1]
            kernel = DenseKernel(w, name=f"dense_{i}")(c_in)
            if self.pool and last:
                if train:
                    if isinstance(x, Tiers):
                        pooled = pooled_dense_tiers(x, kernel, chunk_rows=self.chunk_rows,
                                                    dtype=self.matmul_dtype)
                    else:
                        pooled = pooled_dense(x, kernel, chunk_rows=self.chunk_rows,
                                              dtype=self.matmul_dtype)
                    return bn(None, train, relu=relu, pooled=pooled)
                return bn(_matmul2d(x, kernel, self.matmul_dtype), train, relu=relu, pool=True)
            x = bn(_matmul2d(x, kernel, self.matmul_dtype), train, relu=relu)
        return x


class Detector(nn.Module):
    """Attention and orientation of each cluster (REFERENCE.md "Detector").

    Per-point MLP 64-128-256, max-pool over the points, MLP 128-64, then an attention head
    Dense(1) + softplus and an orientation head Dense(2), l2-normalised, angle = atan2(v1, v0).
    """

    config: FeatNetConfig = FeatNetConfig()

    @nn.compact
    def __call__(self, grouped: jax.Array | Tiers, train: bool):
        """grouped: (..., M, nsample, 3), or Tiers of G clusters. Returns attention (..., M) >= 0
        and orientation (..., M) radians ((G,) each, in tier order, for Tiers)."""
        cfg = self.config
        bn = dict(bn_decay=cfg.bn_decay, bn_epsilon=cfg.bn_epsilon)
        # per-point layers in cfg.matmul_dtype; the per-cluster head stays float32
        h = SharedMLP(cfg.detector_mlp, pool=True, chunk_rows=cfg.pool_chunk_rows,
                      matmul_dtype=cfg.matmul_dtype, name="point_mlp", **bn)(grouped, train)
        h = SharedMLP(cfg.detector_head, name="head_mlp", **bn)(h, train)
        att = nn.softplus(nn.Dense(1, kernel_init=_INIT, name="attention")(h))[..., 0]
        v = nn.Dense(2, kernel_init=_INIT, name="orientation")(h)
        # atan2 is scale invariant, so the l2-normalisation of v does not change the angle.
        ori = jnp.arctan2(v[..., 1], v[..., 0])
        return att, ori


class Descriptor(nn.Module):
    """Descriptor of each canonical (rotated) cluster (REFERENCE.md "Descriptor").

    Per-point MLP 32-64, max-pool, concatenate the pooled vector to each point, Dense 128 + BN
    (no ReLU; 256 when d > 64), max-pool, Dense d + BN (no ReLU), l2-normalise.
    """

    config: FeatNetConfig = FeatNetConfig()

    @nn.compact
    def __call__(self, grouped: jax.Array | Tiers, train: bool) -> jax.Array:
        """grouped: (..., M, nsample, 3) canonical clusters, or Tiers of G clusters. Returns
        (..., M, d) unit vectors ((G, d) in tier order for Tiers)."""
        cfg = self.config
        bn = dict(bn_decay=cfg.bn_decay, bn_epsilon=cfg.bn_epsilon)
        h = SharedMLP(cfg.descriptor_mlp, matmul_dtype=cfg.matmul_dtype, name="point_mlp",
                      **bn)(grouped, train)
        tiers = isinstance(h, Tiers)
        c = h.channels if tiers else h.shape[-1]
        mid = cfg.descriptor_mid if cfg.descriptor_dim <= 64 else max(cfg.descriptor_mid, 256)
        kernel = self.param("mid_kernel", _INIT, (2 * c, mid), jnp.float32)
        mid_bn = BatchNorm(cfg.bn_decay, cfg.bn_epsilon, name="mid_bn")
        # concat([h, broadcast(pooled)]) @ kernel == h @ kernel[:c] + pooled @ kernel[c:]
        if tiers:
            group_term = h.pool() @ kernel[c:]                       # (G, mid)
            if train:
                h = mid_bn(None, train, pooled=pooled_dense_tiers(
                    h, kernel[:c], h.split(group_term), cfg.pool_chunk_rows,
                    cfg.matmul_dtype))
            else:
                y = _matmul2d(h, kernel[:c], cfg.matmul_dtype)
                h = mid_bn(y.map(lambda r: r + h.broadcast(group_term)), train, pool=True)
        else:
            group_term = jnp.max(h, axis=-2, keepdims=True) @ kernel[c:]     # (..., 1, mid)
            if train:
                h = mid_bn(None, train, pooled=pooled_dense(h, kernel[:c], group_term[..., 0, :],
                                                            cfg.pool_chunk_rows,
                                                            cfg.matmul_dtype))
            else:
                h = mid_bn(_matmul2d(h, kernel[:c], cfg.matmul_dtype) + group_term, train,
                           pool=True)
        f = SharedMLP((cfg.descriptor_dim,), final_relu=False, name="out_mlp", **bn)(h, train)
        return f * jax.lax.rsqrt(jnp.maximum(jnp.sum(f * f, axis=-1, keepdims=True), 1e-12))


class FeatNet(nn.Module):
    """Detector + descriptor. Variables ``{'params', 'batch_stats'}`` with submodules
    ``detector`` and ``descriptor``."""

    config: FeatNetConfig = FeatNetConfig()

    def setup(self):
        self.detector = Detector(self.config)
        self.descriptor = Descriptor(self.config)

    def detect(self, grouped: jax.Array | Tiers, train: bool = False):
        """grouped (..., M, ns, 3) -> attention (..., M) >= 0, orientation (..., M) radians
        (Tiers of G clusters -> (G,) each, in tier order)."""
        return self.detector(grouped, train)

    def describe(self, grouped_canonical: jax.Array | Tiers, train: bool = False) -> jax.Array:
        """grouped_canonical (..., M, ns, 3) -> (..., M, d) unit descriptors (Tiers of G
        clusters -> (G, d), in tier order)."""
        return self.descriptor(grouped_canonical, train)

    def orient_and_describe(self, grouped: jax.Array, counts: jax.Array | None,
                            learned: jax.Array | None, train: bool = False, rotate: bool = True,
                            tiers: Tiers | None = None, order: jax.Array | None = None):
        """Each cluster turned into its canonical frame about z, then described (Sec. 3.2).

        The angle is :func:`~featnet_jax.orientation.cluster_angles` with
        ``config.orientation`` (the detector's learned orientation, or the cluster's principal
        axis), and the cluster is rotated by ``R(-angle)`` before the descriptor, which makes the
        descriptor invariant to yaw. The one home of this step: inference, training, the
        baselines' ``describe_at`` and cluster validation all call it.

        Args:
          grouped: (..., M, ns, 3) clusters ``(p - c) / r`` in the cloud's frame.
          counts: optional (..., M) int in-radius points of each cluster (the first ``counts``
            of ``ns`` slots; used by ``"pca"``); None: all ``ns``.
          learned: (..., M) detector orientation, radians; None is allowed where it is not
            used (``config.orientation="pca"``, or ``rotate=False``).
          train: BatchNorm on batch statistics (training) or running ones.
          rotate: False: the clusters are described as they are and the angles are zeros (the
            pretraining phase; ``config.use_rotation=False``).
          tiers, order: optionally the same clusters packed by occupancy
            (``packing.pack_clusters`` of ``grouped`` flattened to (G, ns, 3); ``order`` (G,) its
            tier order): the rotated tiers are described instead of the dense layout (the same
            descriptors on fewer rows).

        Returns:
          angles (..., M) float32 radians, descriptors (..., M, d) unit norm (cluster order).
        """
        if rotate:
            angles = cluster_angles(learned, grouped, counts, self.config.orientation)
        else:
            angles = jnp.zeros(grouped.shape[:-2], jnp.float32)
        if tiers is None:
            canonical = rotate_z(grouped, -angles[..., None]) if rotate else grouped
            return angles, self.describe(canonical, train)
        packed = rotate_tiers(tiers, angles.reshape(-1)[order]) if rotate else tiers
        desc = unpack(self.describe(packed, train), order)
        return angles, desc.reshape(grouped.shape[:-2] + desc.shape[-1:])

    def __call__(self, grouped: jax.Array, train: bool = False):
        """Both networks on the same (unrotated) clusters (used by ``init``).

        Returns (attention (..., M), orientation (..., M), descriptors (..., M, d))."""
        att, ori = self.detect(grouped, train)
        return att, ori, self.describe(grouped, train)


# ----------------------------------------------------------------------------------------------
# The detector on every point of a cloud (inference mode, BatchNorm folded into the weights)
# ----------------------------------------------------------------------------------------------

def _fold(params, stats, name, i, eps):
    """``SharedMLP`` ``name``'s ``dense_i`` followed by ``bn_i`` (running statistics) ->
    (W (c_in, c_out), b (c_out,)) with ``BN(x W) = x W' + b``."""
    w = params[name][f"dense_{i}"]["kernel"]
    bn, st = params[name][f"bn_{i}"], stats[name][f"bn_{i}"]
    mul = bn["scale"] * jax.lax.rsqrt(st["var"] + eps)
    return w * mul[None, :], bn["bias"] - st["mean"] * mul


def _detector_layers(variables, config: FeatNetConfig):
    """The :class:`Detector`'s weights with BatchNorm folded in (inference mode): per-point
    layers, head layers (lists of (W, b)), attention and orientation heads (W, b)."""
    p = variables["params"]["detector"]
    st = variables["batch_stats"]["detector"]
    eps = config.bn_epsilon
    point = [_fold(p, st, "point_mlp", i, eps) for i in range(len(config.detector_mlp))]
    head = [_fold(p, st, "head_mlp", i, eps) for i in range(len(config.detector_head))]
    att = (p["attention"]["kernel"], p["attention"]["bias"])
    ori = (p["orientation"]["kernel"], p["orientation"]["bias"])
    return point, head, att, ori


def _detector_chunk(table, centre_ids, idx, point, head, att, ori, dtype="float32"):
    """Detector for C centres whose balls are ``idx (C, ns)``; ``table (N, c1)`` = first layer;
    ``dtype``: operand type of the per-point products (``config.matmul_dtype``).

    Returns attention (C,) and orientation (C,) radians.
    """
    c, ns = idx.shape
    b0 = point[0][1]
    h = table[idx] - table[centre_ids][:, None, :] + b0                  # (C, ns, c1) pre-act.
    if len(point) == 1:
        h = jax.nn.relu(jnp.max(h, axis=1))
    else:
        h = jax.nn.relu(h).reshape(c * ns, -1)
        for w, b in point[1:-1]:
            h = jax.nn.relu(matmul(h, w, dtype) + b)
        w, b = point[-1]
        # max over the points commutes with the monotone (+ b, ReLU) of the last layer
        h = jax.nn.relu(jnp.max(matmul(h, w, dtype).reshape(c, ns, -1), axis=1) + b)
    for w, b in head:
        h = jax.nn.relu(h @ w + b)
    a = jax.nn.softplus(h @ att[0] + att[1])[:, 0]
    v = h @ ori[0] + ori[1]
    return a, jnp.arctan2(v[:, 1], v[:, 0])


_DETECTOR_TILE = 128  # centres per detector step (at most config.chunk_size)


def detect_all_points(variables: dict, points: jax.Array, indices: jax.Array,
                      config: FeatNetConfig, centre_ids: jax.Array | None = None
                      ) -> tuple[jax.Array, jax.Array]:
    """Detector attention and orientation with every point of a cloud (or the points
    ``centre_ids``) as a cluster centre.

    The function of :meth:`FeatNet.detect` (inference mode) on
    ``grouping.group_points(points, points, indices, config.radius)``, up to float rounding
    (tests/test_inference.py), computed without forming the grouped clusters:

    - BatchNorm is folded into the weights (running statistics: ``BN(x W) = x (W * mul) + b``);
    - the first layer is affine in the grouped coordinates ``(p - c) / r``, so it is computed
      once per point as ``A(p) = p W1 / r`` and gathered: ``A(p) - A(c) + b1``;
    - the per-point MLP is then two large matrix products per tile of centres (products in
      ``config.matmul_dtype``); ``max`` over the points commutes with the monotone
      ``bias + ReLU`` of the last layer, which is applied after pooling.

    Args:
      variables: ``{'params', 'batch_stats'}`` of :class:`FeatNet`.
      points: (N, 3) float32, metres; best centred on the cloud (``A(p) - A(c)`` then loses
        less to rounding; the result does not otherwise depend on the origin).
      indices: (C, ns) int32, the ball of every centre
        (``grouping.ball_query(points, points[centre_ids], config.radius, ns)``).
      config: the model's :class:`FeatNetConfig`.
      centre_ids: (C,) int32, the centres as indices into ``points``; None: every point
        (C = N).

    Returns:
      attention (C,) float32 >= 0 and orientation (C,) float32 radians.
    """
    n = points.shape[0] if centre_ids is None else centre_ids.shape[0]
    point, head, att, ori = _detector_layers(variables, config)
    w0 = point[0][0] * (1.0 / config.radius)                              # (3, c1)
    # first layer, affine in (p - c) / r: A(p) - A(c), with A(p) = p W0 / r (per coordinate)
    table = (points[:, 0:1] * w0[0] + points[:, 1:2] * w0[1]
             + points[:, 2:3] * w0[2])                                    # (N, c1)
    # small tiles keep each tile's activations (tile * nsample rows) in cache: on a 2-core
    # Xeon, 128 centres ran ~2x faster than 2048 (benchmarks/inference.py)
    c = max(1, min(config.chunk_size, _DETECTOR_TILE, n))
    n_chunks = -(-n // c)
    pad = n_chunks * c - n
    ids = jnp.arange(n + pad, dtype=jnp.int32) % n
    if centre_ids is not None:
        ids = centre_ids[ids]
    idx_p = jnp.maximum(jnp.concatenate([indices, indices[:pad]]) if pad else indices, 0)
    fn = lambda a: _detector_chunk(table, a[0], a[1], point, head, att, ori,
                                   config.matmul_dtype)
    a, o = jax.lax.map(fn, (ids.reshape(n_chunks, c), idx_p.reshape(n_chunks, c, -1)))
    return a.reshape(-1)[:n], o.reshape(-1)[:n]
