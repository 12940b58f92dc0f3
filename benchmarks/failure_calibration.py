"""Calibration of the registration failure rule (featnet_jax/acceptance.py) on a synthetic
dataset: overlapping test pairs against pairs of different places.

    python benchmarks/failure_calibration.py --data_dir /work/data/synth \\
        [--non_overlapping 400] [--clouds 0] [--checkpoint WEIGHTS] [--cache_dir DIR] \\
        [--seed 0]

Overlapping pairs: ``test_models/groundtruths.txt`` (registered idx2 -> idx1, as the test
protocol). Non-overlapping pairs: random pairs of the same test clouds whose centres (the simulator's
records ``.units/test_*.npz``, world coordinates with the worlds 10 km apart) are more than
``--min_distance`` (100 m) apart. Every cloud is prepared as ``register`` prepares it
(featnet_jax.pipeline.prepare, default Preparation) and its features are computed once
(``--cache_dir`` keeps them between runs); every pair runs the default RANSAC with
``PRNGKey(seed)``. No extra yaw per pair: each test cloud already carries its own random yaw.

A registration is correct when RTE < 2 m and RRE < 5 deg (paper Sec. 5.3). For each candidate
statistic (featnet_jax.acceptance.STATISTICS) prints the curve threshold vs false-accept rate
(accepted non-overlapping pairs) vs true-accept rate (accepted correctly registered overlapping
pairs), then the chosen rule: for each statistic the smallest threshold that accepts no
non-overlapping pair when it keeps >= 99 % of the correct ones (else the smallest with a false
accept rate <= 1 %), and of the statistics the one keeping most correct pairs (ties: the fewest
false accepts, then the first of STATISTICS). The last line is one JSON object.
"""
from __future__ import annotations

import argparse
import glob
import json
import os
import sys
import time

sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))  # the repo

import jax  # noqa: E402
import numpy as np  # noqa: E402

from featnet_jax.acceptance import STATISTICS, Evidence  # noqa: E402
from featnet_jax.config import RansacConfig  # noqa: E402
from featnet_jax.datasets.oxford import read_groundtruths  # noqa: E402
from featnet_jax.evaluation.metrics import SUCCESS_RRE, SUCCESS_RTE, is_success  # noqa: E402
from featnet_jax.features import Features  # noqa: E402
from featnet_jax.geometry import rre_deg, rte  # noqa: E402
from featnet_jax.pipeline import (Preparation, estimate, extract_features, load_points,  # noqa
                                  prepare)
from featnet_jax.pretrained import load_model  # noqa: E402

#: Most false accepts (fraction of non-overlapping pairs) and fewest true accepts (fraction of
#: correctly registered overlapping pairs) of an acceptable rule (issue 18).
MAX_FALSE_ACCEPT = 0.01
MIN_TRUE_ACCEPT = 0.99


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


def choose(values_pos: np.ndarray, values_neg: np.ndarray) -> tuple[float, float, float]:
    """``(threshold, false accept, true accept)`` of one statistic (see the module docstring);
    threshold None when no threshold meets both bounds."""
    cands = np.unique(np.concatenate([values_pos, values_neg, [np.inf]]))
    rows = [(t, float(np.mean(values_neg >= t)), float(np.mean(values_pos >= t))) for t in cands]
    for bound in (0.0, MAX_FALSE_ACCEPT):
        for t, far, tar in rows:
            if far <= bound:
                if tar >= MIN_TRUE_ACCEPT:
                    return t, far, tar
                break
    return None, float("nan"), float("nan")


def main(argv=None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--data_dir", required=True, help="synthetic dataset (make_synthetic)")
    ap.add_argument("--checkpoint", default=None, help="weights (default: the shipped ones)")
    ap.add_argument("--non_overlapping", type=int, default=400, help="pairs of different places")
    ap.add_argument("--min_distance", type=float, default=100.0,
                    help="centres farther apart than this (m) do not overlap")
    ap.add_argument("--clouds", type=int, default=0, help="use only the pairs among the first "
                    "this many test clouds (by index; 0: all), to bound the cost")
    ap.add_argument("--cache_dir", default=None, help="keep each cloud's features here")
    ap.add_argument("--seed", type=int, default=0)
    args = ap.parse_args(argv)

    variables, config, wname = load_model(args.checkpoint)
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

    def evidence(src, tgt):
        r = estimate(feats[src], feats[tgt], rcfg, jax.random.PRNGKey(args.seed))
        return r, Evidence(int(r.num_inliers), int(r.num_matches), int(r.iterations),
                           rcfg.max_iterations)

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
          f"{t_feat:.0f} s, RANSAC {t_ransac:.0f} s")
    figures = {"overlapping": len(pos), "correct": int(correct.sum()),
               "non_overlapping": len(negs), "statistics": {}}
    best = None
    for name in STATISTICS:
        vp = np.array([e.statistic(name) for e, c in zip(pos, correct) if c])
        vw = np.array([e.statistic(name) for e, c in zip(pos, correct) if not c])
        vn = np.array([e.statistic(name) for e in negs])
        print(f"\n{name}: correct pairs min {vp.min():.4g} median {np.median(vp):.4g}; "
              f"non-overlapping max {vn.max():.4g} median {np.median(vn):.4g}")
        print(f"  {'threshold':>10} {'false accept':>16} {'true accept':>16} {'wrong kept':>10}")
        for t in np.unique(np.concatenate([vp, vn]))[:: max(1, len(np.unique(
                np.concatenate([vp, vn]))) // 25)]:
            print(f"  {t:10.4g} {np.mean(vn >= t):7.2%} ({int(np.sum(vn >= t)):3d}) "
                  f"{np.mean(vp >= t):7.2%} ({int(np.sum(vp >= t)):3d}) "
                  f"{int(np.sum(vw >= t)):10d}")
        t, far, tar = choose(vp, vn)
        figures["statistics"][name] = {
            "threshold": t, "false_accept": far, "true_accept": tar,
            "false_accepted": None if t is None else int(np.sum(vn >= t)),
            "true_accepted": None if t is None else int(np.sum(vp >= t)),
            "correct_min": float(vp.min()), "non_overlapping_max": float(vn.max())}
        print(f"  chosen: {name} >= {t}: false accept {far:.2%}, true accept {tar:.2%}")
        if t is not None and (best is None or (tar, -far) > (
                figures["statistics"][best]["true_accept"],
                -figures["statistics"][best]["false_accept"])):
            best = name
    figures["chosen"] = best
    print(f"\nchosen rule: {best} >= {figures['statistics'][best]['threshold'] if best else None}")
    print(json.dumps(figures))


if __name__ == "__main__":
    main()
