"""Training input pipeline: triplet sampling, crop, downsampling, augmentations, batches, prefetch.

Protocol (REFERENCE.md "Training protocol", paper Sec. 4 / 5.1): each cloud of a triplet is
cropped to R = 20 m around its origin, randomly downsampled to 4,096 points (random points
duplicated when fewer), then augmented independently, in the original's order: in the second
training phase a full random rotation about z ("Rotate1D"), then jitter (sigma 0.01, clip 0.05),
a small rotation (per-axis angle sigma 0.06 rad, clip 0.18) and a shift (uniform +-0.1 m per
axis). ``PipelineConfig.augment_order="rigid_then_jitter"`` keeps this project's earlier order
(small rotation, Rotate1D, shift, then jitter; the shipped weights were trained with it).

Triplets (:meth:`OxfordDataset.sample_triplet`): as in the original, an anchor may be its own
positive (``PipelineConfig.anchor_as_positive``).

Balance (``PipelineConfig.balance``): ``"none"`` (the original) visits every anchor once an
epoch; ``"group"`` draws an epoch's anchors with replacement, each group of the dataset's
``train_groups`` (the training mixture's sensor x scene cells) equally likely and the anchors
of a group uniformly, so that a cell of 20 clouds is seen as often as one of 200.

The rigid part of the augmentation of every cloud is tracked, so that with exact poses
(``train/poses.txt``, simulator only) the batch carries ``T_pos_to_anchor``, the transform mapping
augmented positive points into the augmented anchor frame:
``T = A_anchor @ inv(P_anchor) @ P_positive @ inv(A_positive)`` (P: cloud pose in the world,
A: rigid augmentation). Without poses it is the identity and ``has_pose`` is False.

Determinism: a batch is a pure function of ``(config.seed, step)``: epoch ``e = step //
steps_per_epoch`` orders the anchors by a permutation seeded with ``(seed, e)``; each triplet's
positive, negative and augmentations come from a generator seeded with ``(seed, e, slot)``.
So ``batch_at(step)`` can be called in any order, from any thread, and a resumed run continues
exactly (``iterate(start_step=...)``).
"""
from __future__ import annotations

import collections
import concurrent.futures
import dataclasses
import time
from functools import lru_cache
from typing import Iterator

import numpy as np

from featnet_jax.datasets.base import TrainingDataset
from featnet_jax.errors import DatasetError, PointCloudError
from featnet_jax.geometry import make_transform, rotation_z

#: Orders of the augmentations (``PipelineConfig.augment_order``); the first is the default.
AUGMENT_ORDERS = ("original", "rigid_then_jitter")
#: Anchor sampling (``PipelineConfig.balance``); the first is the default.
BALANCES = ("none", "group")


@dataclasses.dataclass(frozen=True)
class PipelineConfig:
    """Settings of the training input pipeline (defaults: paper / original code).

    Attributes:
      batch_size: B, triplets per batch (paper: 6).
      num_points: N, points per cloud after random downsampling (4096).
      crop_radius: R, metres; points farther from the cloud origin are dropped (20 m).
      jitter: add clipped Gaussian noise per point (sigma ``jitter_sigma``, clip ``jitter_clip``,
        metres; 0.01 / 0.05).
      shift: translate by a uniform offset in [-shift_range, shift_range] per axis (0.1 m).
      small_rotation: rotate by per-axis angles ~ N(0, rotation_sigma) clipped to
        +-rotation_clip radians (0.06 / 0.18).
      rotate_1d: full uniform rotation about z (second phase only in the paper).
      augment_order: ``"original"`` (the original code's: Rotate1D, jitter, small rotation,
        shift) or ``"rigid_then_jitter"`` (small rotation, Rotate1D, shift, then jitter: this
        project's order before, kept to reproduce runs made with it, the shipped weights'
        among them). The two differ in the random draws and in whether the jitter is rotated.
      anchor_as_positive: the anchor itself is one of its positive candidates (the original's
        d < 5 m includes d = 0); False: only the other clouds of its positives.
      balance: ``"none"`` (each anchor once an epoch) or ``"group"`` (groups of the dataset's
        ``train_groups`` equally likely; see the module docstring).
      seed: seed of the anchor order, triplet sampling and augmentations.
      prefetch: batches computed ahead in background threads.
      num_threads: background threads.
      cache_size: clouds kept in memory after cropping (None: all; ~12 bytes per point).
    """

    batch_size: int = 6
    num_points: int = 4096
    crop_radius: float = 20.0
    jitter: bool = True
    jitter_sigma: float = 0.01
    jitter_clip: float = 0.05
    shift: bool = True
    shift_range: float = 0.1
    small_rotation: bool = True
    rotation_sigma: float = 0.06
    rotation_clip: float = 0.18
    rotate_1d: bool = False
    augment_order: str = "original"
    anchor_as_positive: bool = True
    balance: str = "none"
    seed: int = 0
    prefetch: int = 4
    num_threads: int = 2
    cache_size: int | None = None

    def __post_init__(self):
        if self.augment_order not in AUGMENT_ORDERS:
            raise DatasetError(f"augment_order {self.augment_order!r}: choose one of "
                               f"{', '.join(AUGMENT_ORDERS)}")
        if self.balance not in BALANCES:
            raise DatasetError(f"balance {self.balance!r}: choose one of {', '.join(BALANCES)}")

    def replace(self, **kwargs) -> "PipelineConfig":
        return dataclasses.replace(self, **kwargs)


