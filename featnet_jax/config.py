"""Hyper-parameters of 3DFeat-Net, with the paper's / original code's defaults.

Every field is documented with its source (Yew & Lee, ECCV 2018, and the facts of the original
implementation listed in REFERENCE.md). Configs are frozen dataclasses so that they can be passed
as static arguments to ``jax.jit``.
"""
from __future__ import annotations

import dataclasses
import json
import math
from typing import Any

from featnet_jax.errors import UserError


DETECTOR_LOSSES = ("weak", "match")
POSE_WEIGHTINGS = ("uniform", "attention")
TRAINABLE = ("all", "detector", "descriptor")   # optimizer.trainable: what a run updates
MATMUL_DTYPES = ("float32", "bfloat16")
#: training phases, in order (paper Sec. 4): ``pretrain`` (no detector, unrotated clusters),
#: then ``full``; also the modes of the train step
PHASES = ("pretrain", "full")
#: descriptor losses of a training run: the weak triplet loss (paper Eq. 4), the pose-supervised
#: triplet loss, or both
LOSSES = ("weak", "pose", "weak+pose")


@dataclasses.dataclass(frozen=True)
class FeatNetConfig:
    """Model, clustering and inference settings.

    Attributes:
      radius: ball-query radius r of a cluster, metres (paper: 2.0).
      nsample: points per cluster (original: 64).
      num_clusters: K, FPS cluster centres per cloud during training (paper: 512).
      descriptor_dim: d, descriptor length (paper: 32).
      detector_mlp: per-point MLP widths of the detector (64-128-256).
      detector_head: MLP after max-pooling in the detector (128-64).
      descriptor_mlp: first per-point MLP of the descriptor (32-64).
      descriptor_mid: width of the Dense+BN (no ReLU) after concatenation (128; 256 when d > 64).
      bn_decay: BatchNorm running-average momentum (TF default 0.9).
      bn_epsilon: BatchNorm epsilon (1e-3).
      margin: triplet-loss margin gamma (0.2).
      use_attention: weight the alignment loss by detector attention (False in pretraining).
      use_rotation: rotate clusters into a canonical yaw before the descriptor (False in
        pretraining).
      orientation: where that yaw comes from: "learned" (the paper: the detector's orientation
        head) or "pca" (principal axis of the cluster's x-y spread; featnet_jax/orientation.py).
      nms_radius: r_nms, metres (Oxford/KITTI 0.5; ETH 0.3).
      nms_neighbors: neighbours looked at by NMS (original: 50 nearest within r_nms).
      beta: drop keypoints whose attention < beta * max attention (0.01).
      max_keypoints: M, strongest keypoints kept (1024).
      chunk_size: centres processed per chunk at inference (memory bound, no effect on results).
      min_points: fewest valid points a cloud must have to be processed.
      pool_chunk_rows: rows per step of the chunked widest layers in training
        (``layers.pooled_dense``; speed and memory only, no effect on results).
      pose_weight: weight of the pose-supervised contrastive term (loss "weak+pose"; not in the
        paper: synthetic data only).
      pose_pos_margin, pose_neg_margin: its margins in descriptor distance (FCGF's 0.1 / 1.4).
      pose_neg_radius: clusters whose centres are farther apart than this (metres) are negatives
        (2 r: their balls do not overlap).
      pose_min_points: a corresponding cluster of the positive with fewer points is not used.
      detector_loss: what trains the detector's attention in phase 2: "weak" (the paper: only
        through the attention weights of the alignment loss) or "match" (pose supervision,
        synthetic data only: ``loss.matchability_loss``, attention read as the probability that
        the cluster's nearest descriptor is correct; the alignment loss then weights by the
        attention without training it).
      match_radius: metres within which a nearest descriptor counts as correct for "match" (the
        paper's precision criterion, 1 m).
      match_weight: weight of the matchability term.
      pose_weighting: per-cluster weights of the pose term in phase 2: "uniform" (plain mean) or
        "attention" (weighted by the detector's ``1 - exp(-attention)``, stop-gradient: with
        ``detector_loss="match"`` the probability that the cluster matches, so the descriptor
        is trained most where keypoints are detected, as the paper's attention-weighted loss).
      detector_nsample: points per ball the detector sees at inference (0: ``nsample``); fewer
        is proportionally less work, an even spread over the ball's ``nsample`` samples
        (``inference.detector_samples``). Inference only (issue 20's speed trade-off).
      detector_stride: every ``detector_stride``-th point of the cloud is a detector centre (and
        a keypoint candidate) at inference (1: every point); keypoints then come from that
        subset. Inference only.
      matmul_dtype: operand type of the per-point layers' matrix products: "float32" or
        "bfloat16" (mixed precision: operands rounded to bfloat16, products accumulated in
        float32, in the forward and the backward pass; parameters, BatchNorm and everything else
        stay float32). Speed only, at bfloat16 rounding (~0.4 % relative per operand): about 2x
        faster products on CPUs with AVX512-BF16/AMX and on GPUs, slower on CPUs without them.
    """

    radius: float = 2.0
    nsample: int = 64
    num_clusters: int = 512
    descriptor_dim: int = 32
    detector_mlp: tuple[int, ...] = (64, 128, 256)
    detector_head: tuple[int, ...] = (128, 64)
    descriptor_mlp: tuple[int, ...] = (32, 64)
    descriptor_mid: int = 128
    bn_decay: float = 0.9
    bn_epsilon: float = 1e-3
    margin: float = 0.2
    use_attention: bool = True
    use_rotation: bool = True
    orientation: str = "learned"
    nms_radius: float = 0.5
    nms_neighbors: int = 50
    beta: float = 0.01
    max_keypoints: int = 1024
    chunk_size: int = 2048
    min_points: int = 64
    pool_chunk_rows: int = 4096
    pose_weight: float = 1.0
    pose_pos_margin: float = 0.1
    pose_neg_margin: float = 1.4
    pose_neg_radius: float = 4.0
    pose_min_points: int = 8
    detector_loss: str = "weak"
    match_radius: float = 1.0
    match_weight: float = 1.0
    pose_weighting: str = "uniform"
    detector_nsample: int = 0
    detector_stride: int = 1
    matmul_dtype: str = "float32"

    def __post_init__(self):
        if not 0 <= self.detector_nsample <= self.nsample or self.detector_stride < 1:
            raise ValueError(f"need 0 <= detector_nsample <= nsample ({self.nsample}) and "
                             f"detector_stride >= 1, got {self.detector_nsample}, "
                             f"{self.detector_stride}")
        if self.detector_loss not in DETECTOR_LOSSES:
            raise ValueError(f"detector_loss must be one of {DETECTOR_LOSSES}, "
                             f"got {self.detector_loss!r}")
        if self.pose_weighting not in POSE_WEIGHTINGS:
            raise ValueError(f"pose_weighting must be one of {POSE_WEIGHTINGS}, "
                             f"got {self.pose_weighting!r}")
        if self.matmul_dtype not in MATMUL_DTYPES:
            raise ValueError(f"matmul_dtype must be one of {MATMUL_DTYPES}, "
                             f"got {self.matmul_dtype!r}")

    def replace(self, **kwargs: Any) -> "FeatNetConfig":
        return dataclasses.replace(self, **kwargs)

    def to_dict(self) -> dict[str, Any]:
        return dataclasses.asdict(self)

    def to_json(self) -> str:
        return json.dumps(self.to_dict(), indent=2, sort_keys=True)

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> "FeatNetConfig":
        names = {f.name for f in dataclasses.fields(cls)}
        unknown = set(d) - names
        if unknown:
            raise ValueError(f"unknown FeatNetConfig fields: {sorted(unknown)}")
        kw = {k: tuple(v) if isinstance(v, list) else v for k, v in d.items()}
        return cls(**kw)


