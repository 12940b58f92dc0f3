"""Descriptor matching and RANSAC rigid registration in JAX (paper Sec. 5.3 protocol).

Protocol (REFERENCE.md "RANSAC"): each keypoint of the source cloud is matched to its nearest
descriptor in the target cloud (no ratio test, no mutual check); RANSAC draws 3-point minimal
samples, fits a rigid transform (Kabsch), counts inliers within 1.0 m, adapts the iteration
count to 99 % confidence, ``N = log(1 - 0.99) / log(1 - w^3)`` with ``w`` the best inlier fraction
so far (at least 10, at most 10,000 iterations), and finally refits the transform by least
squares on the inliers of the best model (no ICP).

Implementation: hypotheses are drawn and scored ``config.batch_size`` at a time (vectorised,
residuals per coordinate) inside a ``lax.while_loop``. The sequential adaptive rule is emulated
exactly: within a batch, a running maximum of the inlier counts gives, for every hypothesis, the
``N`` a sequential RANSAC would have had after it, and the loop stops at the first hypothesis
whose 1-based index reaches its ``N``; hypotheses after that point in the batch are discarded.
The sample of hypothesis ``i`` is row ``i`` of one stream of uniforms drawn from ``key``, so the reported ``iterations``,
the chosen model and the result are exactly those of a sequential RANSAC (``batch_size`` 1)
reading the same stream of samples, whatever the batch size.
Every drawn sample counts as an iteration, degenerate ones included.

Minimal-sample fit: a closed-form least-squares rotation for three points (the two triangles'
planes are aligned, then a 2-D Procrustes angle in the plane; equal to Kabsch for any sample whose
triangles have the same orientation, which all inlier samples do) — no SVD per hypothesis.

Success rule: ``success`` is True iff a non-degenerate model was found and the final model has
at least ``MIN_INLIERS`` = 4 inliers, i.e. the 3 sample points plus at least one supporting
correspondence (a 3-point model always explains its own sample).
"""
from __future__ import annotations

import functools
import math
from typing import NamedTuple

import jax
import jax.numpy as jnp

from featnet_jax.config import RansacConfig
from featnet_jax.features import Features

MIN_INLIERS = 4
"""Fewest inliers of the final model for ``success`` (3-point sample + one supporter)."""

NULL_PERMUTATIONS = 3
"""Random re-pairings of the matches :func:`null_inliers` scores (it keeps the largest count)."""
_NULL_STREAM = 1
"""Folded into the pair's RANSAC key for :func:`null_inliers` (a stream of its own)."""

_DEGENERATE_SIN = 1e-3
"""Samples whose triangle (in src or dst) has sin(angle at vertex 0) below this are degenerate."""
_DEGENERATE_AREA = 1e-6
"""...or twice its area below this (m^2): repeated or collinear points."""


class RansacResult(NamedTuple):
    """Result of :func:`ransac`.

    Attributes:
      transform: (4, 4) float32, maps src points onto dst points (``dst ~ R src + t``).
      num_inliers: () int32, correspondences within ``config.threshold`` under ``transform``.
      iterations: () int32, hypotheses a sequential RANSAC would have drawn by the adaptive rule
        (capped at ``config.max_iterations``; 0 when fewer than 3 valid correspondences).
      success: () bool, a non-degenerate model with at least ``MIN_INLIERS`` inliers.
      inlier_mask: (C,) bool, inliers of ``transform`` (masked correspondences are False).
    """

    transform: jax.Array
    num_inliers: jax.Array
    iterations: jax.Array
    success: jax.Array
    inlier_mask: jax.Array


