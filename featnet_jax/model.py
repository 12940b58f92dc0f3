"""3DFeat-Net detector and descriptor networks (Yew & Lee, ECCV 2018, Sec. 3; REFERENCE.md).

Both networks act on grouped clusters ``(..., M, nsample, 3)`` of normalised coordinates
``(p - c) / r``. Every layer is a shared per-point (1x1-conv) ``Dense`` followed by BatchNorm and
(mostly) ReLU, built from one block, :class:`SharedMLP`.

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
- Every per-point product goes through :func:`matmul`, which with ``matmul_dtype="bfloat16"``
  rounds its operands to bfloat16 and accumulates in float32 (forward and backward).
"""
from __future__ import annotations

import functools
import math
from typing import NamedTuple, Sequence

import flax.linen as nn
import jax
import jax.numpy as jnp

from featnet_jax.config import FeatNetConfig
from featnet_jax.packing import Tiers

_INIT = nn.initializers.variance_scaling(2.0, "fan_in", "truncated_normal")  # He init
# products with fewer input channels (the first layer, on x y z) stay float32 under a bfloat16
# matmul_dtype: nothing to gain, and the coordinates keep their precision
MIN_BF16_INPUTS = 16


@jax.custom_vjp
def _matmul_bf16(x: jax.Array, kernel: jax.Array) -> jax.Array:
    return jnp.dot(x.astype(jnp.bfloat16), kernel.astype(jnp.bfloat16),
                   preferred_element_type=jnp.float32)


def _matmul_bf16_fwd(x, kernel):
    xb, kb = x.astype(jnp.bfloat16), kernel.astype(jnp.bfloat16)
    return jnp.dot(xb, kb, preferred_element_type=jnp.float32), (xb, kb)


def _matmul_bf16_bwd(res, g):
    xb, kb = res
    gb = g.astype(jnp.bfloat16)
    # contractions written as dot_general, without materialising kb.T / xb.T
    dx = jax.lax.dot_general(gb, kb, (((1,), (1,)), ((), ())),
                             preferred_element_type=jnp.float32)
    dk = jax.lax.dot_general(xb, gb, (((0,), (0,)), ((), ())),
                             preferred_element_type=jnp.float32)
    return dx, dk


_matmul_bf16.defvjp(_matmul_bf16_fwd, _matmul_bf16_bwd)


def matmul(x: jax.Array, kernel: jax.Array, dtype: str = "float32") -> jax.Array:
    """``x (R, C_in) @ kernel (C_in, C_out) -> (R, C_out)`` float32.

    ``dtype="bfloat16"``: mixed precision (Micikevicius et al., ICLR 2018; bfloat16 as on TPUs):
    both operands are rounded to bfloat16 and the products accumulated in float32; the backward
    pass does the same with the cotangent rounded to bfloat16 (dx = g W^T, dW = x^T g). The
    inputs' float32 values are otherwise untouched. Products with fewer than
    ``MIN_BF16_INPUTS`` input channels stay float32.
    """
    if dtype == "float32" or x.shape[-1] < MIN_BF16_INPUTS:
        return x @ kernel
    if dtype == "bfloat16":
        return _matmul_bf16(x, kernel)
    raise ValueError(f"matmul dtype must be 'float32' or 'bfloat16', got {dtype!r}")


class PooledMoments(NamedTuple):
    """What a pooled BatchNorm layer needs of its input ``y (..., P, C)``.

    max, min: (..., C) over the P points of each group; mean, meansq: (C,) ``E[y]`` and
    ``E[y^2]`` over all rows.
    """

    max: jax.Array
    min: jax.Array
    mean: jax.Array
    meansq: jax.Array


def _chunk_product(xc, kernel, tc, dtype):
    """``y (per, P, C_out) = xc (per, P, C_in) @ kernel + tc (per, C_out)`` per group, and the
    pullback of the product."""
    per, p, c_in = xc.shape
    y, pullback = jax.vjp(lambda a, k: matmul(a, k, dtype), xc.reshape(per * p, c_in), kernel)
    return y.reshape(per, p, -1) + tc[:, None, :], pullback