@dataclasses.dataclass(frozen=True)
class RansacConfig:
    """RANSAC settings of the paper's registration protocol.

    Attributes:
      threshold: inlier distance, metres (1.0).
      confidence: adaptive stopping confidence (0.99): N = log(1-p) / log(1-w^3).
      max_iterations: iteration cap (10,000).
      min_iterations: fewest iterations (10).
      batch_size: hypotheses evaluated per vectorised batch (no effect on the adaptive count).
    """

    threshold: float = 1.0
    confidence: float = 0.99
    max_iterations: int = 10_000
    min_iterations: int = 10
    batch_size: int = 500

    def replace(self, **kwargs: Any) -> "RansacConfig":
        return dataclasses.replace(self, **kwargs)


#: Fewest keypoints per cloud registration can use (and a user may ask for): RANSAC's minimal
#: sample of 3 correspondences.
MIN_KEYPOINTS = 3


def inference_config(config: FeatNetConfig, nms_radius: float | None = None,
                     beta: float | None = None, max_keypoints: int | None = None,
                     matmul_dtype: str | None = None, detector_nsample: int | None = None,
                     detector_stride: int | None = None, radius: float | None = None
                     ) -> FeatNetConfig:
    """``config`` with the given inference settings replaced (None keeps the config's value).

    Args:
      nms_radius: r_nms, metres (> 0). beta: attention threshold factor (>= 0).
      max_keypoints: M (>= :data:`MIN_KEYPOINTS`). matmul_dtype: one of ``MATMUL_DTYPES``.
      detector_nsample, detector_stride: the detector's work (FeatNetConfig fields).
      radius: the cluster ball of the detector and the descriptor, metres (> 0; the paper's
        2 m, the shipped default's 4 m). Cluster coordinates are divided by it, so weights
        apply at any radius, seeing a wider or narrower neighbourhood at the same samples.
    Raises:
      UserError: a setting out of range, naming it.
    """
    kw = {k: v for k, v in dict(nms_radius=nms_radius, beta=beta, max_keypoints=max_keypoints,
                                 matmul_dtype=matmul_dtype, detector_nsample=detector_nsample,
                                 detector_stride=detector_stride, radius=radius).items()
          if v is not None}
    if (not kw.get("nms_radius", 1.0) > 0 or not kw.get("beta", 0.0) >= 0   # NaN fails too
            or not kw.get("radius", 1.0) > 0
            or not all(math.isfinite(kw.get(k, 1.0)) for k in ("nms_radius", "beta", "radius"))
            or kw.get("max_keypoints", MIN_KEYPOINTS) < MIN_KEYPOINTS):
        raise UserError(f"invalid inference settings {kw}: need finite nms_radius > 0, finite "
                        f"beta >= 0, finite radius > 0, max_keypoints >= {MIN_KEYPOINTS}")
    try:
        return config.replace(**kw)
    except ValueError as e:   # FeatNetConfig's own checks (e.g. an unknown matmul_dtype)
        raise UserError(f"invalid inference settings: {e}") from None


def ransac_config(threshold: float = RansacConfig.threshold,
                  max_iterations: int = RansacConfig.max_iterations) -> RansacConfig:
    """:class:`RansacConfig` with the inlier ``threshold`` (metres, > 0) and the iteration cap
    ``max_iterations`` (>= 1; ``min_iterations`` is lowered to it when above). Raises
    :class:`UserError` for values out of range."""
    if threshold <= 0 or max_iterations < 1:
        raise UserError(f"invalid RANSAC settings: threshold {threshold} m (> 0 needed), "
                        f"max_iterations {max_iterations} (>= 1 needed)")
    base = RansacConfig()
    return base.replace(threshold=float(threshold), max_iterations=int(max_iterations),
                        min_iterations=min(base.min_iterations, int(max_iterations)))
