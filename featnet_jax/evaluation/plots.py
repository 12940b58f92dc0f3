"""Figures (matplotlib, Agg backend): precision curve (paper Fig. 4), ROC (Table 1), registration
picture (Fig. 6 style, top and side view with inlier/outlier matches), attention map (Fig. 5).

Every function writes one image file and returns its path; nothing is shown on screen.
"""
from __future__ import annotations

import json
import os
from typing import Mapping, Sequence

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402
from matplotlib.collections import LineCollection  # noqa: E402

from featnet_jax.geometry import transform_points  # noqa: E402


def _save(fig, path: str | os.PathLike) -> str:
    path = os.fspath(path)
    d = os.path.dirname(path)
    if d:
        os.makedirs(d, exist_ok=True)
    fig.savefig(path, dpi=120, bbox_inches="tight")
    plt.close(fig)
    return path


def plot_precision_curves(thresholds: Sequence[float], curves: Mapping[str, Sequence[float]],
                          path: str | os.PathLike, title: str = "Keypoint match precision") -> str:
    """Precision of nearest-descriptor matches vs distance threshold x (metres), one curve each.

    Args:
      thresholds: (T,) metres; curves: name -> (T,) precision in [0, 1].
    """
    fig, ax = plt.subplots(figsize=(5.5, 4))
    for name, c in curves.items():
        ax.plot(thresholds, 100 * np.asarray(c, float), label=name, lw=1.8)
    ax.set_xlabel("distance threshold x (m)")
    ax.set_ylabel("precision (%)")
    ax.set_title(title)
    ax.grid(alpha=0.3)
    ax.set_xlim(min(thresholds), max(thresholds))
    ax.set_ylim(bottom=0)
    ax.legend(loc="upper left", fontsize=8)
    return _save(fig, path)


def plot_roc(curves: Mapping[str, tuple[np.ndarray, np.ndarray]], path: str | os.PathLike,
             fpr95: Mapping[str, float] | None = None,
             title: str = "Descriptor matching ROC") -> str:
    """ROC curves: name -> (fpr (K,), tpr (K,)); ``fpr95`` values are put into the legend."""
    fig, ax = plt.subplots(figsize=(5, 4.5))
    for name, (fpr, tpr) in curves.items():
        label = name if not fpr95 or name not in fpr95 else \
            f"{name} (FPR@95 {100 * fpr95[name]:.1f} %)"
        ax.plot(fpr, tpr, label=label, lw=1.8)
    ax.axhline(0.95, color="grey", ls=":", lw=1)
    ax.plot([0, 1], [0, 1], color="lightgrey", lw=1)
    ax.set_xlabel("false-positive rate")
    ax.set_ylabel("true-positive rate (recall)")
    ax.set_title(title)
    ax.grid(alpha=0.3)
    ax.legend(loc="lower right", fontsize=8)
    return _save(fig, path)


def _subsample(points: np.ndarray, max_points: int, seed: int = 0) -> np.ndarray:
    if len(points) <= max_points:
        return points
    idx = np.random.default_rng(seed).choice(len(points), max_points, replace=False)
    return points[idx]


