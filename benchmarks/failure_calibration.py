"""Calibration of the registration failure rule (featnet_jax/acceptance.py) on a synthetic
dataset: overlapping test pairs against pairs of different places.

    python benchmarks/failure_calibration.py --data_dir /work/data/synth \\
        [--non_overlapping 400] [--clouds 0] [--checkpoint WEIGHTS | --weights NAME] \\
        [--cache_dir DIR] [--seed 0] [--detector_stride K --detector_nsample S]

Overlapping pairs: ``test_models/groundtruths.txt`` (registered idx2 -> idx1, as the test
protocol). Non-overlapping pairs: random pairs of the same test clouds whose centres (the simulator's
records ``.units/test_*.npz``, world coordinates with the worlds 10 km apart) are more than
``--min_distance`` (100 m) apart. Every cloud is prepared as ``register`` prepares it
(featnet_jax.preparation.prepare, default Preparation) and its features are computed once
(``--cache_dir`` keeps them between runs); every pair runs the default RANSAC with
``PRNGKey(seed)``. No extra yaw per pair: each test cloud already carries its own random yaw.

Every pair also gets its chance consensus (featnet_jax.registration.registration_null: the same
RANSAC on the same matches with the target side randomly re-paired, 3 times, keyed by the
pair's RANSAC key), as ``register`` computes it.

A registration is correct when RTE < 2 m and RRE < 5 deg (paper Sec. 5.3). For each candidate
statistic (featnet_jax.acceptance.STATISTICS) prints the curve threshold vs false-accept rate
(accepted non-overlapping pairs) vs true-accept rate (accepted correctly registered overlapping
pairs): every distinct value near the target (false accept <= 5 %, true accept >= 90 %), a
coarse grid elsewhere. Then the chosen threshold of each statistic: the smallest that accepts no
non-overlapping pair if it keeps >= 99 % of the correct ones, else, among the thresholds with a
false accept rate <= 1 %, the one keeping most correct pairs (then said plainly when that is
below 99 %). Of the statistics: those meeting both targets first, then most correct pairs kept,
then the fewest false accepts, then the first of STATISTICS. The last line is one JSON object.
"""
from __future__ import annotations

import argparse
import glob
import json
import os
import sys
import time
from typing import NamedTuple

sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))  # the repo

import jax  # noqa: E402
import numpy as np  # noqa: E402

from featnet_jax.acceptance import STATISTICS, Evidence  # noqa: E402
from featnet_jax.config import RansacConfig, inference_config  # noqa: E402
from featnet_jax.datasets.oxford import read_groundtruths  # noqa: E402
from featnet_jax.evaluation.metrics import SUCCESS_RRE, SUCCESS_RTE, is_success  # noqa: E402
from featnet_jax.features import Features  # noqa: E402
from featnet_jax.geometry import rre_deg, rte  # noqa: E402
from featnet_jax.pipeline import estimate, extract_features  # noqa: E402
from featnet_jax.preparation import Preparation, load_points, prepare  # noqa: E402
from featnet_jax.pretrained import available_weights, load_model  # noqa: E402
from featnet_jax.registration import registration_null  # noqa: E402

#: Most false accepts (fraction of non-overlapping pairs) and fewest true accepts (fraction of
#: correctly registered overlapping pairs) of an acceptable rule (issue 18).
MAX_FALSE_ACCEPT = 0.01
MIN_TRUE_ACCEPT = 0.99
#: The printed curve lists every distinct threshold in this region (near the targets).
NEAR_FALSE_ACCEPT, NEAR_TRUE_ACCEPT = 0.05, 0.90
#: Rows of the coarse curve outside that region.
COARSE_ROWS = 12


def cloud_centres(data_dir: str) -> dict[int, np.ndarray]:
    """Test cloud index -> its centre in world coordinates (the simulator's records)."""
    files = sorted(glob.glob(os.path.join(data_dir, ".units", "test_*.npz")))
    if not files:
        sys.exit(f"error: {data_dir}/.units/test_*.npz: no simulator records of the test "
                 "clouds' centres (a dataset made by experiments.make_synthetic is needed)")
    out = {}
    for f in files:
        d = np.load(f)
        out.update({int(i): np.asarray(c, np.float64) for i, c in zip(d["idx"], d["centres"])})
    return out


