"""The analysis half of benchmarks/trust_calibration.py: which statistics separate the classes,
the rule fitted on the calibration set, and its figures on the validation set (issue 26).

A pair's answer is RANSAC's transform (``register``) or the one ``register --icp`` keeps
(featnet_jax.acceptance.icp_answer); the statistics are featnet_jax.acceptance.trust_statistics
of that answer. Classes: ``correct`` (overlapping, answer within 2 m / 5 deg), ``aliased``
(overlapping, answer wrong), ``non_overlapping`` (``same_scene`` and ``cross_scene`` pairs).
Wrong answers = aliased + non-overlapping.
"""
from __future__ import annotations

import dataclasses
import glob
import itertools
import json
import os
import sys
from collections import defaultdict

import numpy as np

from featnet_jax import acceptance as acc
from featnet_jax.verification import inlier_spread

#: Targets of issue 26 on the validation half.
MAX_WRONG_TRUSTED = 0.01        # pooled and per scene kind
MAX_WRONG_TRUSTED_CELL = 0.03   # per sensor x scene cell
MIN_CORRECT_TRUSTED = 0.97
#: The pooled share of wrong answers trusted the fit aims at on the calibration set (below the
#: 1 % target, for the validation set's sake).
AIM_WRONG = 0.008
#: The guard every rule keeps: the count-only rule against clouds of other places (issue 18).
GUARD = {"inlier_excess": 16.0}
#: Quantiles of the correct pairs' values tried as thresholds of each statistic.
QUANTILES = np.r_[0.0, np.linspace(0.005, 0.12, 24), np.linspace(0.14, 0.4, 14)]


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
    """Correct answers trusted, penalised by every target of issue 26 the set misses (the
    fitting aim; a wrong answer trusted is the worse error, so its targets weigh most): wrong
    answers trusted pooled (aimed at :data:`AIM_WRONG`), per scene kind (1 %) and per cell
    (3 %), and correct answers trusted per scene kind below 97 %."""
    pooled_c = ok[p.correct].mean() if p.correct.any() else 0.0
    pooled_w = ok[p.wrong].mean() if p.wrong.any() else 0.0
    pen = 100 * max(0.0, pooled_w - AIM_WRONG)
    sw = _rates(ok, p.scene, p.wrong)
    sc = _rates(ok, p.scene, p.correct)
    cw = _rates(ok, p.cell, p.wrong)
    pen += 10 * np.nansum(np.maximum(0.0, sw - MAX_WRONG_TRUSTED))
    pen += 0.3 * np.nansum(np.maximum(0.0, MIN_CORRECT_TRUSTED - sc))
    pen += 3 * np.nansum(np.maximum(0.0, cw - MAX_WRONG_TRUSTED_CELL))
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
            if n in GUARD:   # the guard against other places is never loosened
                cands = np.unique(np.r_[cands[cands >= signed(GUARD)[n]], signed(GUARD)[n]])
            for c in cands:
                trial = {**th, n: float(c)}
                o = objective(accepted(p.stats, trial), p)
                if o > best + 1e-9:
                    best, th, changed = o, trial, True
        if not changed:
            break
    return {k: v for k, v in th.items() if np.isfinite(v)}, best


#: Statistics a rule may use. Not the dense fitness: it is the overlap share of the two crops,
#: which depends on how a scan was cropped and how far apart the scans are as much as on
#: whether the answer is right (the real Oxford example pair, registered correctly, reads
#: 0.800; the simulated cells' correct pairs range over 0.5-1.0).
RULE_CANDIDATES = [n for n in NAMES if n != "fitness" and n not in acc.FREE_SPACE_STATISTICS]
#: ... and with both viewpoints known (the free-space statistics).
RULE_CANDIDATES_VIEWPOINTS = [n for n in NAMES if n != "fitness"]
#: Statistics a rule may combine with ``inlier_excess`` (the guard against other places), at
#: most :data:`MAX_EXTRA` of them, chosen by cross-validation within the calibration set.
MAX_EXTRA = 3