def plot_registration(src_points: np.ndarray, tgt_points: np.ndarray, transform: np.ndarray,
                      path: str | os.PathLike, src_matches: np.ndarray | None = None,
                      tgt_matches: np.ndarray | None = None,
                      inlier_mask: np.ndarray | None = None, max_lines: int = 200,
                      max_points: int = 20000, title: str = "Registration") -> str:
    """Both clouds in the target frame (src warped by ``transform``), top (x-y) and side (x-z) view.

    Args:
      src_points: (N1, 3) in the source frame; tgt_points: (N2, 3) in the target frame.
      transform: (4, 4) mapping source into target.
      src_matches, tgt_matches: optional (C, 3) matched keypoints (each in its own frame);
        inlier matches are drawn green, outliers red (a random subset of at most ``max_lines``).
      inlier_mask: (C,) bool.
    """
    T = np.asarray(transform, np.float64)
    src_w = transform_points(T, np.asarray(src_points, np.float64))
    tgt = np.asarray(tgt_points, np.float64)
    src_w, tgt = _subsample(src_w, max_points, 1), _subsample(tgt, max_points, 2)
    fig, axes = plt.subplots(2, 1, figsize=(10, 11), height_ratios=[3, 1], layout="constrained")
    segs = None
    if src_matches is not None and tgt_matches is not None and len(src_matches):
        a = transform_points(T, np.asarray(src_matches, np.float64))
        b = np.asarray(tgt_matches, np.float64)
        inl = np.ones(len(a), bool) if inlier_mask is None else np.asarray(inlier_mask, bool)
        rng = np.random.default_rng(3)
        # inliers first; outliers are most matches, a quarter of the lines shows them
        sel_out = rng.permutation(np.flatnonzero(~inl))[:max_lines // 4]
        sel_in = rng.permutation(np.flatnonzero(inl))[:max_lines - len(sel_out)]
        segs = (a, b, sel_in, sel_out, int(inl.sum()), int((~inl).sum()))
    for ax, (i, j, name) in zip(axes, [(0, 1, "top view (x-y)"), (0, 2, "side view (x-z)")]):
        ax.scatter(tgt[:, i], tgt[:, j], s=0.3, c="tab:blue", alpha=0.5, label="target",
                   rasterized=True)
        ax.scatter(src_w[:, i], src_w[:, j], s=0.3, c="tab:orange", alpha=0.5,
                   label="source (aligned)", rasterized=True)
        if segs is not None:
            a, b, sel_in, sel_out, n_in, n_out = segs
            for sel, colour, lab, lw in [
                    (sel_out, "red", f"outlier matches ({n_out}, {len(sel_out)} drawn)", 0.5),
                    (sel_in, "limegreen", f"inlier matches ({n_in}, {len(sel_in)} drawn)", 1.2)]:
                if len(sel):
                    lines = np.stack([a[sel][:, [i, j]], b[sel][:, [i, j]]], axis=1)
                    ax.add_collection(LineCollection(lines, colors=colour, lw=lw, alpha=0.8,
                                                     label=lab))
            if len(sel_in):   # aligned inliers are short lines: mark their ends
                ax.scatter(b[sel_in, i], b[sel_in, j], s=14, facecolors="none",
                           edgecolors="green", linewidths=0.8)
        ax.set_aspect("equal", adjustable="box")
        ax.autoscale_view()
        ax.set_title(name)
        ax.set_xlabel("x (m)")
        ax.set_ylabel("y (m)" if j == 1 else "z (m)")
    axes[0].legend(loc="upper right", fontsize=8, markerscale=10)
    fig.suptitle(title)
    return _save(fig, path)


def plot_attention(points: np.ndarray, attention: np.ndarray, path: str | os.PathLike,
                   keypoints: np.ndarray | None = None, max_points: int = 40000,
                   title: str = "Attention (3DFeat-Net detector)") -> str:
    """Attention of every point as a colour map (brighter = higher), keypoints in red (Fig. 5).

    Args:
      points: (N, 3) metres; attention: (N,) >= 0; keypoints: optional (M, 3).
    Left: top view coloured by attention; right: the same with the keypoints over a height map.
    """
    points = np.asarray(points, np.float64)
    att = np.asarray(attention, np.float64)
    if len(points) > max_points:
        idx = np.random.default_rng(0).choice(len(points), max_points, replace=False)
        points, att = points[idx], att[idx]
    order = np.argsort(att)  # high attention drawn last (on top)
    fig, axes = plt.subplots(1, 2, figsize=(13, 6), layout="constrained")
    sc = axes[0].scatter(points[order, 0], points[order, 1], c=att[order], s=1.0, cmap="inferno",
                         rasterized=True)
    fig.colorbar(sc, ax=axes[0], shrink=0.8, label="attention")
    axes[0].set_title("attention")
    zorder = np.argsort(points[:, 2])
    axes[1].scatter(points[zorder, 0], points[zorder, 1], c=points[zorder, 2], s=0.5,
                    cmap="viridis", alpha=0.6, rasterized=True)
    if keypoints is not None and len(keypoints):
        kp = np.asarray(keypoints, np.float64)
        axes[1].scatter(kp[:, 0], kp[:, 1], s=6, c="red", label=f"keypoints ({len(kp)})")
        axes[1].legend(loc="upper right", fontsize=8)
    axes[1].set_title("keypoints (colour: height)")
    for ax in axes:
        ax.set_aspect("equal", adjustable="datalim")
        ax.set_xlabel("x (m)")
        ax.set_ylabel("y (m)")
    fig.suptitle(title)
    return _save(fig, path)


def read_validation_curve(run_dir: str | os.PathLike, metric: str = "fpr95"
                          ) -> tuple[np.ndarray, np.ndarray, int | None]:
    """The validation records of a training run (``RUN/metrics.jsonl``, written by the train loop).

    Returns:
      (steps (P,) int global steps, values (P,) float, first global step of phase "full" or None).
      A line cut by a kill is skipped; a later record of the same step (a resumed run) wins.
    Raises:
      FileNotFoundError: the run has no metrics.jsonl.
    """
    path = os.path.join(os.fspath(run_dir), "metrics.jsonl")
    if not os.path.isfile(path):
        raise FileNotFoundError(f"{run_dir}: no metrics.jsonl (not a training run folder?)")
    by_step: dict[int, float] = {}
    full_start = None
    with open(path) as f:
        for line in f:
            try:
                rec = json.loads(line)
            except json.JSONDecodeError:
                continue
            if rec.get("phase") == "full" and full_start is None:
                full_start = int(rec["global_step"]) - int(rec["step"])
            if metric in rec:
                by_step[int(rec["global_step"])] = float(rec[metric])
    steps = np.array(sorted(by_step), dtype=int)
    return steps, np.array([by_step[s] for s in steps], float), full_start


def plot_validation_curves(curves: Mapping[str, tuple[np.ndarray, np.ndarray, int | None]],
                           path: str | os.PathLike, metric: str = "fpr95",
                           references: Mapping[str, float] | None = None) -> str:
    """Validation metric against global step, one line per run (``read_validation_curve``'s
    tuples), dashed horizontal lines for ``references`` (label -> value), the start of phase 2
    dotted."""
    fig, ax = plt.subplots(figsize=(6.5, 4))
    starts = set()
    for name, (steps, values, full_start) in curves.items():
        ax.plot(steps, values, marker="o", ms=3, lw=1.6, label=name)
        if full_start is not None:
            starts.add(full_start)
    for name, value in (references or {}).items():
        ax.axhline(value, ls="--", lw=1.2, color="grey")
        ax.text(ax.get_xlim()[0], value, f" {name} {value:.3f}", va="bottom", fontsize=8)
    for s in sorted(starts):
        ax.axvline(s, ls=":", lw=1, color="black")
    ax.set_xlabel("global step (phase 1 pretrain, then phase 2 full)")
    ax.set_ylabel("validation FPR@95" if metric == "fpr95" else metric)
    ax.grid(alpha=0.3)
    ax.legend(fontsize=8)
    return _save(fig, path)
