"""Keypoint budgets on the per-sensor synthetic test sets (issue 19): fixed (M, r_nms) against
budgets chosen from the cloud (featnet_jax/keypoint_budget.py), one detector pass per cloud.

    nice -n 10 python benchmarks/keypoint_budget.py --data_root /work/data/sensor_tests \\
        --cells os0_128/corridor,os0_128/indoor_hall,livox_mid40/indoor_hall,\\
vlp16/parking_garage,hdl64e/parking_garage,vlp16/street,terrestrial/forest_path,\\
os1_64/campus_square --max_pairs 5 [--skip_pairs 5] --cache_dir /tmp/keypoint_budget_cache \\
        --detector_stride 2 --detector_nsample 32

Every pair is prepared as ``experiments.evaluate`` prepares it (featnet_jax.evaluation.protocol:
seeded random yaw and downsampling to 16,384 points, trial 0, seed ``--seed``). Each cloud's
detector pass (featnet_jax.inference.keypoint_candidates: attention, orientation and ball of
every candidate) runs once; the candidates kept by NMS at the smallest radius looked at
(MIN_NMS_RADIUS: NMS at a larger radius keeps a subset of them) and the ``beta`` threshold are
described once (featnet_jax.inference.describe_candidates) and kept in ``--cache_dir``. Each
budget then selects its keypoints as detect_and_describe does (NMS at its r_nms,
``select_keypoints``: ``beta``, the strongest M) from the cache, and the pair is registered and
scored by the protocol's own ``register_and_score`` with the RANSAC key of method ``ours``:
the fixed budget M = 1024, r = 0.5 m gives experiments.evaluate's figures. ``--check`` (default
on) compares the first cloud's cached keypoints at that budget with detect_and_describe.

Budgets: the fixed grid ``--grid_keypoints`` x ``--grid_radii``, and the rules named by
``--rules`` (all three unless told): ``area``, ``spacing``
(featnet_jax.keypoint_budget.keypoint_budget) and ``probability`` (probability_budget at
``--probability_level``). A pair's two clouds each get their own budget;
features of both are padded to the same row count (a power of two, at least the larger M; the
padding rows are masked and change nothing).

Reports success (RTE < 2 m, RRE < 5 deg), mean RANSAC iterations and precision @1 m (pooled)
per cell group (compact indoor: indoor_hall, corridor, parking_garage; outdoor: the rest) and
overall, plus success per cell; the last line is one JSON object.
"""
from __future__ import annotations

import argparse
import json
import os
import sys
import time

sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))  # the repo

import jax  # noqa: E402
import jax.numpy as jnp  # noqa: E402
import numpy as np  # noqa: E402

from featnet_jax.config import RansacConfig, inference_config  # noqa: E402
from featnet_jax.datasets import get_dataset  # noqa: E402
from featnet_jax.evaluation import metrics  # noqa: E402
from featnet_jax.evaluation.protocol import (augmented_ground_truth, iter_trials,  # noqa: E402
                                             method_streams, prepare_cloud, register_and_score)
from featnet_jax.features import Features, to_numpy  # noqa: E402
from featnet_jax.inference import (bucket_size, describe_candidates,  # noqa: E402
                                   detect_and_describe, keypoint_candidates, select_keypoints)
from featnet_jax.keypoint_budget import (MIN_NMS_RADIUS, PROBABILITY_LEVEL,  # noqa: E402
                                         REFERENCE_KEYPOINTS, REFERENCE_NMS_RADIUS, Budget,
                                         keypoint_budget, occupied_area, probability_budget)
from featnet_jax.pretrained import load_model  # noqa: E402
from featnet_jax.suppression import nms  # noqa: E402

#: Scenes of the compact indoor group (issue 19); every other scene is outdoor.
COMPACT_SCENES = ("indoor_hall", "corridor", "parking_garage")
#: The adaptive rules compared with the fixed grid.
RULES = ("area", "spacing", "probability")
#: Candidates described per call (padded to bucket_size: few compiled shapes).
DESCRIBE_CHUNK = 2048
#: Fewest rows of a pair's padded features.
MIN_ROWS = 512