# ---- the steps, each a small pure function -----------------------------------------------

def crop(points: np.ndarray, radius: float) -> np.ndarray:
    """Points ``(N, 3)`` within ``radius`` metres (3D distance) of the origin -> ``(M, 3)``."""
    return points[np.einsum("ij,ij->i", points, points) <= radius * radius]


def random_downsample(points: np.ndarray, num_points: int, rng: np.random.Generator) -> np.ndarray:
    """``(M, 3)`` -> ``(num_points, 3)``: a random subset without replacement, or, when
    ``M < num_points``, all points (shuffled) plus random duplicates."""
    m = len(points)
    if m >= num_points:
        idx = rng.choice(m, num_points, replace=False)
    else:
        idx = np.concatenate([rng.permutation(m), rng.integers(m, size=num_points - m)])
    return points[idx]


def jitter(points: np.ndarray, rng: np.random.Generator, sigma: float, clip: float) -> np.ndarray:
    """Add per-coordinate noise ``clip(N(0, sigma^2), -clip, clip)`` metres (not rigid)."""
    noise = np.clip(sigma * rng.standard_normal(points.shape), -clip, clip)
    return (points + noise).astype(points.dtype)


def random_shift(rng: np.random.Generator, shift_range: float) -> np.ndarray:
    """``(4, 4)`` translation, uniform in ``[-shift_range, shift_range]`` metres per axis."""
    return make_transform(np.eye(3), rng.uniform(-shift_range, shift_range, size=3))


def _axis_rotation(axis: int, angle: float) -> np.ndarray:
    c, s = np.cos(angle), np.sin(angle)
    i, j = [(1, 2), (2, 0), (0, 1)][axis]
    R = np.eye(3)
    R[i, i], R[i, j], R[j, i], R[j, j] = c, -s, s, c
    return R


def random_small_rotation(rng: np.random.Generator, sigma: float, clip: float) -> np.ndarray:
    """``(4, 4)`` rotation ``Rz @ Ry @ Rx``, each angle ``clip(N(0, sigma^2), -clip, clip)`` rad."""
    ax, ay, az = np.clip(sigma * rng.standard_normal(3), -clip, clip)
    R = _axis_rotation(2, az) @ _axis_rotation(1, ay) @ _axis_rotation(0, ax)
    return make_transform(R, np.zeros(3))


def random_rotate_1d(rng: np.random.Generator) -> np.ndarray:
    """``(4, 4)`` rotation about z by a uniform angle in [0, 2 pi) ("Rotate1D")."""
    return make_transform(rotation_z(rng.uniform(0.0, 2.0 * np.pi)), np.zeros(3))


def augment(points: np.ndarray, rng: np.random.Generator,
            config: PipelineConfig) -> tuple[np.ndarray, np.ndarray]:
    """Augment one cloud ``(N, 3)`` float32 -> ``(points', A (4, 4) float64)``.

    Each step only when enabled in ``config``; ``A`` is the rigid part (it maps the input
    points onto ``points'`` up to the jitter), in the order ``config.augment_order`` says:

    * ``"original"``: Rotate1D ``Z``, jitter ``n``, small rotation ``S``, shift ``t``:
      ``points' = t(S(Z points + n))``, ``A = t S Z`` (the jitter is rotated by ``S``);
    * ``"rigid_then_jitter"``: small rotation, Rotate1D, shift, then jitter:
      ``points' = A(points) + n``, ``A = t Z S``.
    """
    if config.augment_order == "original":
        return _augment_original(points, rng, config)
    A = np.eye(4)
    if config.small_rotation:
        A = random_small_rotation(rng, config.rotation_sigma, config.rotation_clip) @ A
    if config.rotate_1d:
        A = random_rotate_1d(rng) @ A
    if config.shift:
        A = random_shift(rng, config.shift_range) @ A
    out = (points @ A[:3, :3].T + A[:3, 3]).astype(np.float32)
    if config.jitter:
        out = jitter(out, rng, config.jitter_sigma, config.jitter_clip)
    return out, A