class RegistrationResult(NamedTuple):
    """Result of :func:`register_features`.

    Attributes:
      transform: (4, 4) float32, maps source-cloud points into the target cloud's frame.
      num_inliers: () int32, RANSAC inliers among the matches.
      iterations: () int32, adaptive RANSAC iteration count.
      success: () bool, see :class:`RansacResult`.
      num_matches: () int32, matches used (valid source keypoints, if the target has any).
      src_idx: (M_src,) int32, source keypoint row of each match (``arange(M_src)``).
      tgt_idx: (M_src,) int32, target keypoint row matched to each source keypoint.
    """

    transform: jax.Array
    num_inliers: jax.Array
    iterations: jax.Array
    success: jax.Array
    num_matches: jax.Array
    src_idx: jax.Array
    tgt_idx: jax.Array


# ----------------------------------------------------------------------------------------------
# Matching
# ----------------------------------------------------------------------------------------------

@jax.jit
def match_descriptors(desc1: jax.Array, desc2: jax.Array,
                      mask2: jax.Array | None = None) -> tuple[jax.Array, jax.Array]:
    """Nearest neighbour of every row of ``desc1`` among the rows of ``desc2`` (Euclidean).

    No ratio test and no mutual check (the paper's protocol).

    Args:
      desc1: (M1, d) float32 descriptors.
      desc2: (M2, d) float32 descriptors.
      mask2: (M2,) bool or None; rows of ``desc2`` where False are never chosen.

    Returns:
      ``(indices (M1,) int32, sq_dist (M1,) float32)``; ``sq_dist`` is +inf when ``mask2`` has
      no True entry.
    """
    desc1 = jnp.asarray(desc1, jnp.float32)
    desc2 = jnp.asarray(desc2, jnp.float32)
    d2 = (jnp.sum(desc1 * desc1, axis=1)[:, None] + jnp.sum(desc2 * desc2, axis=1)[None, :]
          - 2.0 * (desc1 @ desc2.T))
    d2 = jnp.maximum(d2, 0.0)
    if mask2 is not None:
        d2 = jnp.where(jnp.asarray(mask2, bool)[None, :], d2, jnp.inf)
    idx = jnp.argmin(d2, axis=1).astype(jnp.int32)
    return idx, jnp.take_along_axis(d2, idx[:, None], axis=1)[:, 0]


# ----------------------------------------------------------------------------------------------
# Rigid fits
# ----------------------------------------------------------------------------------------------

def kabsch(src: jax.Array, dst: jax.Array,
           weights: jax.Array | None = None) -> tuple[jax.Array, jax.Array]:
    """Weighted least-squares rigid transform: ``argmin_{R,t} sum_i w_i |R src_i + t - dst_i|^2``.

    SVD of the weighted cross-covariance, with the reflection case fixed (det R = +1).

    Args:
      src: (n, 3) float32 points, metres.
      dst: (n, 3) float32 points, metres.
      weights: (n,) non-negative weights or None (all ones). An all-zero weight vector gives the
        identity rotation.

    Returns:
      ``(R (3, 3), t (3,))`` float32 with ``dst ~ src @ R.T + t``.
    """
    src = jnp.asarray(src, jnp.float32)
    dst = jnp.asarray(dst, jnp.float32)
    w = jnp.ones(src.shape[:-1], jnp.float32) if weights is None else jnp.asarray(
        weights, jnp.float32)
    wsum = jnp.sum(w)
    wn = w / jnp.where(wsum > 0, wsum, 1.0)
    cs = wn @ src
    cd = wn @ dst
    H = (src - cs).T @ ((dst - cd) * wn[:, None])  # (3, 3) = sum w p q^T
    U, _, Vt = jnp.linalg.svd(H)
    M = Vt.T @ U.T
    det = (M[0, 0] * (M[1, 1] * M[2, 2] - M[1, 2] * M[2, 1])
           - M[0, 1] * (M[1, 0] * M[2, 2] - M[1, 2] * M[2, 0])
           + M[0, 2] * (M[1, 0] * M[2, 1] - M[1, 1] * M[2, 0]))
    d = jnp.where(det < 0, -1.0, 1.0)
    D = jnp.diag(jnp.stack([jnp.ones_like(d), jnp.ones_like(d), d]))
    R = Vt.T @ D @ U.T
    R = jnp.where(wsum > 0, R, jnp.eye(3, dtype=jnp.float32))
    t = cd - R @ cs
    return R, t


