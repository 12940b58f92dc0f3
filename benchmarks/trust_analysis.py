"""The analysis half of benchmarks/trust_calibration.py: which statistics separate the classes,
the rule fitted on the calibration set, and its figures on the validation set (issue 26).

A pair's answer is RANSAC's transform (``register``) or the one ``register --icp`` keeps
(featnet_jax.acceptance.icp_answer); the statistics are featnet_jax.acceptance.trust_statistics
of that answer. Classes: ``correct`` (overlapping, answer within 2 m / 5 deg), ``aliased``
(overlapping, answer wrong), ``non_overlapping`` (``same_scene`` and ``cross_scene`` pairs).
Wrong answers = aliased + non-overlapping.
"""
from __future__ import annotations

import json
from collections import defaultdict

import numpy as np

from featnet_jax import acceptance as acc

#: Targets of issue 26 on the validation half.
MAX_WRONG_TRUSTED = 0.01        # pooled and per scene kind
MAX_WRONG_TRUSTED_CELL = 0.03   # per sensor x scene cell
MIN_CORRECT_TRUSTED = 0.97
#: Quantiles of the correct pairs' values tried as thresholds of each statistic.
QUANTILES = np.r_[0.0, np.linspace(0.0025, 0.06, 24)]


def load(paths) -> list[dict]:
    out = []
    for p in paths:
        with open(p) as fh:
            out += [json.loads(line) for line in fh if line.strip()]
    return out


def labelled(records, mode: str) -> tuple[np.ndarray, np.ndarray, list[dict]]:
    """``(stats (P, S) float, label (P,) in {correct, aliased, non_overlapping}, records)``;
    the statistics signed by their direction (larger = more trustworthy)."""
    stats, labels = [], []
    for r in records:
        ev = acc.evidence_of_record(r, mode)
        stats.append([d * ev.statistic(n) for n, d in acc.TRUST_STATISTICS.items()])
        if r["class"] == "overlap":
            ok = r["correct_icp"] if mode == "icp" and ev.answer == "icp" else r["correct_ransac"]
            labels.append("correct" if ok else "aliased")
        else:
            labels.append("non_overlapping")
    return np.asarray(stats, float), np.asarray(labels), records


def auc(pos: np.ndarray, neg: np.ndarray) -> float:
    """P(a correct pair's value > a wrong one's), ties half."""
    if len(pos) == 0 or len(neg) == 0:
        return float("nan")
    s = np.sort(neg)
    lo = np.searchsorted(s, pos, "left")
    hi = np.searchsorted(s, pos, "right")
    return float(np.mean((lo + hi) / 2) / len(neg))


NAMES = list(acc.TRUST_STATISTICS)


def signed(rule: dict[str, float]) -> dict[str, float]:
    """A rule's thresholds in the signed space of :func:`labelled` (and back: the same map)."""
    return {n: acc.TRUST_STATISTICS[n] * t for n, t in rule.items()}


def accepted(stats: np.ndarray, thresholds: dict[str, float]) -> np.ndarray:
    """Pairs whose signed statistics reach every signed threshold."""
    ok = np.ones(len(stats), bool)
    for name, t in thresholds.items():
        ok &= stats[:, NAMES.index(name)] >= t
    return ok


def figures(ok, labels, records, key=None) -> dict:
    """Trusted shares per class (pooled, or per value of ``key(record)``)."""
    groups = defaultdict(list)
    for i, r in enumerate(records):
        groups["all" if key is None else key(r)].append(i)
    out = {}
    for g, idx in sorted(groups.items()):
        idx = np.asarray(idx)
        lab, a = labels[idx], ok[idx]
        row = {}
        for cls in ("correct", "aliased", "non_overlapping"):
            m = lab == cls
            row[cls] = (int(a[m].sum()), int(m.sum()))
        wrong = lab != "correct"
        row["wrong"] = (int(a[wrong].sum()), int(wrong.sum()))
        out[g] = row
    return out


def _share(t) -> float:
    return t[0] / t[1] if t[1] else 0.0


