"""The analysis half of benchmarks/trust_calibration.py: which statistics separate the classes,
the rule fitted on the calibration set, and its figures on the validation set (issue 26).

A pair's answer is RANSAC's transform (``register``) or the one ``register --icp`` keeps
(featnet_jax.acceptance.icp_answer); the statistics are featnet_jax.acceptance.trust_statistics
of that answer. Classes: ``correct`` (overlapping, answer within 2 m / 5 deg), ``aliased``
(overlapping, answer wrong), ``non_overlapping`` (``same_scene`` and ``cross_scene`` pairs).
Wrong answers = aliased + non-overlapping.
"""
from __future__ import annotations

import glob
import itertools
import json
import os
from collections import defaultdict

import numpy as np

from featnet_jax import acceptance as acc
from featnet_jax.verification import inlier_spread

#: Targets of issue 26 on the validation half.
MAX_WRONG_TRUSTED = 0.01        # pooled and per scene kind
MAX_WRONG_TRUSTED_CELL = 0.03   # per sensor x scene cell
MIN_CORRECT_TRUSTED = 0.97
#: Quantiles of the correct pairs' values tried as thresholds of each statistic.
QUANTILES = np.r_[0.0, np.linspace(0.0025, 0.06, 24)]


def load(paths, cache_dir: str | None = None) -> list[dict]:
    """The JSON lines of ``paths``; a record made before ``keypoint_spread`` was recorded gets
    it from its source cloud's cached features under ``cache_dir``."""
    out = []
    for p in paths:
        with open(p) as fh:
            out += [json.loads(line) for line in fh if line.strip()]
    missing = [r for r in out if "keypoint_spread" not in r]
    if missing:
        if cache_dir is None:
            raise SystemExit(f"{len(missing)} records lack keypoint_spread: pass --cache_dir")
        for r in missing:
            (cell, idx) = r["src"]
            found = glob.glob(os.path.join(cache_dir, f"{r['set']}_*_s{r['detector_stride']}"
                                           f"n{r['detector_nsample']}", cell, f"{idx}.npz"))
            if len(found) != 1:
                raise SystemExit(f"{r['set']} {cell} {idx}: no single cached cloud ({found})")
            d = np.load(found[0])
            r["keypoint_spread"] = inlier_spread(d["keypoints"][d["mask"].astype(bool)])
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


class Problem:
    """The arrays the fit works on: signed statistics, labels and group ids of a set of pairs."""

    def __init__(self, stats: np.ndarray, labels: np.ndarray, records: list[dict]):
        self.stats, self.labels = stats, labels
        self.correct = labels == "correct"
        self.wrong = ~self.correct
        self.scene = _ids([r["scene"] for r in records])
        self.cell = _ids([r["cell"] for r in records])

    def subset(self, mask: np.ndarray) -> "Problem":
        out = object.__new__(Problem)
        out.stats, out.labels = self.stats[mask], self.labels[mask]
        out.correct, out.wrong = self.correct[mask], self.wrong[mask]
        out.scene, out.cell = self.scene[mask], self.cell[mask]
        return out


def _ids(values: list[str]) -> np.ndarray:
    names = sorted(set(values))
    return np.asarray([names.index(v) for v in values], np.int64)


def _rates(ok: np.ndarray, ids: np.ndarray, mask: np.ndarray) -> np.ndarray:
    """Accepted share per group among ``mask`` (groups without a pair of ``mask``: NaN)."""
    n = np.bincount(ids[mask], minlength=ids.max() + 1 if len(ids) else 0)
    k = np.bincount(ids[mask], weights=ok[mask], minlength=len(n))
    with np.errstate(invalid="ignore", divide="ignore"):
        return k / n


def objective(ok: np.ndarray, p: Problem) -> float:
    """True accept, penalised by every target of issue 26 the set misses (the fitting aim):
    wrong answers trusted pooled and per scene kind (aimed at half of 1 %), per cell (half of
    3 %), and correct answers trusted per scene kind below 97 %."""
    pooled_c = ok[p.correct].mean() if p.correct.any() else 0.0
    pooled_w = ok[p.wrong].mean() if p.wrong.any() else 0.0
    pen = 20 * max(0.0, pooled_w - MAX_WRONG_TRUSTED * 0.5)
    sw = _rates(ok, p.scene, p.wrong)
    sc = _rates(ok, p.scene, p.correct)
    cw = _rates(ok, p.cell, p.wrong)
    pen += 5 * np.nansum(np.maximum(0.0, sw - MAX_WRONG_TRUSTED * 0.5))
    pen += 0.3 * np.nansum(np.maximum(0.0, MIN_CORRECT_TRUSTED - sc))
    pen += 2 * np.nansum(np.maximum(0.0, cw - MAX_WRONG_TRUSTED_CELL * 0.5))
    return float(pooled_c - pen)


