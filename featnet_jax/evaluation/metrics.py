"""Evaluation metrics (NumPy): keypoint-match precision (paper Fig. 4), ROC, registration tables.

Conventions: ``T_2to1 (4, 4)`` maps the points of cloud 2 into the frame of cloud 1 (the
``groundtruths.txt`` convention, REFERENCE.md "Data formats"). Distances are metres, angles degrees.
"""
from __future__ import annotations

import math
from typing import Any, Iterable, Mapping

import numpy as np

from featnet_jax.geometry import transform_points

#: Overlap radius of the precision protocol (REFERENCE.md: a point of the warped cloud 2 within 0.75 m).
OVERLAP_RADIUS = 0.75
#: Distance thresholds x of the precision curve (paper Fig. 4 spans 0..2 m), metres.
DEFAULT_THRESHOLDS = np.round(np.linspace(0.0, 2.0, 41), 6)
#: Success criterion of the registration protocol (paper Sec. 5.3): RTE < 2 m and RRE < 5 deg.
SUCCESS_RTE = 2.0
SUCCESS_RRE = 5.0

#: Definition of RRE stated in every output table.
RRE_DEFINITION = ("RRE = arccos((trace(R_gt^T R_est) - 1) / 2) in degrees; "
                  "RTE = ||t_est - t_gt|| in metres")


def nearest_descriptor(desc1: np.ndarray, desc2: np.ndarray,
                       chunk_size: int = 4096) -> np.ndarray:
    """Index of the nearest (squared Euclidean) row of ``desc2`` for each row of ``desc1``.

    Args:
      desc1: (M1, d) float descriptors; desc2: (M2, d), M2 >= 1.
    Returns:
      (M1,) int64 indices into ``desc2`` (exhaustive search, ties to the lowest index).
    """
    desc1 = np.asarray(desc1, np.float64)
    desc2 = np.asarray(desc2, np.float64)
    if len(desc2) == 0:
        raise ValueError("nearest_descriptor: desc2 is empty")
    n2 = np.sum(desc2 ** 2, axis=1)
    out = np.empty(len(desc1), np.int64)
    for s in range(0, len(desc1), chunk_size):
        d = desc1[s:s + chunk_size]
        sq = np.sum(d ** 2, axis=1)[:, None] - 2.0 * d @ desc2.T + n2[None, :]
        out[s:s + chunk_size] = np.argmin(sq, axis=1)
    return out


def overlap_mask(keypoints1: np.ndarray, points2: np.ndarray, T_2to1: np.ndarray,
                 radius: float = OVERLAP_RADIUS) -> np.ndarray:
    """Which keypoints of cloud 1 lie inside the overlap with cloud 2.

    Args:
      keypoints1: (M1, 3) metres, in cloud 1's frame.
      points2: (N2, 3) metres, all points of cloud 2 in its own frame.
      T_2to1: (4, 4) ground truth mapping cloud 2 into cloud 1's frame.
      radius: a keypoint is inside when a warped point of cloud 2 lies within this radius (0.75 m).
    Returns:
      (M1,) bool.
    """
    from scipy.spatial import cKDTree  # lazy: scipy.spatial costs register 0.5 s of start-up

    keypoints1 = np.asarray(keypoints1, np.float64).reshape(-1, 3)
    if len(keypoints1) == 0 or len(points2) == 0:
        return np.zeros(len(keypoints1), bool)
    warped = transform_points(np.asarray(T_2to1, np.float64), np.asarray(points2, np.float64))
    d, _ = cKDTree(warped).query(keypoints1, k=1, distance_upper_bound=radius)
    return np.isfinite(d) & (d <= radius)