def objective(ok, labels, records) -> float:
    """True accept, penalised by every target of issue 26 the set misses (the fitting aim)."""
    pooled = figures(ok, labels, records)["all"]
    scenes = figures(ok, labels, records, lambda r: r["scene"])
    cells = figures(ok, labels, records, lambda r: r["cell"])
    pen = 10 * max(0.0, _share(pooled["wrong"]) - MAX_WRONG_TRUSTED * 0.5)
    pen += sum(3 * max(0.0, _share(s["wrong"]) - MAX_WRONG_TRUSTED * 0.5)
               for s in scenes.values())
    pen += sum(1 * max(0.0, _share(c["wrong"]) - MAX_WRONG_TRUSTED_CELL * 0.5)
               for c in cells.values())
    return _share(pooled["correct"]) - pen


def fit(stats, labels, records, names, start: dict[str, float], rounds: int = 4):
    """Coordinate ascent over the thresholds of ``names`` (candidates: quantiles of the correct
    pairs' values), from ``start``."""
    th = dict(start)
    correct = labels == "correct"
    best = objective(accepted(stats, th), labels, records)
    for _ in range(rounds):
        changed = False
        for n in names:
            col = stats[correct, NAMES.index(n)]
            cands = np.unique(np.r_[np.quantile(col, QUANTILES), -np.inf])
            for c in cands:
                trial = {**th, n: float(c)}
                o = objective(accepted(stats, trial), labels, records)
                if o > best + 1e-9:
                    best, th, changed = o, trial, True
        if not changed:
            break
    return {k: v for k, v in th.items() if np.isfinite(v)}, best


def _fmt(t) -> str:
    return f"{_share(t):6.1%} ({t[0]}/{t[1]})"


def table(title, fig) -> list[str]:
    rows = [f"\n{title}", f"  {'group':26s} {'correct trusted':>18s} {'aliased trusted':>18s} "
            f"{'non-overlap trusted':>20s} {'wrong trusted':>18s}"]
    for g, row in fig.items():
        rows.append(f"  {g:26s} {_fmt(row['correct']):>18s} {_fmt(row['aliased']):>18s} "
                    f"{_fmt(row['non_overlapping']):>20s} {_fmt(row['wrong']):>18s}")
    return rows


def analyse(args) -> None:
    cal, val = load(args.calibration), load(args.validation)
    lines = []
    for mode in ("ransac", "icp"):
        sc, lc, rc = labelled(cal, mode)
        sv, lv, rv = labelled(val, mode)
        lines.append(f"\n===== answer: {mode} ({len(rc)} calibration pairs, {len(rv)} "
                     "validation pairs) =====")
        lines.append("separation on the calibration set, AUC correct vs aliased / vs "
                     "non-overlapping (1 = perfect):")
        for k, n in enumerate(NAMES):
            pos = sc[lc == "correct", k]
            lines.append(f"  {n:18s} aliased {auc(pos, sc[lc == 'aliased', k]):.3f}   "
                         f"non-overlapping {auc(pos, sc[lc == 'non_overlapping', k]):.3f}   "
                         f"correct median {np.median(pos):.3g}")
        for name, rule in (("shipped rule (acceptance.TRUST_RULE)", acc.TRUST_RULE),
                           ("old rule (inlier_excess >= 16)", {"inlier_excess": 16})):
            lines += table(f"{name}, validation set, pooled", figures(
                accepted(sv, signed(rule)), lv, rv))
        th, obj = fit(sc, lc, rc, NAMES, {"inlier_excess": 16.0})
        lines.append(f"\nfitted on the calibration set: {signed(th)} (objective {obj:.4f})")
        for title, key in (("pooled", None), ("per scene kind", lambda r: r["scene"]),
                           ("per sensor", lambda r: r["sensor"]),
                           ("per cell", lambda r: r["cell"])):
            lines += table(f"fitted rule, calibration set, {title}",
                           figures(accepted(sc, th), lc, rc, key)) if key is None else []
            lines += table(f"fitted rule, validation set, {title}",
                           figures(accepted(sv, th), lv, rv, key))
    text = "\n".join(lines)
    print(text)
    if args.markdown:
        with open(args.markdown, "w") as fh:
            fh.write("```\n" + text + "\n```\n")