def _chunk_weights(wc, per_row):
    """(per, P, 1) row weights: ``wc`` itself, or its first column (0/1 per group: padding)."""
    return (wc if per_row else wc[:, :1])[..., None]


@functools.partial(jax.custom_vjp, nondiff_argnums=(4, 5))
def _pooled_chunk(xc, kernel, tc, wc, dtype, per_row):
    """(max (per, C_out), min, sum of w*y (C_out,), sum of w*y^2) of ``y`` =
    :func:`_chunk_product` of one chunk; ``wc (per, P)`` row weights (``per_row``) or 0/1 per
    group. Custom gradient: the backward pass recomputes ``y`` (one product, not stored) and
    forms its cotangent in one pass: ``w (g1 + 2 g2 y)`` plus the max/min cotangents shared
    equally by tied entries, as ``jnp.max``'s own gradient does."""
    return _pooled_chunk_fwd(xc, kernel, tc, wc, dtype, per_row)[0]


def _pooled_chunk_fwd(xc, kernel, tc, wc, dtype, per_row):
    y, _ = _chunk_product(xc, kernel, tc, dtype)
    mx, mn = jnp.max(y, axis=1), jnp.min(y, axis=1)
    if per_row:
        s1 = jnp.einsum("gp,gpc->c", wc, y)
        s2 = jnp.einsum("gp,gpc->c", wc, y * y)
    else:   # wc is 0/1 per group (padding): weight the per-group sums
        wg = wc[:, 0]
        s1 = jnp.einsum("g,gc->c", wg, jnp.sum(y, axis=1))
        s2 = jnp.einsum("g,gc->c", wg, jnp.sum(y * y, axis=1))
    return (mx, mn, s1, s2), (xc, kernel, tc, wc, mx, mn)


def _pooled_chunk_bwd(dtype, per_row, res, g):
    xc, kernel, tc, wc, mx, mn = res
    gmx, gmn, g1, g2 = g
    y, pullback = _chunk_product(xc, kernel, tc, dtype)
    at_max = y == mx[:, None, :]
    at_min = y == mn[:, None, :]
    share_max = gmx / jnp.sum(at_max, axis=1, dtype=jnp.float32)     # ties share the cotangent
    share_min = gmn / jnp.sum(at_min, axis=1, dtype=jnp.float32)
    dy = (_chunk_weights(wc, per_row) * (g1 + 2.0 * g2 * y)
          + jnp.where(at_max, share_max[:, None, :], 0.0)
          + jnp.where(at_min, share_min[:, None, :], 0.0))
    dx, dk = pullback(dy.reshape(-1, dy.shape[-1]))
    return dx.reshape(xc.shape), dk, jnp.sum(dy, axis=1), jnp.zeros_like(wc)


_pooled_chunk.defvjp(_pooled_chunk_fwd, _pooled_chunk_bwd)


