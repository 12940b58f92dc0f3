"""Matrix-product kernels of the per-point layers, with their own gradients (``jax.custom_vjp``).

- :func:`matmul`: ``x @ kernel`` in float32, or in mixed precision (``dtype="bfloat16"``:
  operands rounded to bfloat16, products accumulated in float32, forward and backward;
  Micikevicius et al., ICLR 2018).
- :func:`pooled_dense` / :func:`pooled_dense_tiers`: the max/min over the points and the batch
  moments of ``x @ kernel (+ group_term)`` without ever storing the product: the widest
  activation of both networks in training (``model.SharedMLP``'s pooled last layer and the
  descriptor's concat layer) is only used through a max-pool and BatchNorm's statistics, so it is
  computed chunk by chunk in a ``lax.scan`` whose backward pass recomputes each chunk.

Both compute the same function as the direct product (tested); they change speed and memory only.
"""
from __future__ import annotations

import functools
import math
from typing import NamedTuple, Sequence

import jax
import jax.numpy as jnp

from featnet_jax.packing import Tiers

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