def match_errors(keypoints1: np.ndarray, desc1: np.ndarray, keypoints2: np.ndarray,
                 desc2: np.ndarray, T_2to1: np.ndarray) -> np.ndarray:
    """Ground-truth error of each keypoint's nearest-descriptor match (paper Fig. 4 protocol).

    For keypoint i of cloud 1, j = its nearest descriptor among cloud 2's; the error is
    ``||k1_i - T_2to1 k2_j||`` (metres). Only valid rows must be passed.

    Args:
      keypoints1: (M1, 3), desc1: (M1, d); keypoints2: (M2, 3), desc2: (M2, d); T_2to1: (4, 4).
    Returns:
      (M1,) float64 errors, metres (``inf`` for every row when cloud 2 has no keypoints).
    """
    keypoints1 = np.asarray(keypoints1, np.float64).reshape(-1, 3)
    if len(keypoints1) == 0:
        return np.zeros(0)
    if len(keypoints2) == 0:
        return np.full(len(keypoints1), np.inf)
    j = nearest_descriptor(desc1, desc2)
    k2 = transform_points(np.asarray(T_2to1, np.float64), np.asarray(keypoints2, np.float64)[j])
    return np.linalg.norm(keypoints1 - k2, axis=1)


def precision_counts(errors: np.ndarray, in_overlap: np.ndarray,
                     thresholds: np.ndarray = DEFAULT_THRESHOLDS) -> tuple[int, np.ndarray]:
    """Counts behind the precision curve for one pair.

    Args:
      errors: (M1,) match errors, metres; in_overlap: (M1,) bool; thresholds: (T,) metres.
    Returns:
      ``(n_overlap, correct (T,) int64)``: keypoints inside the overlap, and how many of them have
      an error below each threshold (strictly, ``error < x``).
    """
    errors = np.asarray(errors, np.float64)
    in_overlap = np.asarray(in_overlap, bool)
    e = errors[in_overlap]
    correct = (e[None, :] < np.asarray(thresholds, np.float64)[:, None]).sum(axis=1)
    return int(in_overlap.sum()), correct.astype(np.int64)


def precision_curve(errors: np.ndarray, in_overlap: np.ndarray,
                    thresholds: np.ndarray = DEFAULT_THRESHOLDS) -> np.ndarray:
    """Precision at each distance threshold: share of in-overlap keypoints whose match error < x.

    Returns (T,) float64 in [0, 1]; all zeros when no keypoint is inside the overlap.
    """
    n, correct = precision_counts(errors, in_overlap, thresholds)
    return correct / n if n else np.zeros(len(thresholds))


def keypoint_precision(keypoints1, desc1, keypoints2, desc2, points2, T_2to1,
                       thresholds: np.ndarray = DEFAULT_THRESHOLDS,
                       overlap_radius: float = OVERLAP_RADIUS) -> tuple[int, np.ndarray]:
    """The paper's Fig. 4 counts for one pair: ``(n_overlap, correct (T,))``, see ``precision_counts``.

    Args: valid keypoints/descriptors of both clouds (each in its own frame), all points of cloud 2
    (its own frame) for the overlap test, and the ground truth ``T_2to1``.
    """
    inside = overlap_mask(keypoints1, points2, T_2to1, overlap_radius)
    errors = match_errors(keypoints1, desc1, keypoints2, desc2, T_2to1)
    return precision_counts(errors, inside, thresholds)


def threshold_index(thresholds: np.ndarray, x: float) -> int:
    """Index of threshold ``x`` in ``thresholds`` (ValueError when absent)."""
    idx = np.flatnonzero(np.isclose(np.asarray(thresholds), x))
    if len(idx) == 0:
        raise ValueError(f"threshold {x} is not among {list(thresholds)}")
    return int(idx[0])


# ---------------------------------------------------------------- descriptor matching (Table 1)