def features_of(idx: int, args, variables, config) -> Features:
    """Features of test cloud ``idx``, from ``--cache_dir`` when computed before."""
    cache = args.cache_dir and os.path.join(args.cache_dir, f"{idx}.npz")
    if cache and os.path.isfile(cache):
        return Features(**dict(np.load(cache)))
    pts = load_points(os.path.join(args.data_dir, "test_models", f"{idx}.bin"), 6)
    cloud = prepare(pts, np.random.default_rng([args.seed, idx]), Preparation())
    f = extract_features(variables, cloud.points, config)
    if cache:
        os.makedirs(args.cache_dir, exist_ok=True)
        np.savez(cache, **f._asdict())
    return f


class Point(NamedTuple):
    """One threshold of a statistic's curve: accept when ``statistic >= threshold``."""

    threshold: float
    false_accept: float
    true_accept: float
    false_accepted: int
    true_accepted: int


def curve(values_pos: np.ndarray, values_neg: np.ndarray) -> list[Point]:
    """Every distinct value of the correct (``values_pos``) and non-overlapping (``values_neg``)
    pairs as a threshold, ascending, and one above them all (accepts nothing)."""
    cands = np.unique(np.concatenate([values_pos, values_neg]))
    cands = np.append(cands, cands[-1] + 1.0)
    return [Point(float(t), float(np.mean(values_neg >= t)), float(np.mean(values_pos >= t)),
                  int(np.sum(values_neg >= t)), int(np.sum(values_pos >= t))) for t in cands]


def choose(points: list[Point]) -> Point:
    """The chosen threshold of one statistic's curve (see the module docstring): the smallest
    with no false accept if it keeps >= MIN_TRUE_ACCEPT, else the one with the highest true
    accept among those with false accept <= MAX_FALSE_ACCEPT (ties: fewer false accepts, then
    the smaller threshold). Always a point: the last one accepts nothing."""
    zero = [p for p in points if p.false_accept == 0.0]
    if zero[0].true_accept >= MIN_TRUE_ACCEPT:
        return zero[0]
    ok = [p for p in points if p.false_accept <= MAX_FALSE_ACCEPT]
    return max(ok, key=lambda p: (p.true_accept, -p.false_accept, -p.threshold))


def meets(p: Point) -> bool:
    """Both targets of issue 18 hold at ``p``."""
    return p.false_accept <= MAX_FALSE_ACCEPT and p.true_accept >= MIN_TRUE_ACCEPT


