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

import jax
import jax.numpy as jnp

from featnet_jax.config import FeatNetConfig
from featnet_jax.errors import PointCloudError
from featnet_jax.features import Features
from featnet_jax.grouping import ball_query, first_true, group_points, rotate_z
from featnet_jax.model import FeatNet, matmul
from featnet_jax.orientation import cluster_angles

__all__ = ["nms", "detect_and_describe", "detect", "ball_query_pruned", "bucket_size"]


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
# Ball query with spatial pruning (same result as grouping.ball_query)
# ----------------------------------------------------------------------------------------------

_XBITS = 24          # x quantisation of the sort key: row * 2**25 + x_q, x_q < 2**24 + 1


def _row_keys(xyz, ymin, row_h, xmin, xq, max_rows):
    row = jnp.clip(jnp.floor((xyz[:, 1] - ymin) / row_h), 0, max_rows - 1).astype(jnp.int32)
    xk = jnp.clip(jnp.floor((xyz[:, 0] - xmin) / xq), 0, 2 ** _XBITS).astype(jnp.int32)
    return row, row * (2 ** (_XBITS + 1)) + xk


def _ball_query_pruned(points, centres, radius, nsample, capacity, block_size, max_rows,
                       group_size):
    """First ``nsample`` in-radius points (index order) of each centre, like
    :func:`featnet_jax.grouping.ball_query` without a key, comparing each centre only with
    candidate points near it.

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
        cnt = jnp.minimum(total, nsample)
        idx = jnp.take_along_axis(cnd[:, None, :], jnp.minimum(slot, cap - 1), axis=-1)
        j = jnp.arange(nsample, dtype=jnp.int32)
        idx = jnp.where(j < cnt[..., None], idx, idx[..., :1])
        idx = jnp.where(cnt[..., None] > 0, idx, -1)
        return idx.astype(jnp.int32), cnt.astype(jnp.int32)

    idx, cnt = jax.lax.map(group, (table.reshape(ng, group_size, b),
                                   cand.reshape(ng, group_size, cap)))
    dest = jnp.where(valid_c, table, m).reshape(-1)
    out_idx = jnp.full((m, nsample), -1, jnp.int32).at[dest].set(
        idx.reshape(-1, nsample), mode="drop", unique_indices=True)
    out_cnt = jnp.zeros((m,), jnp.int32).at[dest].set(cnt.reshape(-1), mode="drop",
                                                      unique_indices=True)
    return out_idx, out_cnt, overflow


@functools.partial(jax.jit, static_argnames=("nsample", "capacity", "block_size", "max_rows",
                                             "group_size", "chunk_size"))
def ball_query_pruned(points, centres, radius, nsample, key=None, *, capacity=1280,
                      block_size=64, max_rows=32, group_size=16, chunk_size=1024):
    """:func:`featnet_jax.grouping.ball_query` (same arguments, same result), faster for many
    centres: each block of centres is compared with the few points near it instead of all N
    (see :func:`_ball_query_pruned`). Where a block has more than ``capacity`` candidate points
    (very dense clouds), the dense :func:`~featnet_jax.grouping.ball_query` is used instead, so
    the result never changes. Under ``vmap`` both paths run (``lax.cond`` becomes a select).

    Args:
      points: (N, 3) float32, metres; centres: (M, 3); radius: metres; nsample: static.
      key: optional PRNG key: a uniformly random in-radius subset, as ``ball_query``.
      capacity, block_size, max_rows, group_size: static tiling (memory ~ group_size *
        block_size * capacity * 12 bytes); chunk_size: for the dense fallback.

    Returns:
      indices (M, nsample) int32 (-1 rows for empty balls), counts (M,) int32.
    """
    points = jnp.asarray(points, jnp.float32)
    centres = jnp.asarray(centres, jnp.float32)
    perm = None
    if key is not None:
        perm = jax.random.permutation(key, points.shape[0]).astype(jnp.int32)
        points = points[perm]
    idx, cnt, overflow = _ball_query_pruned(points, centres, radius, nsample, capacity,
                                            block_size, max_rows, group_size)
    idx, cnt = jax.lax.cond(
        overflow, lambda: ball_query(points, centres, radius, nsample, chunk_size=chunk_size),
        lambda: (idx, cnt))
    if perm is not None:
        idx = jnp.where(idx >= 0, perm[jnp.maximum(idx, 0)], -1)
    return idx, cnt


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


def _detect_all(variables, pc, idx, config: FeatNetConfig):
    """Attention and orientation with every point of ``pc (N, 3)`` as a centre."""
    n = pc.shape[0]
    point, head, att, ori = _detector_layers(variables, config)
    w0 = point[0][0] * (1.0 / config.radius)                              # (3, c1)
    # first layer, affine in (p - c) / r: A(p) - A(c), with A(p) = p W0 / r (per coordinate)
    table = pc[:, 0:1] * w0[0] + pc[:, 1:2] * w0[1] + pc[:, 2:3] * w0[2]  # (N, c1)
    # small tiles keep each tile's activations (tile * nsample rows) in cache: on a 2-core
    # Xeon, 128 centres ran ~2x faster than 2048 (benchmarks/inference.py)
    c = max(1, min(config.chunk_size, _DETECTOR_TILE, n))
    n_chunks = -(-n // c)
    pad = n_chunks * c - n
    ids = jnp.arange(n + pad, dtype=jnp.int32) % n
    idx_p = jnp.maximum(jnp.concatenate([idx, idx[:pad]]) if pad else idx, 0)
    fn = lambda a: _detector_chunk(table, a[0], a[1], point, head, att, ori,
                                   config.matmul_dtype)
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


def bucket_size(n: int, steps_per_octave: int = 8) -> int:
    """The padded point count of an ``n``-point cloud: ``n`` rounded up to a multiple of
    ``2**(floor(log2 n) - log2 steps_per_octave)``, so clouds of any size share a few compiled
    shapes (8 a doubling) at most 12.5 % extra points; powers of two (e.g. 16,384) are kept."""
    n = int(n)
    step = 1 << max(0, n.bit_length() - 1 - (steps_per_octave.bit_length() - 1))
    return -(-n // step) * step


def _pad_copies(points, num_valid, radius):
    """``points (Np, 3)`` whose rows from ``num_valid`` on are padding -> the same array with
    each padding row replaced by a real point shifted along x beyond the cloud by more than
    ``radius``: a translated copy that is never within ``radius`` of a real point (so it joins
    no real ball and no real NMS neighbourhood) and keeps the ball query's blocks as dense as
    the real ones. Returns (points, valid (Np,) bool)."""
    n = points.shape[0]
    i = jnp.arange(n, dtype=jnp.int32)
    valid = i < num_valid
    real = jnp.where(valid[:, None], points, points[:1])
    lo, hi = jnp.min(real[:, 0]), jnp.max(real[:, 0])
    shift = jnp.zeros((3,), jnp.float32).at[0].set(hi - lo + 2.0 * radius + 1.0)
    copies = points[i % jnp.maximum(num_valid, 1)] + shift
    return jnp.where(valid[:, None], points, copies), valid


@functools.partial(jax.jit, static_argnames=("config",))
def _detect_and_describe(variables, points, key, config: FeatNetConfig,
                         num_valid=None) -> Features:
    points = points.astype(jnp.float32)
    valid = None
    if num_valid is not None:   # rows from num_valid on are padding (detect_and_describe)
        points, valid = _pad_copies(points, num_valid,
                                    max(config.radius, config.nms_radius))
        mean = jnp.sum(jnp.where(valid[:, None], points, 0.0), axis=0) / num_valid
    else:
        mean = jnp.mean(points, axis=0)
    # centre the cloud: (p - c) / r is unchanged, the first layer's A(p) - A(c) loses less
    pc = points - mean
    idx, counts = ball_query_pruned(pc, pc, config.radius, config.nsample, key,
                                    chunk_size=config.chunk_size)
    attention, orientation = _detect_all(variables, pc, idx, config)
    if valid is not None:
        attention = jnp.where(valid, attention, -jnp.inf)
    keep = nms(pc, attention, config.nms_radius, config.nms_neighbors)
    kp, scores, mask = _select(attention, keep, config.beta, config.max_keypoints)
    local = group_points(pc, pc[kp], idx[kp], config.radius)
    angles = cluster_angles(orientation[kp], local, counts[kp], config.orientation,
                            config.use_rotation)
    grouped = rotate_z(local, -angles[:, None])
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
                        config: FeatNetConfig = FeatNetConfig(), pad: bool = True) -> Features:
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
    under ``jax.vmap`` for a batch of equal-size clouds. A concrete cloud is padded to
    :func:`bucket_size` points first (``pad``), so that clouds of different sizes reuse a few
    compiled programs instead of compiling one each: the padding rows are translated copies of
    real points far outside the cloud, excluded from every ball, NMS neighbourhood and keypoint,
    so the result is the unpadded one (tested; with a ``key`` the random ball subsets are drawn
    over the padded cloud). Traced inputs (under ``jit``/``vmap``) are not padded.

    Args:
      variables: ``{'params', 'batch_stats'}`` of :class:`featnet_jax.model.FeatNet`.
      points: (N, 3) float32, metres (extra columns, e.g. normals, are ignored), N >=
        ``config.min_points``.
      key: optional PRNG key for the random ball subsets; results are deterministic for a key.
      config: :class:`FeatNetConfig` (hashable; a static argument).
      pad: pad concrete clouds to :func:`bucket_size` points (no effect on the result).

    Returns:
      :class:`Features` with ``M = config.max_keypoints`` rows: keypoints (M, 3) (input points),
      descriptors (M, d) (unit norm; zeros for invalid rows), scores (M,) attention, descending
      (0 for invalid rows), orientations (M,) radians, mask (M,) bool (the first ``num_valid``
      rows), num_valid () int32 (fewer than M when NMS and the threshold leave fewer points).

    Raises:
      PointCloudError: wrong shape, too few points, or non-finite coordinates.
    """
    points = _check_points(points, config, "detect_and_describe")
    n = points.shape[0]
    if pad and not isinstance(points, jax.core.Tracer) and bucket_size(n) != n:
        padded = jnp.pad(jnp.asarray(points, jnp.float32), ((0, bucket_size(n) - n), (0, 0)))
        return _detect_and_describe(variables, padded, key, config, jnp.int32(n))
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
    idx, _ = ball_query_pruned(pc, pc, config.radius, config.nsample, key,
                               chunk_size=config.chunk_size)
    return _detect_all(variables, pc, idx, config)