def roc_curve(distances: np.ndarray, labels: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """ROC of descriptor distances: a pair is declared matching when its distance <= threshold.

    Args:
      distances: (P,) descriptor distances; labels: (P,) bool, True for matching pairs.
    Returns:
      ``(fpr (K,), tpr (K,))`` over every distinct threshold, both starting at 0 and ending at 1.
    """
    distances = np.asarray(distances, np.float64)
    labels = np.asarray(labels, bool)
    npos, nneg = int(labels.sum()), int((~labels).sum())
    if npos == 0 or nneg == 0:
        raise ValueError("roc_curve needs both matching and non-matching pairs")
    order = np.argsort(distances, kind="stable")
    d, lab = distances[order], labels[order]
    tp = np.cumsum(lab)
    fp = np.cumsum(~lab)
    last = np.r_[np.flatnonzero(np.diff(d)), len(d) - 1]  # last index of each distinct distance
    tpr = np.r_[0.0, tp[last] / npos]
    fpr = np.r_[0.0, fp[last] / nneg]
    return fpr, tpr


# ---------------------------------------------------------------- registration (Table 2)

def is_success(rte: float, rre: float, max_rte: float = SUCCESS_RTE,
               max_rre: float = SUCCESS_RRE) -> bool:
    """Paper Sec. 5.3: RTE < 2 m and RRE < 5 deg."""
    return bool(rte < max_rte and rre < max_rre)


def _mean(x: list[float]) -> float:
    return float(np.mean(x)) if len(x) else float("nan")


def _std(x: list[float]) -> float:
    return float(np.std(x)) if len(x) else float("nan")


def aggregate_registration(records: Iterable[Mapping[str, Any]],
                           thresholds: np.ndarray = DEFAULT_THRESHOLDS) -> dict[str, Any]:
    """Table 2 figures of one method from its per-pair records.

    Each record needs ``rte`` (m), ``rre`` (deg), ``success`` (bool), ``iterations`` (RANSAC),
    ``time_per_cloud_s`` (keypoints + descriptors, mean of the two clouds), ``n_overlap`` (int)
    and ``correct`` ((T,) counts of ``precision_counts``). RTE/RRE of a pair without a RANSAC model
    are those of the returned (identity) transform.

    Returns a dict: ``num_pairs``, ``num_success``, ``success_rate`` (0..1), ``rte_mean``,
    ``rte_std``, ``rre_mean``, ``rre_std`` (over the successful pairs, as the paper),
    ``rte_mean_all``, ``rre_mean_all`` (over all pairs), ``avg_iterations`` (all pairs),
    ``time_per_cloud_s``, ``precision_1m`` (pooled over pairs: correct at 1 m / keypoints in
    overlap), ``precision_curve`` (list over ``thresholds``) and ``thresholds``; when the records
    carry ``trusted`` (``register``'s trust rule, issue 26), ``trusted_rate`` (0..1, all pairs),
    ``correct_trusted`` (successful pairs trusted) and ``wrong_trusted`` (failed pairs trusted).
    """
    records = list(records)
    n = len(records)
    succ = [r for r in records if r["success"]]
    n_overlap = sum(int(r["n_overlap"]) for r in records)
    correct = np.zeros(len(thresholds), np.int64)
    for r in records:
        correct += np.asarray(r["correct"], np.int64)
    curve = correct / n_overlap if n_overlap else np.full(len(thresholds), np.nan)
    i1 = threshold_index(thresholds, 1.0)
    return {
        "num_pairs": n,
        "num_success": len(succ),
        "success_rate": len(succ) / n if n else float("nan"),
        "rte_mean": _mean([r["rte"] for r in succ]),
        "rte_std": _std([r["rte"] for r in succ]),
        "rre_mean": _mean([r["rre"] for r in succ]),
        "rre_std": _std([r["rre"] for r in succ]),
        "rte_mean_all": _mean([r["rte"] for r in records]),
        "rre_mean_all": _mean([r["rre"] for r in records]),
        "avg_iterations": _mean([float(r["iterations"]) for r in records]),
        "time_per_cloud_s": _mean([float(r["time_per_cloud_s"]) for r in records]),
        "precision_1m": float(curve[i1]),
        "precision_curve": [float(c) for c in curve],
        "thresholds": [float(t) for t in thresholds],
        **_trust_figures(records),
    }


def _trust_figures(records: list[Mapping[str, Any]]) -> dict[str, Any]:
    """``trusted_rate``, ``correct_trusted``, ``wrong_trusted`` of records with ``trusted``
    (None values: not judged); NaN / 0 without them."""
    judged = [r for r in records if r.get("trusted") is not None]
    if not judged:
        return {"trusted_rate": float("nan"), "correct_trusted": 0, "wrong_trusted": 0}
    return {"trusted_rate": sum(bool(r["trusted"]) for r in judged) / len(judged),
            "correct_trusted": sum(bool(r["trusted"]) and r["success"] for r in judged),
            "wrong_trusted": sum(bool(r["trusted"]) and not r["success"] for r in judged)}


def _fmt(x: float, spec: str) -> str:
    return "n/a" if x is None or (isinstance(x, float) and math.isnan(x)) else format(x, spec)


def _success_text(r: Mapping[str, Any]) -> str:
    """``85.00 % [73-92]``: the success rate and its Wilson 95 % interval in % (the interval
    left out without ``num_success`` / ``num_pairs``)."""
    text = f"{_fmt(100 * r['success_rate'], '.2f')} %"
    k, n = r.get("num_success"), r.get("num_pairs")
    if k is None or not n:
        return text
    from featnet_jax.evaluation.intervals import wilson_interval
    lo, hi = wilson_interval(int(k), int(n))
    return f"{text} [{100 * lo:.0f}-{100 * hi:.0f}]"


def results_markdown(results: Mapping[str, Mapping[str, Any]], title: str,
                     names: Mapping[str, str] | None = None) -> str:
    """A table like the paper's Table 2 (RTE, RRE, success, iterations) plus precision at 1 m;
    the success rate with its Wilson 95 % interval (``num_success`` of ``num_pairs``)."""
    names = names or {}
    lines = [f"# {title}", "",
             "| Method | RTE (m) | RRE (deg) | Success | Trusted (wrong) | Avg # iter | "
             "Precision @1 m | RTE all (m) | RRE all (deg) | Time/cloud (s) | Pairs |",
             "|---|---|---|---|---|---|---|---|---|---|---|"]
    for key, r in results.items():
        lines.append(
            f"| {names.get(key, key)} | {_fmt(r['rte_mean'], '.3f')} ± {_fmt(r['rte_std'], '.3f')} "
            f"| {_fmt(r['rre_mean'], '.2f')} ± {_fmt(r['rre_std'], '.2f')} "
            f"| {_success_text(r)} "
            f"| {_fmt(100 * r.get('trusted_rate', float('nan')), '.1f')} % "
            f"({r.get('wrong_trusted', 0)}) | {_fmt(r['avg_iterations'], '.0f')} "
            f"| {_fmt(100 * r['precision_1m'], '.1f')} % | {_fmt(r['rte_mean_all'], '.3f')} "
            f"| {_fmt(r['rre_mean_all'], '.2f')} | {_fmt(r['time_per_cloud_s'], '.3f')} "
            f"| {r['num_pairs']} |")
    lines += ["",
              f"RTE/RRE mean ± std over the successful pairs (success: RTE < {SUCCESS_RTE:g} m and "
              f"RRE < {SUCCESS_RRE:g} deg; in brackets its Wilson 95 % interval over the pairs, "
              "evaluation/intervals.py); 'all' columns average over every pair. "
              f"{RRE_DEFINITION}. Precision @1 m (paper Fig. 4): of the keypoints of cloud 1 within "
              f"{OVERLAP_RADIUS} m of the warped cloud 2, the share whose nearest descriptor in "
              "cloud 2 lies within 1 m of its true position. No ICP. Trusted: the pairs "
              "`register`'s trust rule accepts (featnet_jax/acceptance.py, calibrated on "
              "3DFeat-Net features), in brackets those trusted although registered wrongly.", ""]
    return "\n".join(lines)


def json_safe(obj: Any) -> Any:
    """``obj`` with NaN/Inf floats replaced by None and NumPy scalars/arrays by Python values, so
    that ``json.dump`` writes valid JSON."""
    if isinstance(obj, Mapping):
        return {k: json_safe(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [json_safe(v) for v in obj]
    if isinstance(obj, np.ndarray):
        return json_safe(obj.tolist())
    if isinstance(obj, (np.floating, float)):
        return float(obj) if math.isfinite(obj) else None
    if isinstance(obj, np.integer):
        return int(obj)
    if isinstance(obj, np.bool_):
        return bool(obj)
    return obj