def choose_rule(p: Problem, records: list[dict], candidates=None) -> tuple[dict, list[str]]:
    """The statistics of the rule, by two-fold cross-validation inside the calibration set
    (folds by layout: the parity of the source cloud's pair), then their thresholds fitted on
    all of it. Returns ``(signed thresholds, report lines)``."""
    fold = np.asarray([(r["src"][1] // 2) % 2 for r in records])
    others = [n for n in (candidates or RULE_CANDIDATES) if n != "inlier_excess"]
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


TrustScore = acc.TrustScore


#: Ridge penalty of the logistic regression (on standardised statistics).
RIDGE = 1e-2


def fit_score(p: Problem, guard: dict[str, float], candidates=None) -> TrustScore:
    """Logistic regression of correct (1) against wrong (0) answers on the signed statistics of
    the pairs passing ``guard`` (signed thresholds), Newton's method with a small ridge; its
    threshold from :func:`choose_threshold`."""
    keep = accepted(p.stats, guard)
    candidates = list(candidates or RULE_CANDIDATES)
    cols = [NAMES.index(n) for n in candidates]
    X, y = p.stats[keep][:, cols], p.correct[keep].astype(float)
    mean, scale = X.mean(0), X.std(0) + 1e-9
    Z = np.c_[np.clip((X - mean) / scale, -TrustScore.CLIP, TrustScore.CLIP),
              np.ones(len(X))]
    w = np.zeros(Z.shape[1])
    for _ in range(100):
        q = 1.0 / (1.0 + np.exp(-Z @ w))
        g = Z.T @ (q - y) + RIDGE * np.r_[w[:-1], 0.0]
        H = (Z * (q * (1 - q))[:, None]).T @ Z + RIDGE * np.eye(len(w))
        step = np.linalg.solve(H, g)
        w -= step
        if np.max(np.abs(step)) < 1e-8:
            break
    score = TrustScore(tuple(candidates), tuple(map(float, mean)),
                           tuple(map(float, scale)),
                           tuple(map(float, w[:-1])), float(w[-1]), 0.0)
    return dataclasses.replace(score, threshold=choose_threshold(p, guard, score))


def score_values(p: Problem, score: TrustScore) -> np.ndarray:
    """The score of every pair of ``p`` (signed statistics in NAMES order)."""
    cols = [NAMES.index(n) for n in score.names]
    z = np.clip((p.stats[:, cols] - np.asarray(score.mean)) / np.asarray(score.scale),
                -TrustScore.CLIP, TrustScore.CLIP)
    return score.bias + z @ np.asarray(score.weights)


def choose_threshold(p: Problem, guard: dict[str, float], score: TrustScore) -> float:
    """The lowest threshold at which the calibration set meets the aims: wrong answers trusted
    at most :data:`AIM_WRONG` pooled, :data:`MAX_WRONG_TRUSTED` per scene kind and
    :data:`MAX_WRONG_TRUSTED_CELL` per cell."""
    base = accepted(p.stats, guard)
    values = score_values(p, score)
    for t in np.unique(values[base & p.wrong]).tolist() + [np.inf]:
        t = float(np.nextafter(t, np.inf))
        ok = base & (values >= t)
        if (ok[p.wrong].mean() <= AIM_WRONG
                and np.nanmax(_rates(ok, p.scene, p.wrong)) <= MAX_WRONG_TRUSTED
                and np.nanmax(_rates(ok, p.cell, p.wrong)) <= MAX_WRONG_TRUSTED_CELL):
            return t
    return float("inf")


def score_accepted(stats: np.ndarray, guard: dict[str, float], score: TrustScore
                   ) -> np.ndarray:
    out = object.__new__(Problem)
    out.stats = stats
    return accepted(stats, guard) & (score_values(out, score) >= score.threshold)


def _held_out(p: Problem, records: list[dict], form: str, guard: dict[str, float],
              conj_names: list[str], candidates=None):
    """For each of the two folds of the calibration set (by layout: the parity of the source
    cloud's pair), ``(the other fold, its pairs trusted)`` by the ``form`` of rule
    (``"bounds"`` on ``conj_names`` or ``"score"``: ``guard`` + a score of ``candidates``)
    fitted on the fold."""
    fold = np.asarray([(r["src"][1] // 2) % 2 for r in records])
    for f in (0, 1):
        tr, te = p.subset(fold == f), p.subset(fold != f)
        if form == "bounds":
            th, _ = fit(tr, conj_names, {"inlier_excess": 16.0})
            yield te, accepted(te.stats, th)
        else:
            yield te, score_accepted(te.stats, guard, fit_score(tr, guard, candidates))


def cross_validate(p: Problem, records: list[dict], guard: dict[str, float],
                   conj_names: list[str], candidates=None) -> list[str]:
    """Both kinds of rule fitted on one fold of the calibration set (by layout) and scored on
    the other: correct and wrong answers trusted."""
    lines = ["\ntwo-fold cross-validation inside the calibration set (fit on one fold, "
             "figures on the other; correct trusted / wrong trusted):"]
    for name in ("bounds", "score"):
        row = [f"{ok[te.correct].mean():.1%} / {ok[te.wrong].mean():.2%}"
               for te, ok in _held_out(p, records, name, guard, conj_names, candidates)]
        label = ("bounds on " + " + ".join(conj_names) if name == "bounds"
                 else "guard + logistic score of all statistics")
        lines.append(f"  {label}: fold 0 -> 1 {row[0]}, fold 1 -> 0 {row[1]}")
    return lines


def choose_form(p: Problem, records: list[dict], guard: dict[str, float],
                conj_names: list[str], candidates=None) -> tuple[str, list[str]]:
    """Which form of rule replaces the shipped one: ``"bounds"`` (thresholds on
    ``conj_names``) or ``"score"`` (the guard + a logistic score of ``candidates``), whichever
    has the higher two-fold cross-validated :func:`objective` inside the calibration set (folds
    by layout, as :func:`cross_validate`; ties: the bounds). Returns ``(form, report lines)``."""
    means = {form: float(np.mean([objective(ok, te) for te, ok in _held_out(
        p, records, form, guard, conj_names, candidates)])) for form in ("bounds", "score")}
    form = "score" if means["score"] > means["bounds"] else "bounds"
    return form, [f"\nform of the rule by cross-validated objective: bounds "
                  f"{means['bounds']:+.4f}, guard + score {means['score']:+.4f} -> {form}"]


#: Shares of wrong answers trusted at which :func:`tradeoff` reads the correct answers trusted.
TRADEOFF_CAPS = (0.0025, 0.005, 0.01, 0.02, 0.05, 0.10, 0.20)


def tradeoff(p: Problem, guard: dict[str, float], score: TrustScore,
             caps=TRADEOFF_CAPS) -> list[str]:
    """How far the evidence is from the targets: on the pairs of ``p``, the share of correct
    answers trusted by ``guard`` + ``score`` with its threshold moved to the lowest value at
    which at most ``cap`` of the wrong answers are trusted (pooled), for each cap; and the
    guard's own share (no threshold on the score: the ceiling of any rule keeping the guard)."""
    base = accepted(p.stats, guard)
    values = score_values(p, score)
    lines = ["\ntrade-off of the guard + score on these pairs (its threshold moved; pooled): "
             f"the guard alone trusts {base[p.correct].mean():.1%} of the correct answers and "
             f"{base[p.wrong].mean():.2%} of the wrong ones"]
    cands = np.unique(values[base])
    for cap in caps:
        best = 0.0
        for t in cands:           # ascending: the first threshold within the cap trusts most
            ok = base & (values >= t)
            if ok[p.wrong].mean() <= cap:
                best = ok[p.correct].mean()
                break
        lines.append(f"  wrong trusted <= {cap:.2%}: correct trusted {best:.1%}")
    return lines


def _fmt(t) -> str:
    return f"{_share(t):6.1%} ({t[0]}/{t[1]})"


def table(title, fig) -> list[str]:
    rows = [f"\n{title}", f"  {'group':26s} {'correct trusted':>18s} {'aliased trusted':>18s} "
            f"{'non-overlap trusted':>20s} {'wrong trusted':>18s}"]
    for g, row in fig.items():
        rows.append(f"  {g:26s} {_fmt(row['correct']):>18s} {_fmt(row['aliased']):>18s} "
                    f"{_fmt(row['non_overlapping']):>20s} {_fmt(row['wrong']):>18s}")
    return rows


def records_radius(records: list[dict]) -> float:
    """The r_nms (metres) the records were collected at (collect writes it per pair; older
    records without it: acceptance.RULE_NMS_RADIUS). Records of several budgets: SystemExit."""
    radii = {float(r.get("nms_radius", acc.RULE_NMS_RADIUS)) for r in records}
    if len(radii) > 1:
        sys.exit(f"error: the validation records mix keypoint budgets (r_nms {sorted(radii)}): "
                 "each budget has its own trust rule; analyse one budget at a time")
    return radii.pop() if radii else acc.RULE_NMS_RADIUS


def analyse(args) -> None:
    """Print (and with ``--markdown`` write) the separation of each statistic, two kinds of
    rule fitted on the calibration set for RANSAC's answer (bounds on a few statistics chosen by
    cross-validation; the guard and a logistic score of all statistics), their cross-validated
    figures, and the validation set's figures of the old rule and both, for ``register``'s and
    ``register --icp``'s answers (per scene kind, sensor and cell for the shipped rule and for
    the fitted form that would replace it, :func:`choose_form`), and the fitted score's
    :func:`tradeoff` on the validation set. The last line is both rules and the chosen form as
    JSON."""
    cal, val = load(args.calibration, args.cache_dir), load(args.validation, args.cache_dir)
    lines = []
    if getattr(args, "viewpoints_only", False):
        cal, val = ([r for r in rs if isinstance(r.get("free_space_icp"), dict)]
                    for rs in (cal, val))
        lines.append("pairs with both viewpoints only (free-space statistics known)")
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
    viewpoints = getattr(args, "viewpoints_only", False)
    candidates = RULE_CANDIDATES_VIEWPOINTS if viewpoints else RULE_CANDIDATES
    th, chosen = choose_rule(problem, rc, candidates)
    lines += chosen
    bounds = signed(th)
    lines.append(f"\nbounds fitted on the calibration set: {json.dumps(bounds)}")
    guard = signed(GUARD)
    score = fit_score(problem, guard, candidates)
    lines.append(f"guard {json.dumps(GUARD)} + score fitted on the calibration set: "
                 f"{json.dumps(score.to_dict())}")
    lines += cross_validate(problem, rc, guard, list(th), candidates)
    form, form_lines = choose_form(problem, rc, guard, list(th), candidates)
    lines += form_lines
    fitted = "guard + score" if form == "score" else "bounds"
    budget = acc.calibrated_radius(records_radius(val))
    shipped_rule = acc.TRUST_RULES[budget][1 if viewpoints else 0]
    shipped_name = (f"shipped at r_nms {budget:g} m (acceptance.TRUST_RULES[{budget:g}]"
                    f"{'[1], with viewpoints' if viewpoints else '[0]'})")
    if isinstance(shipped_rule, acc.ScoredRule):
        def shipped_ok(st, r=shipped_rule):
            return score_accepted(st, signed(r.guard), r.score)
    else:
        def shipped_ok(st, r=shipped_rule):
            return accepted(st, signed(r))
    rules = {"old rule (inlier_excess >= 16)": lambda st: accepted(st, guard),
             "bounds": lambda st: accepted(st, th),
             shipped_name: shipped_ok,
             "guard + score": lambda st: score_accepted(st, guard, score)}
    lines += table("calibration set, pooled", {k: figures(f(sc), lc, rc)["all"]
                                               for k, f in rules.items()})
    for mode in ("ransac", "icp"):
        sv, lv, rv = labelled(val, mode)
        answer = "register's answer (RANSAC)" if mode == "ransac" else "register --icp's answer"
        lines.append(f"\n===== validation set, {answer} =====")
        lines += table("pooled", {k: figures(f(sv), lv, rv)["all"] for k, f in rules.items()})
        # the shipped rule and the form fitted here that would replace it (choose_form)
        for name in (shipped_name, fitted):
            ok = rules[name](sv)
            for title, key in (("per scene kind", lambda r: r["scene"]),
                               ("per sensor", lambda r: r["sensor"]),
                               ("per cell", lambda r: r["cell"])):
                lines += table(f"{name}, {title}", figures(ok, lv, rv, key))
        if mode == "ransac":
            lines += tradeoff(Problem(sv, lv, rv), guard, score)
    text = "\n".join(lines)
    print(text)
    if args.markdown:
        with open(args.markdown, "w") as fh:
            fh.write("```\n" + text + "\n```\n")
    print(json.dumps({"form": form, "bounds": bounds, "guard": GUARD, "score": score.to_dict()}))
