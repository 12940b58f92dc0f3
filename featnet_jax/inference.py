"""Keypoint detection and description of a whole point cloud (REFERENCE.md "Inference protocol").

:func:`detect_and_describe` runs the detector with every point as a cluster centre, keeps the
local maxima of the attention (:func:`nms`), drops weak ones (``attention < beta * max``), keeps
the ``M`` strongest and describes only those, each cluster rotated into the canonical frame given
by the detector's orientation at the keypoint (Yew & Lee, ECCV 2018, Sec. 3.3 and 4).

Everything below the thin :func:`detect_and_describe` wrapper is one pure jitted function with
static output shapes, so it can be called from other JAX code and under ``jax.vmap``.

Implementation notes (no effect on the function computed, up to float rounding):
- The detector runs on BatchNorm-folded weights (inference mode: ``BN(x W) = x (W * mul) + b``),
  and its first layer, which is affine in the grouped coordinates ``(p - c) / r``, is computed
  once per point as ``A(p) = p W1 / r`` and gathered: ``A(p) - A(c) + b1``. The per-point MLP is
  then two large float32 matrix products per chunk of centres; ``max`` over the points commutes
  with the monotone ``bias + ReLU`` of the last layer, which is applied after pooling.
- :func:`nms` sorts the points along x and compares each block of points only with the
  contiguous run of sorted points whose x lies within ``r_nms`` (processed in fixed-width pieces,
  as many as the densest block needs), instead of all N^2 pairs.
"""
from __future__ import annotations

import functools
import math

import jax
import jax.numpy as jnp

from featnet_jax.config import FeatNetConfig
from featnet_jax.errors import PointCloudError
from featnet_jax.features import Features
from featnet_jax.grouping import ball_query, group_points
from featnet_jax.model import FeatNet

__all__ = ["nms", "detect_and_describe", "detect"]


# ----------------------------------------------------------------------------------------------
# Non-maximum suppression
# ----------------------------------------------------------------------------------------------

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


# ----------------------------------------------------------------------------------------------
# Detector on every point (inference mode, BatchNorm folded)
# ----------------------------------------------------------------------------------------------

def _fold(params, stats, name, i, eps):
    """Dense ``dense_i`` followed by ``bn_i`` (running statistics) -> (W (c_in, c_out), b)."""
    w = params[name][f"dense_{i}"]["kernel"]
    bn, st = params[name][f"bn_{i}"], stats[name][f"bn_{i}"]
    mul = bn["scale"] * jax.lax.rsqrt(st["var"] + eps)
    return w * mul[None, :], bn["bias"] - st["mean"] * mul


def _detector_layers(variables, config: FeatNetConfig):
    """The detector's weights with BatchNorm folded in (inference mode)."""
    p = variables["params"]["detector"]
    st = variables["batch_stats"]["detector"]
    eps = config.bn_epsilon
    point = [_fold(p, st, "point_mlp", i, eps) for i in range(len(config.detector_mlp))]
    head = [_fold(p, st, "head_mlp", i, eps) for i in range(len(config.detector_head))]
    att = (p["attention"]["kernel"], p["attention"]["bias"])
    ori = (p["orientation"]["kernel"], p["orientation"]["bias"])
    return point, head, att, ori