class CloudCache:
    """One cloud's candidates (points, centres, attention) and the descriptors of those kept by
    NMS at MIN_NMS_RADIUS and beta (a :func:`compute_cloud` entry)."""

    def __init__(self, data: dict):
        self.points = data["points"]
        self.centres = data["centres"]
        self.attention = data["attention"]
        self.rows = data["rows"]                 # described candidate rows, ascending
        self.descriptors = data["descriptors"]   # (K, d)
        self.angles = data["angles"]             # (K,)
        self.cloud = data["cloud"]               # (N, 3) the prepared cloud (area rules)
        self._slot = {int(r): k for k, r in enumerate(self.rows)}
        self._keep: dict[float, np.ndarray] = {}

    def keep(self, radius: float, neighbors: int) -> np.ndarray:
        """NMS at ``radius`` of the candidates (computed once per radius)."""
        if radius not in self._keep:
            self._keep[radius] = np.asarray(nms(jnp.asarray(self.centres),
                                                jnp.asarray(self.attention), radius, neighbors))
        return self._keep[radius]

    def features(self, budget: Budget, beta: float, neighbors: int, rows_out: int) -> Features:
        """NumPy Features of ``budget`` with ``rows_out >= M`` rows (as detect_and_describe)."""
        keep = self.keep(budget.nms_radius, neighbors)
        kp, scores, mask = (np.asarray(x) for x in select_keypoints(
            jnp.asarray(self.attention), jnp.asarray(keep), beta, budget.max_keypoints))
        k = int(mask.sum())
        missing = [int(r) for r in kp[:k] if int(r) not in self._slot]
        if missing:   # NMS at r >= MIN_NMS_RADIUS keeps a subset of the described rows
            raise SystemExit(f"error: {len(missing)} keypoints of {budget} were not described")
        slots = np.array([self._slot[int(r)] for r in kp[:k]], np.int64)
        d = self.descriptors.shape[1]
        out = Features(np.zeros((rows_out, 3), np.float32), np.zeros((rows_out, d), np.float32),
                       np.zeros(rows_out, np.float32), np.zeros(rows_out, np.float32),
                       np.arange(rows_out) < k, np.int32(k))
        out.keypoints[:k] = self.points[kp[:k]]
        out.descriptors[:k] = self.descriptors[slots]
        out.scores[:k] = scores[:k]
        out.orientations[:k] = self.angles[slots]
        return out

    def survivors(self, radius: float, beta: float, neighbors: int) -> np.ndarray:
        """Attention of the candidates kept by NMS at ``radius`` and the beta threshold."""
        a = self.attention
        ok = self.keep(radius, neighbors) & np.isfinite(a) & (a >= beta * np.max(a))
        return a[ok]


def compute_cloud(points: np.ndarray, variables, config) -> dict:
    """The cache entry of one prepared cloud (see the module docstring)."""
    c = keypoint_candidates(variables, points, None, config)
    att = np.asarray(c.attention)
    keep = np.asarray(nms(c.centres, c.attention, MIN_NMS_RADIUS, config.nms_neighbors))
    rows = np.flatnonzero(keep & np.isfinite(att) & (att >= config.beta * np.max(att)))
    ang, desc = [], []
    for s in range(0, len(rows), DESCRIBE_CHUNK):
        part = rows[s:s + DESCRIBE_CHUNK]
        padded = np.concatenate([part, np.full(bucket_size(len(part)) - len(part), part[0])])
        a, d = describe_candidates(variables, c, padded, config)
        ang.append(np.asarray(a)[:len(part)])
        desc.append(np.asarray(d)[:len(part)])
    return {"points": np.asarray(c.points), "centres": np.asarray(c.centres), "attention": att,
            "rows": rows.astype(np.int64), "angles": np.concatenate(ang),
            "descriptors": np.concatenate(desc), "cloud": np.asarray(points, np.float32)}


def check_against_inference(cache: CloudCache, points, variables, config) -> str:
    """Keypoints and descriptors of the reference budget from the cache against
    detect_and_describe; raises when the keypoints differ."""
    ref = to_numpy(detect_and_describe(variables, points, config=config))
    got = cache.features(Budget(config.max_keypoints, config.nms_radius), config.beta,
                         config.nms_neighbors, config.max_keypoints)
    if not (np.array_equal(ref.mask, got.mask) and np.array_equal(ref.keypoints, got.keypoints)):
        raise SystemExit("check failed: the cached selection differs from detect_and_describe")
    return (f"check: {int(ref.num_valid)} keypoints as detect_and_describe, descriptors max "
            f"|diff| {np.abs(ref.descriptors - got.descriptors).max():.2e}")