def print_curve(points: list[Point], values_wrong: np.ndarray) -> None:
    """The curve: every point near the targets, a coarse grid elsewhere."""
    step = max(1, len(points) // COARSE_ROWS)
    print(f"  {'threshold':>10} {'false accept':>16} {'true accept':>16} {'wrong kept':>10}")
    for k, p in enumerate(points):
        near = p.false_accept <= NEAR_FALSE_ACCEPT and p.true_accept >= NEAR_TRUE_ACCEPT
        if near or k % step == 0 or k == len(points) - 1:
            print(f"  {p.threshold:10.4g} {p.false_accept:7.2%} ({p.false_accepted:3d}) "
                  f"{p.true_accept:7.2%} ({p.true_accepted:3d}) "
                  f"{int(np.sum(values_wrong >= p.threshold)):10d}{'' if near else '  ...'}")


def main(argv=None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--data_dir", required=True, help="synthetic dataset (make_synthetic)")
    ap.add_argument("--checkpoint", default=None, help="weights (default: the shipped ones)")
    ap.add_argument("--weights", default=None, help="shipped weights by name, instead of "
                    "--checkpoint: " + ", ".join(available_weights()))
    ap.add_argument("--non_overlapping", type=int, default=400, help="pairs of different places")
    ap.add_argument("--min_distance", type=float, default=100.0,
                    help="centres farther apart than this (m) do not overlap")
    ap.add_argument("--clouds", type=int, default=0, help="use only the pairs among the first "
                    "this many test clouds (by index; 0: all), to bound the cost")
    ap.add_argument("--cache_dir", default=None, help="keep each cloud's features here")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--detector_stride", type=int, default=None,
                    help="FeatNetConfig.detector_stride (default: the weights' config)")
    ap.add_argument("--detector_nsample", type=int, default=None,
                    help="FeatNetConfig.detector_nsample (default: the weights' config)")
    args = ap.parse_args(argv)

    variables, config, wname = load_model(args.checkpoint, args.weights)
    config = inference_config(config, detector_nsample=args.detector_nsample,
                              detector_stride=args.detector_stride)
    rcfg = RansacConfig()
    gts = read_groundtruths(os.path.join(args.data_dir, "test_models", "groundtruths.txt"))
    if args.clouds:
        gts = [(i1, i2, T) for i1, i2, T in gts if max(i1, i2) < args.clouds]
    centres = cloud_centres(args.data_dir)
    ids = sorted({i for i1, i2, _ in gts for i in (i1, i2)})   # features of these only
    rng = np.random.default_rng(args.seed)
    neg = set()
    while len(neg) < args.non_overlapping:
        a, b = (int(i) for i in rng.choice(ids, 2, replace=False))
        if np.linalg.norm(centres[a] - centres[b]) > args.min_distance:
            neg.add((a, b))
    neg = sorted(neg)
    t0 = time.perf_counter()
    feats = {}
    needed = sorted({i for i1, i2, _ in gts for i in (i1, i2)} | {i for p in neg for i in p})
    for k, i in enumerate(needed):
        feats[i] = features_of(i, args, variables, config)
        if k % 20 == 0:
            print(f"  features {k + 1}/{len(needed)} ({time.perf_counter() - t0:.0f} s)",
                  flush=True)
    t_feat = time.perf_counter() - t0

    t_null = [0.0]

    def evidence(src, tgt):
        key = jax.random.PRNGKey(args.seed)
        r = estimate(feats[src], feats[tgt], rcfg, key)
        t = time.perf_counter()
        null = int(registration_null(feats[src], feats[tgt], r, key, rcfg))
        t_null[0] += time.perf_counter() - t
        return r, Evidence(int(r.num_inliers), int(r.num_matches), int(r.iterations),
                           rcfg.max_iterations, null)

    t0 = time.perf_counter()
    pos, correct = [], []
    for i1, i2, T in gts:
        r, ev = evidence(i2, i1)
        T_est = np.asarray(r.transform, np.float64)
        pos.append(ev)
        correct.append(bool(r.success) and is_success(rte(T_est, T), rre_deg(T_est, T)))
    negs = [evidence(a, b)[1] for a, b in neg]
    t_ransac = time.perf_counter() - t0
    correct = np.asarray(correct)
    print(f"weights: {wname}; {len(pos)} overlapping pairs ({int(correct.sum())} registered "
          f"correctly: RTE < {SUCCESS_RTE:g} m, RRE < {SUCCESS_RRE:g} deg), {len(negs)} "
          f"non-overlapping pairs (centres > {args.min_distance:g} m apart); features "
          f"{t_feat:.0f} s, RANSAC {t_ransac - t_null[0]:.0f} s, chance consensus {t_null[0]:.0f} s "
          f"({1e3 * t_null[0] / (len(pos) + len(negs)):.0f} ms per pair, JIT included)")
    figures = {"overlapping": len(pos), "correct": int(correct.sum()),
               "non_overlapping": len(negs), "statistics": {}}
    chosen = {}
    for name in STATISTICS:
        vp = np.array([e.statistic(name) for e, c in zip(pos, correct) if c])
        vw = np.array([e.statistic(name) for e, c in zip(pos, correct) if not c])
        vn = np.array([e.statistic(name) for e in negs])
        print(f"\n{name}: correct pairs min {vp.min():.4g} median {np.median(vp):.4g}; "
              f"non-overlapping max {vn.max():.4g} median {np.median(vn):.4g}")
        points = curve(vp, vn)
        print_curve(points, vw)
        p = chosen[name] = choose(points)
        figures["statistics"][name] = {**p._asdict(), "meets_targets": meets(p),
                                       "wrong_kept": int(np.sum(vw >= p.threshold)),
                                       "correct_min": float(vp.min()),
                                       "non_overlapping_max": float(vn.max())}
        print(f"  chosen: {name} >= {p.threshold:.4g}: false accept {p.false_accept:.2%} "
              f"({p.false_accepted}/{len(vn)}), true accept {p.true_accept:.2%} "
              f"({p.true_accepted}/{len(vp)})" + ("" if meets(p) else
              f"; the true accept target ({MIN_TRUE_ACCEPT:.0%}) is NOT met"))
    best = max(STATISTICS, key=lambda n: (meets(chosen[n]), chosen[n].true_accept,
                                          -chosen[n].false_accept, -STATISTICS.index(n)))
    p = chosen[best]
    figures["chosen"] = best
    print(f"\nchosen rule: {best} >= {p.threshold:.4g}: false accept {p.false_accept:.2%} "
          f"({p.false_accepted}/{len(negs)}), true accept {p.true_accept:.2%} "
          f"({p.true_accepted}/{int(correct.sum())}); " + (
              "both targets met" if meets(p) else
              f"the targets (false accept <= {MAX_FALSE_ACCEPT:.0%}, true accept >= "
              f"{MIN_TRUE_ACCEPT:.0%}) are NOT both met: this is the best trade-off"))
    print(json.dumps(figures))


if __name__ == "__main__":
    main()