def fit(p: Problem, names, start: dict[str, float], rounds: int = 4):
    """Coordinate ascent over the signed thresholds of ``names`` (candidates: quantiles of the
    correct pairs' values, and no bound), from ``start``. Returns ``(thresholds, objective)``."""
    th = {n: start.get(n, -np.inf) for n in names}
    best = objective(accepted(p.stats, th), p)
    for _ in range(rounds):
        changed = False
        for n in names:
            col = p.stats[p.correct, NAMES.index(n)]
            cands = np.unique(np.r_[np.quantile(col, QUANTILES), -np.inf])
            for c in cands:
                trial = {**th, n: float(c)}
                o = objective(accepted(p.stats, trial), p)
                if o > best + 1e-9:
                    best, th, changed = o, trial, True
        if not changed:
            break
    return {k: v for k, v in th.items() if np.isfinite(v)}, best


#: Statistics a rule may combine with ``inlier_excess`` (the guard against other places), at
#: most :data:`MAX_EXTRA` of them, chosen by cross-validation within the calibration set.
MAX_EXTRA = 3


def choose_rule(p: Problem, records: list[dict]) -> tuple[dict, list[str]]:
    """The statistics of the rule, by two-fold cross-validation inside the calibration set
    (folds by layout: the parity of the source cloud's pair), then their thresholds fitted on
    all of it. Returns ``(signed thresholds, report lines)``."""
    fold = np.asarray([(r["src"][1] // 2) % 2 for r in records])
    others = [n for n in NAMES if n != "inlier_excess"]
    scored = []
    for k in range(MAX_EXTRA + 1):
        for extra in itertools.combinations(others, k):
            names = ["inlier_excess", *extra]
            cv = []
            for f in (0, 1):
                th, _ = fit(p.subset(fold == f), names, {"inlier_excess": 16.0}, rounds=2)
                cv.append(objective(accepted(p.subset(fold != f).stats, th),
                                    p.subset(fold != f)))
            scored.append((float(np.mean(cv)), -k, names))
    scored.sort(reverse=True)
    lines = ["\nstatistics of the rule, two-fold cross-validation inside the calibration set "
             "(best 8 of " + str(len(scored)) + " subsets; objective: correct trusted minus "
             "penalties for missed targets):"]
    lines += [f"  {o:+.4f}  {' + '.join(names)}" for o, _, names in scored[:8]]
    th, obj = fit(p, scored[0][2], {"inlier_excess": 16.0})
    return th, lines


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
    """Print (and with ``--markdown`` write) the separation of each statistic, the old and the
    shipped rule, and the rule fitted on the calibration set (RANSAC's answer) with its
    figures on the validation set for ``register``'s and ``register --icp``'s answers; the last
    line is the fitted rule as JSON (what ``acceptance.TRUST_RULE`` holds)."""
    cal, val = load(args.calibration, args.cache_dir), load(args.validation, args.cache_dir)
    lines = []
    sc, lc, rc = labelled(cal, "ransac")
    n_cls = {c: int(np.sum(lc == c)) for c in ("correct", "aliased", "non_overlapping")}
    lines.append(f"calibration set: {len(rc)} pairs {n_cls}; validation set: {len(val)} pairs")
    lines.append("\nseparation on the calibration set (RANSAC's answer), AUC of correct vs "
                 "aliased / vs non-overlapping (1 = perfect, 0.5 = chance):")
    for k, n in enumerate(NAMES):
        pos = sc[lc == "correct", k]
        lines.append(f"  {n:18s} aliased {auc(pos, sc[lc == 'aliased', k]):.3f}   "
                     f"non-overlapping {auc(pos, sc[lc == 'non_overlapping', k]):.3f}   "
                     f"correct median {acc.TRUST_STATISTICS[n] * np.median(pos):.3g}")
    problem = Problem(sc, lc, rc)
    th, chosen = choose_rule(problem, rc)
    lines += chosen
    rule = signed(th)
    lines.append(f"\nfitted on the calibration set: {json.dumps(rule)} (objective "
                 f"{objective(accepted(sc, th), problem):.4f})")
    lines += table("fitted rule, calibration set, pooled", figures(accepted(sc, th), lc, rc))
    rules = (("old rule (inlier_excess >= 16)", {"inlier_excess": 16}),
             ("shipped rule (acceptance.TRUST_RULE)", acc.TRUST_RULE), ("fitted rule", rule))
    for mode in ("ransac", "icp"):
        sv, lv, rv = labelled(val, mode)
        answer = "register's answer (RANSAC)" if mode == "ransac" else "register --icp's answer"
        lines.append(f"\n===== validation set, {answer} =====")
        for name, r in rules:
            lines += table(f"{name}, pooled", figures(accepted(sv, signed(r)), lv, rv))
        ok = accepted(sv, th)
        for title, key in (("per scene kind", lambda r: r["scene"]),
                           ("per sensor", lambda r: r["sensor"]),
                           ("per cell", lambda r: r["cell"])):
            lines += table(f"fitted rule, {title}", figures(ok, lv, rv, key))
    text = "\n".join(lines)
    print(text)
    if args.markdown:
        with open(args.markdown, "w") as fh:
            fh.write("```\n" + text + "\n```\n")
    print(json.dumps({"rule": rule}))
