"""Keypoint detection and description of a whole point cloud (REFERENCE.md "Inference protocol").

:func:`detect_and_describe` runs the detector with every point (or every
``config.detector_stride``-th) as a cluster centre, keeps the
local maxima of the attention (:func:`~featnet_jax.suppression.nms`), drops weak ones (``attention < beta * max``), keeps
the ``M`` strongest and describes only those, each cluster rotated into the canonical frame given
by the detector's orientation at the keypoint (Yew & Lee, ECCV 2018, Sec. 3.3 and 4).

Everything below the thin :func:`detect_and_describe` wrapper is one pure jitted function with
static output shapes, so it can be called from other JAX code and under ``jax.vmap``. The steps
live in their own modules: the pruned ball query in :mod:`featnet_jax.grouping`, the detector on
every point (BatchNorm folded) and the orient-and-describe step in :mod:`featnet_jax.model`, NMS
in :mod:`featnet_jax.suppression`; this module composes them and owns the padding rule
(:func:`bucket_size`; :func:`cloud_bucket_size` for clouds) and the keypoint selection.
"""
from __future__ import annotations

import functools
from typing import NamedTuple

import jax
import jax.numpy as jnp
from jax.typing import ArrayLike

from featnet_jax.config import FeatNetConfig
from featnet_jax.errors import PointCloudError
from featnet_jax.features import Features
from featnet_jax.grouping import ball_query, group_points
from featnet_jax.model import FeatNet, detect_all_points
from featnet_jax.suppression import nms

__all__ = ["detect_and_describe", "detect", "bucket_size", "cloud_bucket_size",
           "CLOUD_STEPS_PER_OCTAVE", "detector_samples", "Candidates", "keypoint_candidates",
           "describe_candidates"]


