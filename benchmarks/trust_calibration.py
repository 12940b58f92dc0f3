"""Calibration of the trust rule (featnet_jax/acceptance.py) across sensors and scenes, with the
dangerous class in it: overlapping pairs registered wrongly (aliasing) beside correct ones and
pairs of different places (issue 26).

    # 1. two per-sensor sets of other world seeds than the test (0) and validation (1) sets
    python -m experiments.make_sensor_tests --out=data/calib_s2 --pairs=12 --seed=2
    python -m experiments.make_sensor_tests --out=data/calib_s3 --pairs=12 --seed=3
    # 2. every pair's evidence (features cached per cloud; resumable), then the rule
    python benchmarks/trust_calibration.py collect --data_dir data/calib_s2 --out C/s2.jsonl \\
        --cache_dir C/features [--weights NAME] [--detector_stride 2 --detector_nsample 32]
    python benchmarks/trust_calibration.py collect --data_dir data/calib_s3 --out C/s3.jsonl ...
    python benchmarks/trust_calibration.py analyse --calibration C/s2.jsonl \\
        --validation C/s3.jsonl [--markdown docs/trust_table.md] [--viewpoints_only]

A set made by ``make_sensor_tests`` carries ``test_models/viewpoints.txt``; then every pair
whose two clouds have a viewpoint also records the free-space check (featnet_jax/free_space.py)
of RANSAC's, ICP's and the distinct mode's transforms, and ``analyse --viewpoints_only`` fits
and reports the rule for such pairs (``acceptance.TRUST_RULE_VIEWPOINTS``). ``--cache_tag``
reuses the features cached for the same clouds under another folder name.

Pairs of one set (every cell ``<sensor>/<scene>`` of make_sensor_tests, clouds already turned
by a random yaw each):

- ``overlap``: the cell's ground-truth pairs (cloud ``2i + 1`` registered into ``2i``); each is
  ``correct`` (RTE < 2 m and RRE < 5 deg, paper Sec. 5.3) or ``wrong`` (overlapping but
  registered wrongly: aliasing of repeated columns, racks, bays, facades, trunks);
- ``same_scene``: two clouds of the cell from different pairs (different layouts: the same
  scene kind and sensor, another place), ``--same_scene`` per cell;
- ``cross_scene``: a cloud of the cell and one of a cell of another scene kind,
  ``--cross_scene`` per cell.

Each pair runs as ``register`` runs it (featnet_jax.pipeline.register's stages: the default
preparation, the weights' features, RANSAC with ``PRNGKey(0)``, the chance consensus, and the
checks of featnet_jax.verification); one JSON line per pair. ``analyse`` fits the rule of
featnet_jax.acceptance (thresholds of its statistics) on the calibration set and reports the
validation set per class, scene kind, sensor and cell, for RANSAC's answer and for the answer
``register --icp`` gives.
"""
from __future__ import annotations

import argparse
import itertools
import json
import os
import re
import sys
import time
from pathlib import Path

sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))  # the repo

import jax  # noqa: E402
import numpy as np  # noqa: E402

from featnet_jax.config import RansacConfig, inference_config  # noqa: E402
from featnet_jax.datasets.oxford import read_groundtruths  # noqa: E402
from featnet_jax.evaluation.metrics import is_success  # noqa: E402
from featnet_jax.features import Features  # noqa: E402
from featnet_jax.free_space import free_space_check  # noqa: E402
from featnet_jax.geometry import rre_deg, rte  # noqa: E402
from featnet_jax.pipeline import estimate, extract_features  # noqa: E402
from featnet_jax.preparation import PREPARATION_REVISION  # noqa: E402
from featnet_jax.preparation import Preparation, load_points, prepare  # noqa: E402
from featnet_jax.pretrained import available_weights, load_model, model_digest  # noqa: E402
from featnet_jax.registration import registration_null  # noqa: E402
from featnet_jax.verification import verify  # noqa: E402


