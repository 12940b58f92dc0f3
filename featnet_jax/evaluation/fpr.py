"""False-positive rate at 95 % recall (paper Table 1, descriptor matching).

A pair of clusters is declared a match when the distance between their descriptors is at most a
threshold. The threshold is the smallest one that recalls ``recall`` (95 %) of the matching pairs;
the false-positive rate is then the share of non-matching pairs that also fall under it
(Yew & Lee, ECCV 2018, Sec. 5.1; the metric of 3DMatch).

Pure NumPy; no JAX needed.
"""
from __future__ import annotations

import math

import numpy as np


def threshold_at_recall(pos_dist: np.ndarray, recall: float = 0.95) -> float:
    """Smallest distance threshold t with ``mean(pos_dist <= t) >= recall``.

    Args:
      pos_dist: (P,) descriptor distances of matching pairs (any monotone distance: Euclidean or
        squared gives the same FPR). Must be finite and non-empty.
      recall: target recall in (0, 1].

    Returns:
      The threshold (one of the values of ``pos_dist``).
    """
    pos = np.asarray(pos_dist, dtype=np.float64).ravel()
    if pos.size == 0:
        raise ValueError("threshold_at_recall: no matching pairs")
    if not 0.0 < recall <= 1.0:
        raise ValueError(f"threshold_at_recall: recall must be in (0, 1], got {recall}")
    if not np.all(np.isfinite(pos)):
        raise ValueError("threshold_at_recall: non-finite distances of matching pairs")
    # The k-th smallest distance, k = ceil(recall * P), recalls k / P >= recall of the pairs.
    # A small tolerance keeps e.g. 0.95 * 20 = 19.000000000000004 from becoming 20.
    k = max(1, math.ceil(recall * pos.size - 1e-9))
    return float(np.partition(pos, k - 1)[k - 1])


def fpr_at_recall(pos_dist: np.ndarray, neg_dist: np.ndarray, recall: float = 0.95) -> float:
    """False-positive rate at the given recall.

    Args:
      pos_dist: (P,) descriptor distances of matching pairs.
      neg_dist: (Q,) descriptor distances of non-matching pairs.
      recall: target recall (0.95 in the paper).

    Returns:
      ``mean(neg_dist <= t)`` with ``t = threshold_at_recall(pos_dist, recall)``, in [0, 1].
      Non-finite negative distances count as far (never false positives).
    """
    neg = np.asarray(neg_dist, dtype=np.float64).ravel()
    if neg.size == 0:
        raise ValueError("fpr_at_recall: no non-matching pairs")
    t = threshold_at_recall(pos_dist, recall)
    return float(np.mean(neg <= t))


def fpr95(pos_dist: np.ndarray, neg_dist: np.ndarray) -> float:
    """FPR at 95 % recall (paper Table 1)."""
    return fpr_at_recall(pos_dist, neg_dist, 0.95)


def fpr95_from_descriptors(desc_a: np.ndarray, desc_b: np.ndarray,
                           is_match: np.ndarray) -> float:
    """FPR@95 from the descriptors of cluster pairs.

    Args:
      desc_a, desc_b: (P, d) descriptors of the two clusters of each pair.
      is_match: (P,) bool, True for matching pairs.

    Returns:
      FPR at 95 % recall of the Euclidean descriptor distances.
    """
    a = np.asarray(desc_a, dtype=np.float64)
    b = np.asarray(desc_b, dtype=np.float64)
    m = np.asarray(is_match, dtype=bool).ravel()
    if a.shape != b.shape or a.ndim != 2 or a.shape[0] != m.size:
        raise ValueError(f"fpr95_from_descriptors: shapes {a.shape}, {b.shape}, {m.shape} "
                         "do not describe P pairs of (P, d) descriptors")
    dist = np.linalg.norm(a - b, axis=1)
    return fpr95(dist[m], dist[~m])