def _normalize(v, eps=1e-30):
    n = jnp.sqrt(v[0] * v[0] + v[1] * v[1] + v[2] * v[2])
    inv = 1.0 / jnp.maximum(n, eps)
    return (v[0] * inv, v[1] * inv, v[2] * inv), n


def _cross(a, b):
    return (a[1] * b[2] - a[2] * b[1], a[2] * b[0] - a[0] * b[2], a[0] * b[1] - a[1] * b[0])


def _dot(a, b):
    return a[0] * b[0] + a[1] * b[1] + a[2] * b[2]


def _triangle_frame(p0, p1, p2):
    """Centroid, orthonormal frame (e1 along edge 0->1, e3 normal) and degeneracy of triangles.

    Each argument is a tuple of 3 arrays (x, y, z), shape (B,).
    """
    c = tuple((p0[k] + p1[k] + p2[k]) * (1.0 / 3.0) for k in range(3))
    u = tuple(p1[k] - p0[k] for k in range(3))
    v = tuple(p2[k] - p0[k] for k in range(3))
    e1, nu = _normalize(u)
    e3, ncross = _normalize(_cross(u, v))
    _, nv = _normalize(v)
    e2 = _cross(e3, e1)
    degenerate = ((ncross <= _DEGENERATE_SIN * nu * nv) | (ncross <= _DEGENERATE_AREA))
    return c, (e1, e2, e3), degenerate


def _fit_minimal(s0, s1, s2, d0, d1, d2):
    """Least-squares rotation + translation mapping three src points onto three dst points.

    Arguments are tuples of (B,) coordinate arrays. Returns (R as 9 arrays row-major, t as 3
    arrays, degenerate (B,) bool).
    """
    cs, (e1, e2, e3), deg_s = _triangle_frame(s0, s1, s2)
    cd, (f1, f2, f3), deg_d = _triangle_frame(d0, d1, d2)
    sdot = 0.0
    scross = 0.0
    for sp, dp in ((s0, d0), (s1, d1), (s2, d2)):
        p = tuple(sp[k] - cs[k] for k in range(3))
        q = tuple(dp[k] - cd[k] for k in range(3))
        ax, ay = _dot(p, e1), _dot(p, e2)
        bx, by = _dot(q, f1), _dot(q, f2)
        sdot = sdot + ax * bx + ay * by
        scross = scross + ax * by - ay * bx
    r = jnp.sqrt(sdot * sdot + scross * scross)
    ok = r > 0
    inv = 1.0 / jnp.where(ok, r, 1.0)
    c = jnp.where(ok, sdot * inv, 1.0)
    s = scross * inv
    # R = F Rz(theta) E^T = g1 e1^T + g2 e2^T + f3 e3^T with g1 = c f1 + s f2, g2 = c f2 - s f1.
    g1 = tuple(c * f1[k] + s * f2[k] for k in range(3))
    g2 = tuple(c * f2[k] - s * f1[k] for k in range(3))
    R = [g1[i] * e1[j] + g2[i] * e2[j] + f3[i] * e3[j] for i in range(3) for j in range(3)]
    t = [cd[i] - (R[3 * i] * cs[0] + R[3 * i + 1] * cs[1] + R[3 * i + 2] * cs[2])
         for i in range(3)]
    return R, t, deg_s | deg_d | ~ok


def _count_inliers(R, t, sxyz, dxyz, mask, thr2):
    """Inlier counts of B hypotheses over C correspondences, residuals per coordinate.

    R: 9 arrays (B,), t: 3 arrays (B,), sxyz/dxyz: 3 arrays (C,), mask (C,) bool.
    Returns (B,) int32.
    """
    sx, sy, sz = (a[None, :] for a in sxyz)
    res2 = 0.0
    for i in range(3):
        ri = (R[3 * i][:, None] * sx + R[3 * i + 1][:, None] * sy + R[3 * i + 2][:, None] * sz
              + (t[i][:, None] - dxyz[i][None, :]))
        res2 = res2 + ri * ri
    return jnp.sum((res2 < thr2) & mask[None, :], axis=1, dtype=jnp.int32)