def cells_of(data_dir: str) -> list[str]:
    """``<sensor>/<scene>`` of every finished cell under ``data_dir`` (sorted)."""
    root = Path(data_dir)
    return sorted(str(p.parent.relative_to(root)) for p in root.glob("*/*/COMPLETE"))


def _stable(text: str) -> int:
    import zlib
    return zlib.crc32(text.encode())


class CloudCache:
    """Prepared points and features of each cloud, computed once (``cache_dir`` keeps them)."""

    def __init__(self, data_dir, cache_dir, variables, config, tag):
        self.data_dir, self.cache_dir = Path(data_dir), Path(cache_dir) / tag
        self.variables, self.config = variables, config
        self.memory: dict = {}
        self.seconds = 0.0

    def get(self, cell: str, idx: int) -> tuple[np.ndarray, Features]:
        k = (cell, idx)
        if k in self.memory:
            return self.memory[k]
        f = self.cache_dir / cell / f"{idx}.npz"
        if f.is_file():
            d = dict(np.load(f))
            pts = d.pop("points")
            out = (pts, Features(**d))
        else:
            t0 = time.perf_counter()
            raw = load_points(str(self.data_dir / cell / "test_models" / f"{idx}.bin"), 6)
            cloud = prepare(raw, np.random.default_rng([_stable(cell), idx]), Preparation())
            feats = extract_features(self.variables, cloud.points, self.config)
            self.seconds += time.perf_counter() - t0
            f.parent.mkdir(parents=True, exist_ok=True)
            tmp = f.with_suffix(".tmp.npz")
            np.savez(tmp, points=cloud.points, **feats._asdict())
            os.replace(tmp, f)
            out = (cloud.points, feats)
        if len(self.memory) > 64:
            self.memory.pop(next(iter(self.memory)))
        self.memory[k] = out
        return out


def read_viewpoints(path: str) -> dict[int, np.ndarray]:
    """``test_models/viewpoints.txt`` (``idx x y z`` per line) as ``{idx: (3,)}``; ``{}`` when
    the file is absent (push-broom cells, sets made before it was written)."""
    if not os.path.isfile(path):
        return {}
    out = {}
    for n, line in enumerate(Path(path).read_text().split("\n"), 1):
        if line.strip():
            try:
                i, x, y, z = line.split()
                out[int(i)] = np.array([float(x), float(y), float(z)])
            except ValueError:
                sys.exit(f"error: {path}:{n}: expected 'idx x y z', got {line.strip()!r}")
    return out