def _detector_chunk(table, centre_ids, idx, point, head, att, ori):
    """Detector for C centres whose balls are ``idx (C, ns)``; ``table (N, c1)`` = first layer.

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
            h = jax.nn.relu(h @ w + b)
        w, b = point[-1]
        # max over the points commutes with the monotone (+ b, ReLU) of the last layer
        h = jax.nn.relu(jnp.max((h @ w).reshape(c, ns, -1), axis=1) + b)
    for w, b in head:
        h = jax.nn.relu(h @ w + b)
    a = jax.nn.softplus(h @ att[0] + att[1])[:, 0]
    v = h @ ori[0] + ori[1]
    return a, jnp.arctan2(v[:, 1], v[:, 0])


def _detect_all(variables, pc, idx, config: FeatNetConfig):
    """Attention and orientation with every point of ``pc (N, 3)`` as a centre."""
    n = pc.shape[0]
    point, head, att, ori = _detector_layers(variables, config)
    w0 = point[0][0] * (1.0 / config.radius)                              # (3, c1)
    # first layer, affine in (p - c) / r: A(p) - A(c), with A(p) = p W0 / r (per coordinate)
    table = pc[:, 0:1] * w0[0] + pc[:, 1:2] * w0[1] + pc[:, 2:3] * w0[2]  # (N, c1)
    c = max(1, min(config.chunk_size, n))
    n_chunks = -(-n // c)
    pad = n_chunks * c - n
    ids = jnp.arange(n + pad, dtype=jnp.int32) % n
    idx_p = jnp.maximum(jnp.concatenate([idx, idx[:pad]]) if pad else idx, 0)
    fn = lambda a: _detector_chunk(table, a[0], a[1], point, head, att, ori)
    a, o = jax.lax.map(fn, (ids.reshape(n_chunks, c), idx_p.reshape(n_chunks, c, -1)))
    return a.reshape(-1)[:n], o.reshape(-1)[:n]


# ----------------------------------------------------------------------------------------------
# detect_and_describe
# ----------------------------------------------------------------------------------------------

def _select(scores, keep, beta, m):
    """Indices of the ``m`` strongest kept points, descending; ``-inf`` scores mark padding."""
    n = scores.shape[0]
    thr = beta * jnp.max(scores)
    s = jnp.where(keep & (scores >= thr), scores, -jnp.inf)
    if n < m:
        s = jnp.concatenate([s, jnp.full((m - n,), -jnp.inf, s.dtype)])
    order = jnp.argsort(-s, stable=True)[:m].astype(jnp.int32)   # ties: lower index first
    sel = s[order]
    mask = sel > -jnp.inf
    return jnp.where(mask, order, 0), sel, mask


@functools.partial(jax.jit, static_argnames=("config",))
def _detect_and_describe(variables, points, key, config: FeatNetConfig) -> Features:
    points = points.astype(jnp.float32)
    # centre the cloud: (p - c) / r is unchanged, the first layer's A(p) - A(c) loses less
    pc = points - jnp.mean(points, axis=0)
    idx, _ = ball_query(pc, pc, config.radius, config.nsample, key=key,
                        chunk_size=config.chunk_size)
    attention, orientation = _detect_all(variables, pc, idx, config)
    keep = nms(pc, attention, config.nms_radius, config.nms_neighbors)
    kp, scores, mask = _select(attention, keep, config.beta, config.max_keypoints)
    angles = orientation[kp]
    grouped = group_points(pc, pc[kp], idx[kp], config.radius, angles=angles)
    desc = FeatNet(config).apply(variables, grouped, False, method=FeatNet.describe)
    m = mask[:, None]
    return Features(keypoints=jnp.where(m, points[kp], 0.0),
                    descriptors=jnp.where(m, desc, 0.0),
                    scores=jnp.where(mask, scores, 0.0),
                    orientations=jnp.where(mask, angles, 0.0),
                    mask=mask,
                    num_valid=jnp.sum(mask, dtype=jnp.int32))


def _check_points(points, config: FeatNetConfig, what: str):
    shape = jnp.shape(points)
    if len(shape) != 2 or shape[1] < 3:
        raise PointCloudError(f"{what}: points must be an (N, 3) array of x y z coordinates "
                              f"(extra columns are ignored), got shape {tuple(shape)}")
    if shape[0] < config.min_points:
        raise PointCloudError(
            f"{what}: the point cloud has {shape[0]} points, fewer than the {config.min_points} "
            f"the model needs (FeatNetConfig.min_points)")
    if not isinstance(points, jax.core.Tracer):
        finite = jnp.isfinite(jnp.asarray(points)[:, :3]).all(axis=1)
        bad = int(shape[0] - jnp.sum(finite))
        if bad:
            raise PointCloudError(
                f"{what}: {bad} of {shape[0]} points are NaN or Inf; remove them first "
                f"(featnet_jax.io.clean_points)")
    return points[:, :3] if shape[1] > 3 else points


def detect_and_describe(variables, points, key=None,
                        config: FeatNetConfig = FeatNetConfig()) -> Features:
    """3DFeat-Net keypoints and descriptors of one point cloud (REFERENCE.md "Inference").

    Every point is a cluster centre for the detector (ball query of ``config.nsample`` points
    within ``config.radius``; a keyed uniformly random subset of the in-radius points when ``key``
    is given, else the first ``nsample`` in index order), which gives attention and orientation
    for every point, computed in chunks of ``config.chunk_size`` centres (memory bound). Then
    :func:`nms` with ``config.nms_radius`` / ``config.nms_neighbors``, the threshold
    ``attention >= config.beta * max attention``, and the ``M = config.max_keypoints`` strongest
    points; only those are described, each cluster rotated by ``R(-orientation)`` about z.
    BatchNorm uses its running statistics (inference mode).

    The work is one jitted pure function (``config`` static); this wrapper only checks the input
    shape (and, for concrete arrays, finiteness), so it can be called inside ``jax.jit`` and
    under ``jax.vmap`` for a batch of equal-size clouds.

    Args:
      variables: ``{'params', 'batch_stats'}`` of :class:`featnet_jax.model.FeatNet`.
      points: (N, 3) float32, metres (extra columns, e.g. normals, are ignored), N >=
        ``config.min_points``.
      key: optional PRNG key for the random ball subsets; results are deterministic for a key.
      config: :class:`FeatNetConfig` (hashable; a static argument).

    Returns:
      :class:`Features` with ``M = config.max_keypoints`` rows: keypoints (M, 3) (input points),
      descriptors (M, d) (unit norm; zeros for invalid rows), scores (M,) attention, descending
      (0 for invalid rows), orientations (M,) radians, mask (M,) bool (the first ``num_valid``
      rows), num_valid () int32 (fewer than M when NMS and the threshold leave fewer points).

    Raises:
      PointCloudError: wrong shape, too few points, or non-finite coordinates.
    """
    points = _check_points(points, config, "detect_and_describe")
    return _detect_and_describe(variables, points, key, config)


def detect(variables, points, key=None, config: FeatNetConfig = FeatNetConfig()):
    """Detector attention and orientation with every point as a centre (no NMS).

    Args/raises as :func:`detect_and_describe`. Returns attention (N,) >= 0 and orientation
    (N,) radians.
    """
    points = _check_points(points, config, "detect")
    return _detect_jit(variables, points, key, config)


@functools.partial(jax.jit, static_argnames=("config",))
def _detect_jit(variables, points, key, config: FeatNetConfig):
    pc = points.astype(jnp.float32) - jnp.mean(points.astype(jnp.float32), axis=0)
    idx, _ = ball_query(pc, pc, config.radius, config.nsample, key=key,
                        chunk_size=config.chunk_size)
    return _detect_all(variables, pc, idx, config)