def _adaptive_iterations(count, n_valid, config: RansacConfig):
    """``N = log(1 - p) / log(1 - w^3)`` for ``w = count / n_valid``, clipped to [min, max]."""
    w = jnp.maximum(count, 0).astype(jnp.float32) / jnp.maximum(n_valid, 1).astype(jnp.float32)
    w3 = w * w * w
    log_fail = math.log(1.0 - config.confidence)
    denom = jnp.log1p(-jnp.minimum(w3, 1.0))  # -inf when w == 1
    n = jnp.where(w3 > 0, jnp.ceil(log_fail / jnp.where(w3 > 0, denom, -1.0)),
                  float(config.max_iterations))
    n = jnp.where(jnp.isfinite(n), n, float(config.max_iterations))
    return jnp.clip(n, config.min_iterations, config.max_iterations).astype(jnp.int32)


# ----------------------------------------------------------------------------------------------
# RANSAC
# ----------------------------------------------------------------------------------------------

@functools.partial(jax.jit, static_argnames=("config",))
def ransac(src: jax.Array, dst: jax.Array, key: jax.Array, mask: jax.Array | None = None,
           config: RansacConfig = RansacConfig()) -> RansacResult:
    """RANSAC rigid registration of putative correspondences ``src[i] <-> dst[i]``.

    Args:
      src: (C, 3) float32, source points, metres.
      dst: (C, 3) float32, corresponding target points, metres.
      key: a ``jax.random`` key; results are a deterministic function of (inputs, key) and do
        not depend on ``config.batch_size``.
      mask: (C,) bool or None; correspondences where False are never sampled nor counted.
      config: :class:`RansacConfig` (static): threshold 1.0 m, confidence 0.99, iterations
        in [10, 10,000], batch_size hypotheses per vectorised batch.

    Returns:
      :class:`RansacResult`. The transform is the least-squares refit on the inliers of the best
      minimal-sample model (kept only if it has at least as many inliers; else the minimal
      model). ``iterations`` is the sequential adaptive count (see the module docstring).
    """
    src = jnp.asarray(src, jnp.float32)
    dst = jnp.asarray(dst, jnp.float32)
    C = src.shape[0]
    mask = jnp.ones((C,), bool) if mask is None else jnp.asarray(mask, bool)
    B = int(config.batch_size)
    thr2 = float(config.threshold) ** 2
    n_valid = jnp.sum(mask, dtype=jnp.int32)
    # Indices of the valid correspondences first (stable): valid_idx[:n_valid].
    slot = jnp.where(mask, jnp.cumsum(mask, dtype=jnp.int32) - 1, C)
    valid_idx = jnp.zeros((C,), jnp.int32).at[slot].set(jnp.arange(C, dtype=jnp.int32),
                                                         mode="drop")
    sxyz = (src[:, 0], src[:, 1], src[:, 2])
    dxyz = (dst[:, 0], dst[:, 1], dst[:, 2])

    # The whole stream of uniforms up front: hypothesis i uses u_all[i] (padded by one batch).
    u_all = jnp.concatenate([jax.random.uniform(key, (config.max_iterations, 3), jnp.float32),
                             jnp.zeros((B, 3), jnp.float32)])

    def sample(first):
        """(B,) x 3 distinct indices into the valid correspondences for hypotheses
        ``first, ..., first + B - 1``; hypothesis i's sample depends on (key, i) only."""
        u = jax.lax.dynamic_slice(u_all, (first, 0), (B, 3)).T
        nf = n_valid.astype(jnp.float32)

        def draw(ui, m):  # uniform integer in [0, n_valid - m)
            return jnp.minimum((ui * jnp.maximum(nf - m, 1.0)).astype(jnp.int32),
                               jnp.maximum(n_valid - m - 1, 0))

        a = draw(u[0], 0)
        b = draw(u[1], 1)
        b = b + (b >= a)
        c = draw(u[2], 2)
        lo, hi = jnp.minimum(a, b), jnp.maximum(a, b)
        c = c + (c >= lo)
        c = c + (c >= hi)
        return valid_idx[a], valid_idx[b], valid_idx[c]

    def pts(xyz, i):
        return tuple(x[i] for x in xyz)

    def body(state):
        it, batch, best_count, best_R, best_t, _ = state
        ia, ib, ic = sample(batch * B)
        R, t, degenerate = _fit_minimal(pts(sxyz, ia), pts(sxyz, ib), pts(sxyz, ic),
                                        pts(dxyz, ia), pts(dxyz, ib), pts(dxyz, ic))
        counts = jnp.where(degenerate, -1, _count_inliers(R, t, sxyz, dxyz, mask, thr2))
        # Sequential emulation: best count so far after each hypothesis of the batch.
        prefix = jnp.maximum(jax.lax.cummax(counts), best_count)
        needed = _adaptive_iterations(prefix, n_valid, config)
        index = it + 1 + jnp.arange(B, dtype=jnp.int32)  # 1-based global hypothesis index
        stop = index >= needed
        any_stop = jnp.any(stop)
        j_stop = jnp.where(any_stop, jnp.argmax(stop), B - 1)
        considered = jnp.arange(B) <= j_stop
        jb = jnp.argmax(jnp.where(considered, counts, -2))
        better = counts[jb] > best_count
        R_b = jnp.stack([r[jb] for r in R]).reshape(3, 3)
        t_b = jnp.stack([x[jb] for x in t])
        return (it + j_stop.astype(jnp.int32) + 1, batch + 1,
                jnp.where(better, counts[jb], best_count),
                jnp.where(better, R_b, best_R), jnp.where(better, t_b, best_t), any_stop)

    def cond(state):
        return ~state[-1]

    init = (jnp.int32(0), jnp.int32(0), jnp.int32(-1), jnp.eye(3, dtype=jnp.float32),
            jnp.zeros(3, jnp.float32), n_valid < 3)
    it, _, best_count, R0, t0, _ = jax.lax.while_loop(cond, body, init)

    def inliers_of(R, t):
        res = src @ R.T + t - dst
        return (jnp.sum(res * res, axis=1) < thr2) & mask

    has_model = best_count >= 0
    inl0 = inliers_of(R0, t0)
    R1, t1 = kabsch(src, dst, inl0.astype(jnp.float32))
    inl1 = inliers_of(R1, t1)
    use_refit = jnp.sum(inl1) >= jnp.sum(inl0)
    R = jnp.where(use_refit, R1, R0)
    t = jnp.where(use_refit, t1, t0)
    inl = jnp.where(use_refit, inl1, inl0) & has_model
    R = jnp.where(has_model, R, jnp.eye(3, dtype=jnp.float32))
    t = jnp.where(has_model, t, 0.0)
    T = jnp.eye(4, dtype=jnp.float32).at[:3, :3].set(R).at[:3, 3].set(t)
    num_inliers = jnp.sum(inl, dtype=jnp.int32)
    success = has_model & (num_inliers >= MIN_INLIERS)
    iterations = jnp.where(n_valid < 3, 0, it).astype(jnp.int32)
    return RansacResult(T, num_inliers, iterations, success, inl)