def pair_record(cache: CloudCache, src: tuple[str, int], tgt: tuple[str, int],
                T_gt: np.ndarray | None, rcfg: RansacConfig,
                viewpoints: dict | None = None) -> dict:
    """Everything ``register`` would decide ``src`` -> ``tgt`` by, and the truth.
    ``viewpoints``: ``{(cell, idx): (3,)}`` sensor positions; with both of the pair's, the
    free-space check of RANSAC's, ICP's and the distinct mode's transforms is recorded."""
    p_src, f_src = cache.get(*src)
    p_tgt, f_tgt = cache.get(*tgt)
    key = jax.random.PRNGKey(0)
    t0 = time.perf_counter()
    res = estimate(f_src, f_tgt, rcfg, key)
    t1 = time.perf_counter()
    null = int(registration_null(f_src, f_tgt, res, key, rcfg))
    t2 = time.perf_counter()
    T_r = np.asarray(res.transform, np.float64)
    v = verify(f_src, f_tgt, np.asarray(res.tgt_idx), T_r, p_src, p_tgt, key, rcfg)
    rec = {"src": list(src), "tgt": list(tgt), "num_inliers": int(res.num_inliers),
           "num_matches": int(res.num_matches), "iterations": int(res.iterations),
           "ransac_success": bool(res.success), "null_inliers": null,
           "keypoints_src": int(f_src.num_valid), "keypoints_tgt": int(f_tgt.num_valid),
           "points_src": int(len(p_src)), "points_tgt": int(len(p_tgt)),
           "second_shift_m": rte(v.second_transform, T_r),
           "second_shift_deg": rre_deg(v.second_transform, T_r),
           **{k: val for k, val in v._asdict().items()
              if k not in ("second_transform", "icp_transform", "timing_s", "free_space_icp",
                           "free_space_second")},
           "timing_s": {"ransac": t1 - t0, "null": t2 - t1, **v.timing_s},
           "transform_ransac": T_r.tolist(), "transform_icp": v.icp_transform.tolist(),
           "transform_second": np.asarray(v.second_transform).tolist()}
    vs, vt = (viewpoints or {}).get(tuple(src)), (viewpoints or {}).get(tuple(tgt))
    if vs is not None and vt is not None:
        t3 = time.perf_counter()
        for name, T in (("ransac", T_r), ("icp", v.icp_transform), ("second", v.second_transform)):
            fs = free_space_check(p_src, vs, p_tgt, vt, T)
            rec[f"free_space_{name}"] = fs._asdict()
        rec["timing_s"]["free_space"] = (time.perf_counter() - t3) / 3
    if T_gt is not None:
        rec.update(rte_ransac=rte(T_r, T_gt), rre_ransac=rre_deg(T_r, T_gt),
                   rte_icp=rte(v.icp_transform, T_gt), rre_icp=rre_deg(v.icp_transform, T_gt))
        rec["correct_ransac"] = bool(res.success) and is_success(rec["rte_ransac"],
                                                                 rec["rre_ransac"])
        rec["correct_icp"] = bool(res.success) and is_success(rec["rte_icp"], rec["rre_icp"])
    return rec


def collect(args) -> None:
    variables, config, wname = load_model(args.checkpoint, args.weights)
    config = inference_config(config, nms_radius=args.nms_radius,
                              max_keypoints=args.max_keypoints,
                              detector_nsample=args.detector_nsample,
                              detector_stride=args.detector_stride)
    rcfg = RansacConfig()
    # the weights' name in the cache's folder name: a checkpoint's own path, so that its
    # features never mix with the shipped weights' of the same clouds
    model_tag = args.weights or (re.sub(r"[^A-Za-z0-9]+", "-", str(args.checkpoint)).strip("-")
                                 if args.checkpoint else "default")
    tag = f"{args.cache_tag or Path(args.data_dir).name}_{model_tag}_s" \
          f"{config.detector_stride}n{config.detector_nsample}"
    if args.max_keypoints is not None or args.nms_radius is not None:
        tag += f"_m{config.max_keypoints}r{config.nms_radius:g}"
    # and the network itself (parameters and full config), so that weights of one name changed
    # since (e.g. another ball radius in the default's config) never reuse stale features
    tag += f"_{model_digest(variables, config)}_p{PREPARATION_REVISION}"
    cache = CloudCache(args.data_dir, args.cache_dir, variables, config, tag)
    cells = cells_of(args.data_dir)
    if not cells:
        sys.exit(f"error: {args.data_dir}: no finished cell (make_sensor_tests writes them)")
    gts = {c: read_groundtruths(os.path.join(args.data_dir, c, "test_models",
                                             "groundtruths.txt")) for c in cells}
    viewpoints = {(c, i): v for c in cells for i, v in read_viewpoints(
        os.path.join(args.data_dir, c, "test_models", "viewpoints.txt")).items()}
    rng = np.random.default_rng(args.seed)
    jobs = []   # (class, src, tgt, T_gt)
    for c in cells:
        pairs = gts[c]
        jobs += [("overlap", (c, i2), (c, i1), T) for i1, i2, T in pairs]
        n = len(pairs)
        combos = [(a, b) for a, b in itertools.permutations(range(n), 2)]
        for k in rng.permutation(len(combos))[:args.same_scene]:
            a, b = combos[k]
            jobs.append(("same_scene", (c, 2 * a + int(rng.integers(2))),
                         (c, 2 * b + int(rng.integers(2))), None))
        scene = c.split("/")[1]
        others = [o for o in cells if o.split("/")[1] != scene]
        for _ in range(args.cross_scene):
            o = others[int(rng.integers(len(others)))]
            a = int(rng.integers(2 * len(gts[c])))
            b = int(rng.integers(2 * len(gts[o])))
            jobs.append(("cross_scene", (c, a), (o, b), None) if rng.integers(2) else
                        ("cross_scene", (o, b), (c, a), None))
    out = Path(args.out)
    done = set()
    if out.is_file():
        for line in out.read_text().splitlines():
            r = json.loads(line)
            done.add((r["class"], tuple(r["src"]), tuple(r["tgt"])))
    out.parent.mkdir(parents=True, exist_ok=True)
    t0 = time.perf_counter()
    # overlapping pairs first per cell, so that features are computed in cell order
    with open(out, "a") as fh:
        for k, (cls, s, t, T) in enumerate(jobs):
            if (cls, s, t) in done:
                continue
            rec = pair_record(cache, s, t, T, rcfg, viewpoints)
            cell = s[0]
            rec.update({"class": cls, "cell": cell, "sensor": cell.split("/")[0],
                        "scene": cell.split("/")[1], "set": Path(args.data_dir).name,
                        "weights": wname, "max_keypoints": config.max_keypoints,
                        "nms_radius": config.nms_radius,
                        "detector_stride": config.detector_stride,
                        "detector_nsample": config.detector_nsample})
            fh.write(json.dumps(rec) + "\n")
            fh.flush()
            if k % 25 == 0:
                print(f"  {k + 1}/{len(jobs)} pairs ({time.perf_counter() - t0:.0f} s, "
                      f"features {cache.seconds:.0f} s)", flush=True)
    print(f"done: {len(jobs)} pairs in {out}")


