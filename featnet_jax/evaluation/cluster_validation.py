"""Descriptor matching on cluster pairs: FPR at 95 % recall (paper Table 1), as an evaluator.

One route serves both the validation during training (``featnet_jax.train_loop``) and the
descriptor task of ``experiments/evaluate.py``: :class:`ClusterValidation` is built once from a
dataset's ``clusters/`` (each cluster grouped on the host by :func:`group_cluster`) and
``run(variables)`` returns its metrics, in the manner of big_vision's evaluators.

A cluster file holds the points around one keypoint, centred at it (the origin). The network
sees the ball of radius r at the origin: the first ``nsample`` points in file order, padded by
repeating the first (``grouping.ball_query`` without a key). With rotation on, the cluster is
first turned into the detector's orientation there (``R(-theta)``, paper Sec. 3.2), from the
same ``counts`` as training and inference use.
"""
from __future__ import annotations

import copy
import functools
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np

from featnet_jax.config import FeatNetConfig
from featnet_jax.errors import DatasetError
from featnet_jax.evaluation.fpr import fpr95
from featnet_jax.inference import bucket_size
from featnet_jax.model import FeatNet

#: r of the descriptor-matching protocol, metres: every method describes the cluster centre
#: with a 2 m ball (paper Table 1; REFERENCE.md "Descriptor matching").
TABLE1_RADIUS = 2.0


#: Stream of the random ball subsets (with the evaluator's seed), apart from the pair subset's.
SUBSET_STREAM = 1


def group_cluster(points: np.ndarray, radius: float, nsample: int,
                  rng: np.random.Generator | None = None) -> tuple[np.ndarray, int]:
    """The cluster at the origin of a cluster file, as the network sees it.

    Args:
      points: (N, 3) float32, metres, centred at the keypoint (the origin).
      radius: r, metres (paper: 2.0).
      nsample: points per cluster.
      rng: when given and the ball holds more than ``nsample`` points, a random subset of them
        (as the keyed ball query of training); None: the first ``nsample`` in file order (the
        ball-query semantics of ``grouping.ball_query`` without a key). Cluster files are often
        written in a spatial order (the simulator's by voxel, x first), so their first points are
        a slab of the ball, not a sample of it.

    Returns:
      ``(grouped (nsample, 3) float32 = p / r, count)``: the chosen points within r of the
      origin, padded by repeating the first, and how many distinct points that is
      (``min(in-ball, nsample)``); zeros and ``count = 0`` for an empty ball.
    """
    d2 = np.einsum("ij,ij->i", points, points)
    inside = np.flatnonzero(d2 <= radius * radius)
    if rng is not None and inside.size > nsample:
        inside = np.sort(rng.choice(inside, nsample, replace=False))
    inside = inside[:nsample]
    if inside.size == 0:
        return np.zeros((nsample, 3), np.float32), 0
    idx = np.concatenate([inside, np.full(nsample - inside.size, inside[0])])
    return (points[idx] / radius).astype(np.float32), int(inside.size)


@functools.lru_cache(maxsize=8)
def _describe_fn(config: FeatNetConfig, rotate: bool):
    """Jitted ``(variables, grouped (M, ns, 3), counts (M,) int32) -> (M, d)`` descriptors at
    the cluster centres; with ``rotate`` the clusters are first turned into the detector's
    orientation (R(-theta), as ``grouping.group_points``)."""
    model = FeatNet(config)

    def describe(variables, grouped, counts):
        learned = None
        if rotate:
            _, learned = model.apply(variables, grouped, False, method=FeatNet.detect)
        _, desc = model.apply(variables, grouped, counts, learned, False, rotate,
                              method=FeatNet.orient_and_describe)
        return desc

    return jax.jit(describe)