def _augment_original(points: np.ndarray, rng: np.random.Generator,
                      config: PipelineConfig) -> tuple[np.ndarray, np.ndarray]:
    """:func:`augment` in the original's order (Rotate1D, jitter, small rotation, shift)."""
    Z = random_rotate_1d(rng) if config.rotate_1d else np.eye(4)
    out = points.astype(np.float64) @ Z[:3, :3].T
    if config.jitter:
        out = jitter(out, rng, config.jitter_sigma, config.jitter_clip)
    B = np.eye(4)                      # the rigid steps after the jitter
    if config.small_rotation:
        B = random_small_rotation(rng, config.rotation_sigma, config.rotation_clip) @ B
    if config.shift:
        B = random_shift(rng, config.shift_range) @ B
    out = (out @ B[:3, :3].T + B[:3, 3]).astype(np.float32)
    return out, B @ Z


def relative_transform(P_anchor: np.ndarray, P_positive: np.ndarray, A_anchor: np.ndarray,
                       A_positive: np.ndarray) -> np.ndarray:
    """``A_anchor @ inv(P_anchor) @ P_positive @ inv(A_positive)`` (4, 4): augmented positive
    points -> augmented anchor frame. P: cloud frame -> world; A: rigid augmentation."""
    return A_anchor @ np.linalg.solve(P_anchor, P_positive) @ np.linalg.inv(A_positive)


# ---- the pipeline ------------------------------------------------------------------------

def group_weights(dataset: TrainingDataset, anchors: np.ndarray) -> np.ndarray:
    """Sampling probabilities of ``anchors`` ``(A,)`` that make each group of
    ``dataset.train_groups`` equally likely and its anchors uniform: ``(A,)`` float64, sum 1.

    Raises:
      DatasetError: the dataset has no groups (``train/groups.txt``), naming its root.
    """
    groups = getattr(dataset, "train_groups", None)
    if groups is None:
        raise DatasetError(f"{dataset.root}: balance='group' needs train/groups.txt (a label a "
                           "cloud; experiments.make_mixture writes it); use balance='none'")
    labels = np.asarray(groups)[anchors]
    _, inverse, counts = np.unique(labels, return_inverse=True, return_counts=True)
    w = 1.0 / (counts[inverse] * len(counts))
    return w / w.sum()