def main(argv=None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    sub = ap.add_subparsers(dest="command", required=True)
    c = sub.add_parser("collect", help="every pair's evidence, one JSON line per pair")
    c.add_argument("--data_dir", required=True, help="a make_sensor_tests output folder")
    c.add_argument("--out", required=True, help="JSON lines file (appended; resumable)")
    c.add_argument("--cache_dir", required=True, help="prepared clouds and features per cloud")
    c.add_argument("--cache_tag", default=None, help="name of the set in --cache_dir (default: "
                   "--data_dir's folder name): the same clouds regenerated elsewhere reuse it")
    c.add_argument("--checkpoint", default=None)
    c.add_argument("--weights", default=None, help="shipped weights by name: "
                   + ", ".join(available_weights()))
    c.add_argument("--same_scene", type=int, default=24, help="pairs per cell")
    c.add_argument("--cross_scene", type=int, default=24, help="pairs per cell")
    c.add_argument("--seed", type=int, default=0)
    c.add_argument("--max_keypoints", type=int, default=None, help="M (default: the weights')")
    c.add_argument("--nms_radius", type=float, default=None, help="r_nms, m (default: the "
                   "weights')")
    c.add_argument("--detector_stride", type=int, default=None)
    c.add_argument("--detector_nsample", type=int, default=None)
    a = sub.add_parser("analyse", help="fit the rule on one set, report another")
    a.add_argument("--calibration", required=True, nargs="+")
    a.add_argument("--validation", required=True, nargs="+")
    a.add_argument("--markdown", default=None)
    a.add_argument("--viewpoints_only", action="store_true", help="only pairs whose two "
                   "clouds have viewpoints (the free-space statistics known)")
    a.add_argument("--cache_dir", default=None, help="collect's --cache_dir (records made "
                   "before keypoint_spread was recorded get it from there)")
    args = ap.parse_args(argv)
    if args.command == "collect":
        collect(args)
    else:
        from benchmarks.trust_analysis import analyse   # noqa: E402
        analyse(args)


if __name__ == "__main__":
    main()