def _balanced_subset(labels: np.ndarray, num_pairs: int, seed: int) -> np.ndarray:
    """Sorted indices of ``num_pairs`` of the pairs, as many matching as non-matching where
    possible (a fixed random subset for ``seed``)."""
    rng = np.random.default_rng(seed)
    pos, neg = np.flatnonzero(labels == 1), np.flatnonzero(labels == 0)
    n_pos = min(len(pos), max(num_pairs // 2, num_pairs - len(neg)))
    keep = np.concatenate([rng.choice(pos, n_pos, replace=False),
                           rng.choice(neg, min(len(neg), num_pairs - n_pos), replace=False)])
    return np.sort(keep)


class ClusterValidation:
    """FPR@95 of descriptor distances on (a fixed subset of) ``clusters/`` (paper Table 1).

    The descriptor is computed at each cluster's centre (the origin) with r = ``config.radius``;
    with ``rotate`` the clusters are first rotated into the detector's orientation at the centre.
    Pairs with an empty ball on either side are left out. Batched: ``batch_size`` clusters per
    jitted call, at most ``inference.bucket_size`` of the cluster count (the last batch padded).

    Args:
      dataset: a dataset with ``cluster_pairs()`` ``[(file0, file1, label)]`` and
        ``load_cluster(file) -> (N, >=3)`` float32, metres.
      config: the model's config (``radius``, ``nsample``, ``orientation``).
      num_pairs: a balanced random subset of this many pairs (0: all).
      batch_size: clusters per jitted call.
      seed: seed of the pair subset and of each ball's random subset of nsample points.
      rotate: rotate into the detector's orientation (default ``config.use_rotation``).
      max_pairs: only the first ``max_pairs`` pairs of the file (None: all), before the subset.

    Raises:
      DatasetError: the pairs are all matching or all non-matching.
    """

    def __init__(self, dataset, config: FeatNetConfig, num_pairs: int = 0, batch_size: int = 512,
                 seed: int = 0, rotate: bool | None = None, max_pairs: int | None = None):
        pairs = dataset.cluster_pairs()
        if max_pairs is not None:
            pairs = pairs[:max_pairs]
        if num_pairs and num_pairs < len(pairs):
            keep = _balanced_subset(np.array([p[2] for p in pairs]), num_pairs, seed)
            pairs = [pairs[i] for i in keep]
        grouped, counts, labels = [], [], []
        sampler = np.random.default_rng([int(seed), SUBSET_STREAM])
        for f0, f1, label in pairs:
            g0, n0 = group_cluster(dataset.load_cluster(f0)[:, :3], config.radius, config.nsample,
                                   sampler)
            g1, n1 = group_cluster(dataset.load_cluster(f1)[:, :3], config.radius, config.nsample,
                                   sampler)
            if n0 and n1:
                grouped += [g0, g1]
                counts += [n0, n1]
                labels.append(label)
        self.labels = np.asarray(labels, dtype=bool)
        if self.labels.all() or not self.labels.any():
            raise DatasetError(f"{dataset.root}/clusters: validation needs both matching and "
                               f"non-matching pairs with points within {config.radius} m")
        self.grouped = np.stack(grouped)            # (2P, nsample, 3): pair i = rows 2i, 2i+1
        self.counts = np.asarray(counts, np.int32)  # (2P,)
        self.batch_size = min(int(batch_size), bucket_size(len(self.grouped)))
        self.config = config
        self.rotate = config.use_rotation if rotate is None else bool(rotate)

    @property
    def num_pairs(self) -> int:
        return int(self.labels.size)

    def with_rotation(self, rotate: bool) -> "ClusterValidation":
        """The same clusters evaluated with (or without) the detector's rotation (phase 1 of
        training describes unrotated clusters)."""
        other = copy.copy(self)
        other.rotate = bool(rotate)
        return other

    def descriptors(self, variables: dict[str, Any]) -> np.ndarray:
        """``(2P, d)`` float32 descriptors of all clusters (rows 2i and 2i+1 form pair i)."""
        fn = _describe_fn(self.config, self.rotate)
        variables = {"params": variables["params"], "batch_stats": variables["batch_stats"]}
        n, bs = len(self.grouped), self.batch_size
        out = []
        for i in range(0, n, bs):
            chunk, counts = self.grouped[i:i + bs], self.counts[i:i + bs]
            pad = bs - len(chunk)
            if pad:
                chunk = np.concatenate([chunk, np.zeros((pad,) + chunk.shape[1:], chunk.dtype)])
                counts = np.concatenate([counts, np.zeros(pad, counts.dtype)])
            out.append(np.asarray(fn(variables, jnp.asarray(chunk), jnp.asarray(counts)))
                       [:bs - pad])
        return np.concatenate(out)

    def distances(self, variables: dict[str, Any]) -> np.ndarray:
        """(P,) float32 Euclidean descriptor distances of the pairs."""
        f = self.descriptors(variables)
        return np.linalg.norm(f[0::2] - f[1::2], axis=1)

    def run(self, variables: dict[str, Any]) -> dict[str, float]:
        """``{"fpr95", "val_dist_match", "val_dist_nonmatch"}`` of ``variables`` (FeatNet
        ``params`` and ``batch_stats``)."""
        dist = self.distances(variables)
        return {"fpr95": fpr95(dist[self.labels], dist[~self.labels]),
                "val_dist_match": float(dist[self.labels].mean()),
                "val_dist_nonmatch": float(dist[~self.labels].mean())}