class TripletPipeline:
    """Batches of B triplets from a :class:`~featnet_jax.datasets.base.TrainingDataset`.

    Each batch is a dict of NumPy arrays (docs/ARCHITECTURE.md "Training batch"):
    ``anchor``, ``positive``, ``negative`` ``(B, N, 3)`` float32; ``T_pos_to_anchor``
    ``(B, 4, 4)`` float32; ``has_pose`` ``(B,)`` bool.

    An epoch is a permutation of the valid anchors (>= 1 positive and >= 1 negative), cut into
    ``steps_per_epoch = len(anchors) // B`` batches (the remainder is dropped).
    """

    def __init__(self, dataset: TrainingDataset, config: PipelineConfig = PipelineConfig()):
        self.dataset = dataset
        self.config = config
        self.anchors = np.asarray(dataset.valid_anchors(), dtype=np.int64)
        if len(self.anchors) < config.batch_size:
            raise DatasetError(
                f"{dataset.root}: only {len(self.anchors)} training clouds have both a positive "
                f"and a negative; a batch needs {config.batch_size}")
        self.steps_per_epoch = len(self.anchors) // config.batch_size
        self.anchor_weights = (None if config.balance == "none"
                               else group_weights(dataset, self.anchors))
        poses = dataset.train_poses
        self.poses = None if poses is None else np.asarray(poses, dtype=np.float64)
        self._cloud = lru_cache(maxsize=config.cache_size)(self._load_cropped)
        self.wait_time = 0.0  # seconds iterate() spent blocked on data (consumer side)

    @property
    def has_poses(self) -> bool:
        return self.poses is not None

    def _load_cropped(self, index: int) -> np.ndarray:
        xyz = np.ascontiguousarray(self.dataset.load_train_cloud(index)[:, :3], dtype=np.float32)
        out = crop(xyz, self.config.crop_radius)
        if len(out) == 0:
            raise PointCloudError(
                f"{self.dataset.train_path(index)}: no points within the crop radius "
                f"{self.config.crop_radius} m of the cloud origin ({len(xyz)} points in the file)")
        return out

    def epoch_anchors(self, epoch: int) -> np.ndarray:
        """Anchors of ``epoch``: ``(A,)`` int64 seeded by (seed, epoch): a permutation, or with
        ``balance="group"`` a draw with replacement by :func:`group_weights`."""
        rng = np.random.default_rng([self.config.seed, epoch, 0x5EED])
        if self.anchor_weights is None:
            return rng.permutation(self.anchors)
        return rng.choice(self.anchors, size=len(self.anchors), p=self.anchor_weights)

    def _item_rng(self, epoch: int, slot: int) -> np.random.Generator:
        return np.random.default_rng([self.config.seed, epoch, slot])

    def triplets_at(self, step: int) -> np.ndarray:
        """``(B, 3)`` int64 ``(anchor, positive, negative)`` line indices of batch ``step``."""
        return np.array([t for t, _ in self._items(step)], dtype=np.int64)

    def _items(self, step: int):
        if step < 0:
            raise ValueError(f"step must be >= 0, got {step}")
        B = self.config.batch_size
        epoch, index = divmod(step, self.steps_per_epoch)
        order = self.epoch_anchors(epoch)
        for b in range(B):
            slot = index * B + b
            rng = self._item_rng(epoch, slot)
            yield self.dataset.sample_triplet(
                int(order[slot]), rng, anchor_as_positive=self.config.anchor_as_positive), rng

    def batch_at(self, step: int) -> dict[str, np.ndarray]:
        """Batch number ``step`` (0-based, over epochs): a pure function of (seed, step)."""
        cfg = self.config
        B, N = cfg.batch_size, cfg.num_points
        out = {k: np.empty((B, N, 3), np.float32) for k in ("anchor", "positive", "negative")}
        T = np.tile(np.eye(4, dtype=np.float32), (B, 1, 1))
        for b, ((a, p, n), rng) in enumerate(self._items(step)):
            A = {}
            for key, idx in (("anchor", a), ("positive", p), ("negative", n)):
                pts = random_downsample(self._cloud(idx), N, rng)
                out[key][b], A[key] = augment(pts, rng, cfg)
            if self.poses is not None:
                T[b] = relative_transform(self.poses[a], self.poses[p], A["anchor"], A["positive"])
        out["T_pos_to_anchor"] = T
        out["has_pose"] = np.full((B,), self.poses is not None)
        return out

    def iterate(self, start_step: int = 0, num_steps: int | None = None
                ) -> Iterator[dict[str, np.ndarray]]:
        """Batches ``start_step, start_step + 1, ...`` (``num_steps`` of them, or forever),
        computed ``config.prefetch`` ahead by ``config.num_threads`` background threads.

        The time spent waiting for a batch accumulates in ``self.wait_time`` (seconds).
        """
        cfg = self.config
        end = None if num_steps is None else start_step + num_steps
        pool = concurrent.futures.ThreadPoolExecutor(
            max_workers=max(1, cfg.num_threads), thread_name_prefix="featnet-data")
        queue: collections.deque = collections.deque()
        next_step = start_step
        try:
            while True:
                while len(queue) < max(1, cfg.prefetch) and (end is None or next_step < end):
                    queue.append(pool.submit(self.batch_at, next_step))
                    next_step += 1
                if not queue:
                    return
                t0 = time.perf_counter()
                batch = queue.popleft().result()
                self.wait_time += time.perf_counter() - t0
                yield batch
        finally:
            for f in queue:
                f.cancel()
            pool.shutdown(wait=True, cancel_futures=True)

    def __iter__(self) -> Iterator[dict[str, np.ndarray]]:
        return self.iterate()


def make_pipeline(dataset: TrainingDataset, **overrides) -> TripletPipeline:
    """``TripletPipeline(dataset, PipelineConfig(**overrides))``."""
    return TripletPipeline(dataset, PipelineConfig(**overrides))