def budgets_of(args) -> dict[str, object]:
    """Budget name -> ``Budget`` (fixed) or a rule name."""
    out: dict[str, object] = {}
    for m in args.grid_keypoints:
        for r in args.grid_radii:
            out[f"M={m} r={r:g}"] = Budget(m, r)
    for rule in args.rules:
        out[rule] = rule
    return out


def budget_of(spec, cache: CloudCache, args, config) -> Budget:
    if isinstance(spec, Budget):
        return spec
    if spec == "probability":
        return probability_budget(cache.survivors(REFERENCE_NMS_RADIUS, config.beta,
                                                  config.nms_neighbors), args.probability_level)
    return keypoint_budget(cache.cloud, spec)


def pad_rows(m: int) -> int:
    """Row count of a pair's features: the smallest power of two >= max(m, MIN_ROWS)."""
    return max(MIN_ROWS, 1 << (int(m) - 1).bit_length())


def group_of(cell: str) -> str:
    return "compact" if cell.split("/")[-1] in COMPACT_SCENES else "outdoor"


def summarise(records: list[dict]) -> dict:
    agg = metrics.aggregate_registration(records)
    return {"pairs": agg["num_pairs"], "success": agg["success_rate"],
            "iterations": agg["avg_iterations"], "precision_1m": agg["precision_1m"],
            "keypoints": float(np.mean([r["keypoints"] for r in records]))}