@functools.partial(jax.jit, static_argnames=("config", "permutations"))
def null_inliers(src: jax.Array, dst: jax.Array, key: jax.Array, mask: jax.Array | None = None,
                 config: RansacConfig = RansacConfig(),
                 permutations: int = NULL_PERMUTATIONS) -> jax.Array:
    """Chance consensus of putative correspondences: the inliers RANSAC finds once the pairing
    is destroyed, a per-pair null for :func:`ransac`'s inlier count.

    The valid target points are randomly permuted among the valid source points
    (``permutations`` times) and the same RANSAC runs on each re-pairing; the result is the
    largest inlier count. It measures how much consensus the keypoints' geometry alone gives
    (dense, compact clouds give more by chance), so that the real count can be judged against
    it (:mod:`featnet_jax.acceptance`).

    Args:
      src: (C, 3) float32, source points, metres.
      dst: (C, 3) float32, corresponding target points, metres.
      key: a ``jax.random`` key (e.g. the pair's RANSAC key: a stream of its own is folded out
        of it); the result is a deterministic function of (inputs, key).
      mask: (C,) bool or None; correspondences where False are neither permuted nor counted.
      config: :class:`RansacConfig` (static), as for the real registration.
      permutations: random re-pairings (static).

    Returns:
      () int32, the most inliers over the re-pairings.
    """
    src = jnp.asarray(src, jnp.float32)
    dst = jnp.asarray(dst, jnp.float32)
    C = src.shape[0]
    mask = jnp.ones((C,), bool) if mask is None else jnp.asarray(mask, bool)
    # Valid correspondences first, in row order; the mask then is a prefix.
    order = jnp.argsort(jnp.where(mask, 0, 1), stable=True)
    src_v, dst_v = src[order], dst[order]
    mask_v = jnp.arange(C) < jnp.sum(mask, dtype=jnp.int32)

    def one(k):
        k_perm, k_ransac = jax.random.split(k)
        # A random order of the valid rows, the invalid ones last (keys above every uniform).
        perm = jnp.argsort(jnp.where(mask_v, jax.random.uniform(k_perm, (C,)), 2.0))
        return ransac(src_v, dst_v[perm], k_ransac, mask_v, config).num_inliers

    keys = jax.random.split(jax.random.fold_in(key, _NULL_STREAM), permutations)
    return jnp.max(jax.lax.map(one, keys))