def _pooled_sums(x, kernel, group_term, weights, chunk_rows, dtype):
    """(max (G, C), min, sum of w*y (C,), sum of w*y^2, sum of w) of
    ``y = x (G, P, C_in) @ kernel (+ group_term (G, C_out))``, chunked (:func:`_pooled_chunk`);
    ``weights (G, P)`` or None (every row once)."""
    g, p, c_in = x.shape
    c_out = kernel.shape[-1]
    tg = (jnp.zeros((g, c_out), jnp.float32) if group_term is None else group_term)
    w = jnp.ones((g, p), jnp.float32) if weights is None else weights.astype(jnp.float32)
    per = max(1, min(g, chunk_rows // max(p, 1)))
    n_chunks = -(-g // per)
    pad = n_chunks * per - g
    if pad:  # padded groups are zero-weighted in the moments and cut from the pools
        x = jnp.pad(x, ((0, pad), (0, 0), (0, 0)))
        tg = jnp.pad(tg, ((0, pad), (0, 0)))
        w = jnp.pad(w, ((0, pad), (0, 0)))
    xs = x.reshape(n_chunks, per, p, c_in)
    ts = tg.reshape(n_chunks, per, c_out)
    ws = w.reshape(n_chunks, per, p)
    per_row = weights is not None

    def body(carry, inp):
        xc, tc, wc = inp
        mx, mn, s1, s2 = _pooled_chunk(xc, kernel, tc, wc, dtype, per_row)
        return (carry[0] + s1, carry[1] + s2), (mx, mn)

    zero = jnp.zeros((c_out,), jnp.float32)
    (s1, s2), (mx, mn) = jax.lax.scan(body, (zero, zero), (xs, ts, ws))
    mx = mx.reshape(n_chunks * per, c_out)[:g]
    mn = mn.reshape(n_chunks * per, c_out)[:g]
    total = jnp.float32(g * p) if weights is None else jnp.sum(w)
    return mx, mn, s1, s2, total


def pooled_dense(x: jax.Array, kernel: jax.Array, group_term: jax.Array | None = None,
                 chunk_rows: int = 4096, dtype: str = "float32",
                 weights: jax.Array | None = None) -> PooledMoments:
    """Max/min over the points and batch moments of ``y = x @ kernel (+ group_term)``, chunked.

    ``y`` (the widest activation of both networks, e.g. 18 clouds x 512 clusters x 64 points x
    256 channels = 604 MB in the paper's train step) is only ever used through a max-pool and
    BatchNorm's batch statistics, so it is computed ``chunk_rows`` rows at a time in a
    ``lax.scan`` whose body is rematerialised in the backward pass: each chunk stays in cache and
    the full tensor is never written. Same function as the direct computation (tested).

    Args:
      x: (..., P, C_in) per-point features.
      kernel: (C_in, C_out).
      group_term: optional (..., C_out) added to every point of its group (the descriptor's
        ``pooled @ W[64:]`` half of the concat layer).
      chunk_rows: rows (points) per scan step, rounded down to whole groups (no effect on the
        result).
      dtype: operand type of the product (:func:`matmul`).
      weights: optional (..., P) weight of each row in the moments (``packing.Tiers``); None:
        every row once.

    Returns:
      PooledMoments with max/min (..., C_out) and mean/meansq (C_out,).
    """
    lead, p, c_in = x.shape[:-2], x.shape[-2], x.shape[-1]
    c_out = kernel.shape[-1]
    g = math.prod(lead)
    mx, mn, s1, s2, total = _pooled_sums(
        x.reshape(g, p, c_in), kernel,
        None if group_term is None else group_term.reshape(g, c_out),
        None if weights is None else weights.reshape(g, p), chunk_rows, dtype)
    return PooledMoments(mx.reshape(lead + (c_out,)), mn.reshape(lead + (c_out,)),
                         s1 / total, s2 / total)


def pooled_dense_tiers(x: Tiers, kernel: jax.Array,
                       group_terms: Sequence[jax.Array] | None = None,
                       chunk_rows: int = 4096, dtype: str = "float32") -> PooledMoments:
    """:func:`pooled_dense` over all tiers of ``x``: max/min (G, C_out) in tier order, moments
    over the rows of the dense layout. ``group_terms``: one (n_t, C_out) per tier, or None."""
    weights = [None] * len(x.sizes) if x.weights is None else x.parts(x.weights)
    outs = [_pooled_sums(p, kernel, None if group_terms is None else group_terms[i],
                         weights[i], chunk_rows, dtype)
            for i, p in enumerate(x.parts())]
    total = sum(o[4] for o in outs)
    return PooledMoments(jnp.concatenate([o[0] for o in outs]),
                         jnp.concatenate([o[1] for o in outs]),
                         sum(o[2] for o in outs) / total, sum(o[3] for o in outs) / total)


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

    def __call__(self, grouped: jax.Array, train: bool = False):
        """Both networks on the same (unrotated) clusters (used by ``init``).

        Returns (attention (..., M), orientation (..., M), descriptors (..., M, d))."""
        att, ori = self.detect(grouped, train)
        return att, ori, self.describe(grouped, train)