def main(argv=None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--data_root", required=True, help="make_sensor_tests output folder")
    ap.add_argument("--cells", required=True, help="comma-separated SENSOR/SCENE cells")
    ap.add_argument("--max_pairs", type=int, default=5)
    ap.add_argument("--skip_pairs", type=int, default=0,
                    help="leave out the first pairs of each cell (a held-out check)")
    ap.add_argument("--cache_dir", default=None, help="keep each cloud's candidates here")
    ap.add_argument("--checkpoint", default=None)
    ap.add_argument("--weights", default=None)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--detector_stride", type=int, default=None)
    ap.add_argument("--detector_nsample", type=int, default=None)
    ap.add_argument("--grid_keypoints", type=lambda s: [int(x) for x in s.split(",")],
                    default=[512, 1024, 2048])
    ap.add_argument("--grid_radii", type=lambda s: [float(x) for x in s.split(",")],
                    default=[0.25, 0.5, 1.0])
    ap.add_argument("--rules", type=lambda s: [x for x in s.split(",") if x],
                    default=list(RULES),
                    help=f"budgets chosen from the cloud, comma-separated from {RULES}; '' for none")
    ap.add_argument("--probability_level", type=float, default=PROBABILITY_LEVEL)
    ap.add_argument("--check", action=argparse.BooleanOptionalAction, default=True)
    args = ap.parse_args(argv)
    if set(args.rules) - set(RULES):
        sys.exit(f"error: --rules: unknown {sorted(set(args.rules) - set(RULES))}; "
                 f"known: {', '.join(RULES)}")
    if min(args.grid_radii) < MIN_NMS_RADIUS:
        sys.exit(f"error: --grid_radii: the cache describes NMS survivors at >= "
                 f"{MIN_NMS_RADIUS} m only")

    variables, config, wname = load_model(args.checkpoint, args.weights)
    config = inference_config(config, detector_nsample=args.detector_nsample,
                              detector_stride=args.detector_stride)
    rcfg = RansacConfig()
    budgets = budgets_of(args)
    settings = json.dumps({"weights": wname, "config": config.to_dict(), "seed": args.seed,
                           "min_nms_radius": MIN_NMS_RADIUS}, sort_keys=True)
    records: dict[str, list[dict]] = {b: [] for b in budgets}
    t0, t_feat, checked = time.perf_counter(), 0.0, not args.check
    areas: dict[str, list[float]] = {}
    for cell in args.cells.split(","):
        dataset = get_dataset("synthetic", os.path.join(args.data_root, cell))
        for p, i1, i2, trial, T in iter_trials(dataset, 1, args.skip_pairs + args.max_pairs):
            if p < args.skip_pairs:
                continue
            rng = np.random.default_rng([args.seed, p, trial])
            c1, R1 = prepare_cloud(dataset.load_test_cloud(i1)[:, :3], rng)
            c2, R2 = prepare_cloud(dataset.load_test_cloud(i2)[:, :3], rng)
            T_aug = augmented_ground_truth(T, R1, R2)
            caches = []
            for which, pts in ((1, c1), (2, c2)):
                path = args.cache_dir and os.path.join(
                    args.cache_dir, f"{cell.replace('/', '_')}_s{args.seed}_p{p}_{which}.npz")
                ts = time.perf_counter()
                data = dict(np.load(path)) if path and os.path.isfile(path) else {}
                if str(data.get("settings", "")) != settings:   # none, or other settings
                    data = {**compute_cloud(pts, variables, config),
                            "settings": np.array(settings)}
                    if path:
                        os.makedirs(args.cache_dir, exist_ok=True)
                        np.savez(path, **data)
                t_feat += time.perf_counter() - ts
                caches.append(CloudCache(data))
                areas.setdefault(cell, []).append(occupied_area(pts))
                if not checked:
                    print(check_against_inference(caches[-1], pts, variables, config), flush=True)
                    checked = True
            _, key = method_streams([args.seed, p, trial], "ours")
            for name, spec in budgets.items():
                b1, b2 = (budget_of(spec, c, args, config) for c in caches)
                rows = pad_rows(max(b1.max_keypoints, b2.max_keypoints))
                f1, f2 = (c.features(b, config.beta, config.nms_neighbors, rows)
                          for c, b in zip(caches, (b1, b2)))
                rec = register_and_score(f1, f2, c2, T_aug, key, rcfg)
                rec.update(cell=cell, pair=p, budget=name, time_per_cloud_s=0.0,
                           keypoints=(rec["keypoints1"] + rec["keypoints2"]) / 2,
                           m=(b1.max_keypoints, b2.max_keypoints),
                           r=(b1.nms_radius, b2.nms_radius))
                records[name].append(rec)
        print(f"  {cell}: {len(records[next(iter(budgets))])} pairs so far "
              f"({time.perf_counter() - t0:.0f} s)", flush=True)

    cells = list(dict.fromkeys(r["cell"] for r in next(iter(records.values()))))
    figures = {"weights": wname, "detector_stride": config.detector_stride,
               "detector_nsample": config.detector_nsample, "cells": cells,
               "max_pairs": args.max_pairs, "skip_pairs": args.skip_pairs, "budgets": {},
               "areas_m2": {c: float(np.median(a)) for c, a in areas.items()}}
    print(f"\nweights {wname}; {len(cells)} cells x {args.max_pairs} pairs (from pair "
          f"{args.skip_pairs}); detector stride "
          f"{config.detector_stride}, nsample {config.detector_nsample}; features {t_feat:.0f} s, "
          f"total {time.perf_counter() - t0:.0f} s")
    print("median occupied area (1 m cells): " + ", ".join(
        f"{c} {figures['areas_m2'][c]:.0f} m^2" for c in cells))
    head = ("| budget | compact: success / iter / prec@1m / kp | outdoor: success / iter / "
            "prec@1m / kp | all: success / iter / prec@1m |")
    print("\n" + head + "\n|---|---|---|---|")
    for name, recs in records.items():
        groups = {g: summarise([r for r in recs if group_of(r["cell"]) == g])
                  for g in ("compact", "outdoor") if any(group_of(r["cell"]) == g for r in recs)}
        groups["all"] = summarise(recs)
        groups["cells"] = {c: summarise([r for r in recs if r["cell"] == c]) for c in cells}
        figures["budgets"][name] = groups
        fmt = lambda s, kp=True: (f"{s['success']:.0%} / {s['iterations']:,.0f} / "  # noqa: E731
                                  f"{s['precision_1m']:.1%}" + (f" / {s['keypoints']:.0f}"
                                                                if kp else ""))
        print(f"| {name} | {fmt(groups['compact']) if 'compact' in groups else '-'} | "
              f"{fmt(groups['outdoor']) if 'outdoor' in groups else '-'} | "
              f"{fmt(groups['all'], False)} |")
    print("\nsuccess per cell (" + ", ".join(cells) + "):")
    for name in records:
        print(f"  {name:>14}: " + " ".join(
            f"{figures['budgets'][name]['cells'][c]['success']:4.0%}" for c in cells))
    print(json.dumps(metrics.json_safe(figures)))


if __name__ == "__main__":
    main()