@functools.partial(jax.jit, static_argnames=("config",))
def register_features(f_src: Features, f_tgt: Features, key: jax.Array,
                      config: RansacConfig = RansacConfig()) -> RegistrationResult:
    """Register two clouds from their features: nearest-descriptor matches, then RANSAC.

    Every valid source keypoint is matched to its nearest valid target descriptor; RANSAC runs
    on (source keypoint, matched target keypoint). With the test-set convention (ground truth
    maps cloud idx2 into idx1's frame) pass idx2's features as ``f_src``.

    Args:
      f_src, f_tgt: :class:`Features` of the source and target clouds (static shapes, masks).
      key: ``jax.random`` key for RANSAC.
      config: :class:`RansacConfig` (static).

    Returns:
      :class:`RegistrationResult`; ``transform`` maps source points into the target frame.
    """
    tgt_idx, _ = match_descriptors(f_src.descriptors, f_tgt.descriptors, f_tgt.mask)
    valid = jnp.asarray(f_src.mask, bool) & jnp.any(f_tgt.mask)
    res = ransac(f_src.keypoints, f_tgt.keypoints[tgt_idx], key, valid, config)
    src_idx = jnp.arange(f_src.keypoints.shape[0], dtype=jnp.int32)
    return RegistrationResult(res.transform, res.num_inliers, res.iterations, res.success,
                              jnp.sum(valid, dtype=jnp.int32), src_idx, tgt_idx)


@functools.partial(jax.jit, static_argnames=("config",))
def registration_null(f_src: Features, f_tgt: Features, result: RegistrationResult,
                      key: jax.Array, config: RansacConfig = RansacConfig()) -> jax.Array:
    """:func:`null_inliers` of the matches of :func:`register_features`'s ``result`` (the same
    valid source keypoints and their matched target keypoints; ``key``: the pair's RANSAC key).

    Returns () int32, the chance inlier count to judge ``result.num_inliers`` against."""
    valid = jnp.asarray(f_src.mask, bool) & jnp.any(f_tgt.mask)
    return null_inliers(f_src.keypoints, f_tgt.keypoints[result.tgt_idx], key, valid, config)