def select_keypoints(scores, keep, beta, m):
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
    """The padded size of ``n`` rows (points of a cloud, clusters of a batch): the project's one
    padding rule for compiled shapes.

    ``n`` rounded up to a multiple of ``2**(floor(log2 n) - log2 steps_per_octave)``, so that
    inputs of any size share a few compiled shapes (``steps_per_octave``, a power of two, per
    doubling) at the cost of at most ``1 / steps_per_octave`` extra rows (12.5 % for 8); powers
    of two (e.g. 16,384 points) are kept.

    Args:
      n: rows, >= 1.
      steps_per_octave: compiled shapes per doubling of ``n`` (a power of two).

    Returns:
      the padded row count, >= n.
    """
    n = int(n)
    step = 1 << max(0, n.bit_length() - 1 - (steps_per_octave.bit_length() - 1))
    return -(-n // step) * step


#: compiled cloud sizes per doubling of the point count (:func:`cloud_bucket_size`). Prepared
#: raw scans (VoxelGrid 0.2 m, at most 16,384 points) of the simulator's 8 sensors in 6 scenes,
#: 352 clouds, 155 of them below the cap: 21 shapes at 8 steps (mean padding 4.3 % below the
#: cap), 13 at 4 (8.8 %, at most 25 %), 9 at 2 (16.8 %). A shape costs ~9 s of compiling once
#: (then the persistent cache, featnet_jax.compilation_cache); padding costs on every call, less
#: than in proportion (9,000 points padded by 14 % ran 4 % longer, by 37 % 25 % longer, by 82 %
#: 59 % longer: medians of 8 alternating calls, 2-core AMD EPYC under load, 2026-12-18, f8aaae0)
CLOUD_STEPS_PER_OCTAVE = 4


def cloud_bucket_size(n: int) -> int:
    """The point count a concrete cloud of ``n`` points is padded to by
    :func:`detect_and_describe` and :func:`keypoint_candidates`: :func:`bucket_size` with
    :data:`CLOUD_STEPS_PER_OCTAVE` steps per doubling (at most 25 % padding rows; powers of two,
    e.g. the 16,384 points of a prepared cloud, kept)."""
    return bucket_size(n, CLOUD_STEPS_PER_OCTAVE)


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


#: centres per block of the pruned ball query with every point a centre (grouping.ball_query's
#: default), and the smallest block used when only every detector_stride-th point is one
_BALL_BLOCK, _MIN_BLOCK = 64, 8


def detector_samples(indices: jax.Array, counts: jax.Array, num: int) -> jax.Array:
    """The ``num`` of each ball's samples the detector sees (``config.detector_nsample``).

    Args:
      indices: (C, ns) int32, balls from :func:`~featnet_jax.grouping.ball_query` (the first
        ``counts`` entries distinct, then padding).
      counts: (C,) int32 distinct samples per ball.
      num: samples to keep (static); 0 or ``>= ns`` keeps ``indices`` as they are.

    Returns:
      (C, num) int32: a ball with more than ``num`` samples gives ``num`` spread evenly over
      its samples (positions ``floor(j * count / num)``, not only the first ones, which lie
      together in scan order); a smaller ball keeps all of its samples and its padding.
    """
    ns = indices.shape[1]
    if num <= 0 or num >= ns:
        return indices
    j = jnp.arange(num, dtype=jnp.int32)[None, :]
    c = counts[:, None]
    pos = jnp.where(c > num, (j * c) // num, j)
    return jnp.take_along_axis(indices, pos, axis=1)


class Candidates(NamedTuple):
    """Every keypoint candidate of one cloud with its detector outputs and its ball (a pytree):
    what :func:`detect_and_describe` computes before it selects keypoints (NMS, ``beta``, top M).

    Attributes:
      points: (C, 3) float32 candidate points, metres, in the input frame (every point, or every
        ``config.detector_stride``-th; padded clouds: padding rows included).
      centres: (C, 3) float32 the same points in the centred frame of ``cloud``.
      attention: (C,) float32 detector attention (``-inf`` for padding rows).
      orientation: (C,) float32 radians, the detector's orientation.
      indices: (C, nsample) int32 ball of each candidate, rows into ``cloud``.
      counts: (C,) int32 distinct points per ball.
      cloud: (N, 3) float32 the (padded) cloud, centred.
    """

    points: jax.Array
    centres: jax.Array
    attention: jax.Array
    orientation: jax.Array
    indices: jax.Array
    counts: jax.Array
    cloud: jax.Array


def _candidates(variables, points, key, config: FeatNetConfig, num_valid=None) -> Candidates:
    """Traced body of :func:`keypoint_candidates` (rows from ``num_valid`` on are padding)."""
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
    # detector centres = keypoint candidates: every point, or every detector_stride-th
    cand = jnp.arange(0, pc.shape[0], config.detector_stride, dtype=jnp.int32)
    centres = pc[cand] if config.detector_stride > 1 else pc
    # a block of every k-th point spans k times the x-range of one of every point and
    # overflowed the candidate capacity on the real Oxford clouds at 64 // k (32 for k = 2: the
    # slow dense fallback); 64 // (2k) did not
    block = (_BALL_BLOCK if config.detector_stride == 1
             else max(_MIN_BLOCK, _BALL_BLOCK // (2 * config.detector_stride)))
    idx, counts = ball_query(pc, centres, config.radius, config.nsample, key,
                             chunk_size=config.chunk_size, prune=True, block_size=block)
    attention, orientation = detect_all_points(
        variables, pc, detector_samples(idx, counts, config.detector_nsample), config,
        cand if config.detector_stride > 1 else None)
    if valid is not None:
        attention = jnp.where(valid[cand], attention, -jnp.inf)
    return Candidates(points[cand], centres, attention, orientation, idx, counts, pc)


def _describe_rows(variables, c: Candidates, rows, config: FeatNetConfig):
    """Traced body of :func:`describe_candidates`."""
    local = group_points(c.cloud, c.centres[rows], c.indices[rows], config.radius)
    return FeatNet(config).apply(variables, local, c.counts[rows], c.orientation[rows], False,
                                 config.use_rotation, method=FeatNet.orient_and_describe)


@functools.partial(jax.jit, static_argnames=("config",))
def _detect_and_describe(variables, points, key, config: FeatNetConfig,
                         num_valid=None) -> Features:
    c = _candidates(variables, points, key, config, num_valid)
    keep = nms(c.centres, c.attention, config.nms_radius, config.nms_neighbors)
    kp, scores, mask = select_keypoints(c.attention, keep, config.beta, config.max_keypoints)
    angles, desc = _describe_rows(variables, c, kp, config)
    m = mask[:, None]
    return Features(keypoints=jnp.where(m, c.points[kp], 0.0),
                    descriptors=jnp.where(m, desc, 0.0),
                    scores=jnp.where(mask, scores, 0.0),
                    orientations=jnp.where(mask, angles, 0.0),
                    mask=mask,
                    num_valid=jnp.sum(mask, dtype=jnp.int32))


_candidates_jit = jax.jit(_candidates, static_argnames=("config",))
_describe_rows_jit = jax.jit(_describe_rows, static_argnames=("config",))


def keypoint_candidates(variables: dict, points: ArrayLike, key: jax.Array | None = None,
                        config: FeatNetConfig = FeatNetConfig(), pad: bool = True
                        ) -> Candidates:
    """The first half of :func:`detect_and_describe`: every candidate's attention, orientation
    and ball, before NMS, ``beta`` and the top M (so that several keypoint budgets can be
    selected from one detector pass; ``benchmarks/keypoint_budget.py``).

    Args/raises as :func:`detect_and_describe` (a concrete cloud is padded to
    :func:`cloud_bucket_size` points; padding candidates have ``attention == -inf``).

    Returns:
      :class:`Candidates`. ``nms(c.centres, c.attention, r)``, the ``beta`` threshold and the
      strongest M, then :func:`describe_candidates` on those rows, give
      :func:`detect_and_describe`'s keypoints (``c.points[rows]``) and descriptors.
    """
    points = _check_points(points, config)
    return _padded_call(_candidates_jit, variables, points, key, config, pad)


def describe_candidates(variables: dict, candidates: Candidates, rows: ArrayLike,
                        config: FeatNetConfig = FeatNetConfig()) -> tuple[jax.Array, jax.Array]:
    """The descriptors of the candidates ``rows (K,) int32`` (rows of ``candidates``), each
    cluster rotated into the detector's orientation, as :func:`detect_and_describe` describes
    its keypoints. Returns ``(angles (K,) radians, descriptors (K, d) unit)``."""
    return _describe_rows_jit(variables, candidates, jnp.asarray(rows, jnp.int32), config)


def _padded_call(fn, variables: dict, points, key, config: FeatNetConfig, pad: bool):
    """``fn(variables, points, key, config[, n])``: a concrete cloud of ``n`` points padded to
    :func:`cloud_bucket_size` rows first when ``pad`` (``fn`` masks the rows from ``n`` on)."""
    n = points.shape[0]
    size = cloud_bucket_size(n)
    if pad and not isinstance(points, jax.core.Tracer) and size != n:
        padded = jnp.pad(jnp.asarray(points, jnp.float32), ((0, size - n), (0, 0)))
        return fn(variables, padded, key, config, jnp.int32(n))
    return fn(variables, points, key, config)


def _check_points(points, config: FeatNetConfig):
    """``points`` (its x y z columns) when the network can take them, else a
    :class:`PointCloudError` (its message names no function: entry points print it as is)."""
    shape = jnp.shape(points)
    if len(shape) != 2 or shape[1] < 3:
        raise PointCloudError(f"the points given to the network must be an (N, 3) array of "
                              f"x y z coordinates (extra columns are ignored), got shape "
                              f"{tuple(shape)}")
    if shape[0] < config.min_points:
        raise PointCloudError(
            f"the point cloud given to the network has {shape[0]} points, fewer than the "
            f"{config.min_points} it needs (FeatNetConfig.min_points)")
    if not isinstance(points, jax.core.Tracer):
        finite = jnp.isfinite(jnp.asarray(points)[:, :3]).all(axis=1)
        bad = int(shape[0] - jnp.sum(finite))
        if bad:
            raise PointCloudError(
                f"the point cloud given to the network: {bad} of {shape[0]} points are NaN "
                f"or Inf; remove them first "
                f"(featnet_jax.io.clean_points)")
    return points[:, :3] if shape[1] > 3 else points


def detect_and_describe(variables: dict, points: ArrayLike, key: jax.Array | None = None,
                        config: FeatNetConfig = FeatNetConfig(), pad: bool = True) -> Features:
    """3DFeat-Net keypoints and descriptors of one point cloud (REFERENCE.md "Inference").

    Every point (the paper's protocol; every ``config.detector_stride``-th point when that is
    > 1: a faster option, README "Speed", BUILD_NOTES section 1.3) is a cluster
    centre for the detector (ball query of ``config.nsample`` points within ``config.radius``; a
    keyed uniformly random subset of the in-radius points when ``key`` is given, else the first
    ``nsample`` in index order; the detector sees ``config.detector_nsample`` of them spread over
    the ball when that is > 0, :func:`detector_samples`), which gives attention and orientation
    for every centre, computed in chunks of ``config.chunk_size`` centres (memory bound). Then
    :func:`nms` with ``config.nms_radius`` / ``config.nms_neighbors``, the threshold
    ``attention >= config.beta * max attention``, and the ``M = config.max_keypoints`` strongest
    points; only those are described, each cluster rotated by ``R(-orientation)`` about z.
    BatchNorm uses its running statistics (inference mode).

    The work is one jitted pure function (``config`` static); this wrapper only checks the input
    shape (and, for concrete arrays, finiteness), so it can be called inside ``jax.jit`` and
    under ``jax.vmap`` for a batch of equal-size clouds. A concrete cloud is padded to
    :func:`cloud_bucket_size` points first (``pad``), so that clouds of different sizes reuse a
    few compiled programs (4 a doubling) instead of compiling one each: the padding rows are
    translated copies of real points far outside the cloud, excluded from every ball, NMS
    neighbourhood and keypoint, so the result is the unpadded one (tested; with a ``key`` the
    random ball subsets are drawn over the padded cloud). Traced inputs (under ``jit``/``vmap``) are not padded.

    Args:
      variables: ``{'params', 'batch_stats'}`` of :class:`featnet_jax.model.FeatNet`.
      points: (N, 3) float32, metres (extra columns, e.g. normals, are ignored), N >=
        ``config.min_points``.
      key: optional PRNG key for the random ball subsets; results are deterministic for a key.
      config: :class:`FeatNetConfig` (hashable; a static argument).
      pad: pad concrete clouds to :func:`cloud_bucket_size` points (no effect on the result).

    Returns:
      :class:`Features` with ``M = config.max_keypoints`` rows: keypoints (M, 3) (input points),
      descriptors (M, d) (unit norm; zeros for invalid rows), scores (M,) attention, descending
      (0 for invalid rows), orientations (M,) radians, mask (M,) bool (the first ``num_valid``
      rows), num_valid () int32 (fewer than M when NMS and the threshold leave fewer points).

    Raises:
      PointCloudError: wrong shape, too few points, or non-finite coordinates.
    """
    points = _check_points(points, config)
    return _padded_call(_detect_and_describe, variables, points, key, config, pad)


def detect(variables: dict, points: ArrayLike, key: jax.Array | None = None,
           config: FeatNetConfig = FeatNetConfig()) -> tuple[jax.Array, jax.Array]:
    """Detector attention and orientation with every point as a centre (no NMS;
    ``config.detector_nsample`` applies, ``detector_stride`` does not).

    Args/raises as :func:`detect_and_describe`. Returns attention (N,) >= 0 and orientation
    (N,) radians.
    """
    points = _check_points(points, config)
    return _detect_jit(variables, points, key, config)


@functools.partial(jax.jit, static_argnames=("config",))
def _detect_jit(variables, points, key, config: FeatNetConfig):
    pc = points.astype(jnp.float32) - jnp.mean(points.astype(jnp.float32), axis=0)
    idx, counts = ball_query(pc, pc, config.radius, config.nsample, key,
                             chunk_size=config.chunk_size, prune=True)
    return detect_all_points(variables, pc, detector_samples(idx, counts,
                                                             config.detector_nsample), config)
