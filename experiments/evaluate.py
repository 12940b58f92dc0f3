"""Evaluate registration (paper Table 2, Fig. 4) or descriptor matching (Table 1).

Registration on a test_models/ layout: per pair, each cloud is randomly rotated about z and
downsampled to 16,384 points (seeded); keypoints + descriptors by each method; nearest-descriptor
matching and RANSAC (the same code for every method); RTE, RRE, success (RTE < 2 m and
RRE < 5 deg), RANSAC iterations and the precision of keypoint matches (Fig. 4).
Methods: ours, rs_ours (random sampling + our descriptor), rscs_ours (random sphere cover set +
our descriptor), iss_ours (Open3D ISS + our descriptor), iss_fpfh (ISS + FPFH).

Writes OUT/results.json, OUT/results.md, OUT/pairs.csv, OUT/precision.png, OUT/settings.json.
With --task=descriptors: OUT/descriptors.json, OUT/descriptors.md, OUT/roc.png (FPR at 95 %
recall of our descriptor and FPFH on clusters/, r = 2 m for both).

Examples:

  # Synthetic test set made by the simulator
  python -m experiments.make_synthetic --preset=tiny --out=data/tiny
  python -m experiments.evaluate --dataset=synthetic --data_dir=data/tiny --output_dir=out/eval

  # Oxford RobotCar test set (the original's test_models/ layout), two methods, 100 pairs
  python -m experiments.evaluate --dataset=oxford --data_dir=/data/oxford \\
      --output_dir=out/oxford --methods=ours,iss_fpfh --max_pairs=100

  # The real Oxford example pair, 30 random-yaw trials
  python -m experiments.evaluate --dataset=example \\
      --data_dir=../shared/data/3dfeatnet_example --output_dir=out/example --trials=30

  # KITTI (layout written by experiments.prepare_kitti)
  python -m experiments.evaluate --dataset=kitti --data_dir=data/kitti_test --output_dir=out/kitti

  # Descriptor matching on clusters/ (FPR@95, ROC)
  python -m experiments.evaluate --task=descriptors --dataset=synthetic --data_dir=data/tiny \\
      --output_dir=out/desc
"""
from __future__ import annotations

import json
import os
import time
import warnings

from absl import flags, logging

from experiments._cli import define_model_flags, run_main

FLAGS = flags.FLAGS
flags.DEFINE_enum("task", "registration", ["registration", "descriptors"],
                  "registration (Table 2 / Fig. 4) or descriptors (Table 1, clusters/).")
flags.DEFINE_string("dataset", "oxford", "oxford | synthetic | kitti | generic | example (the "
                    "real Oxford example pair in data/3dfeatnet_example).")
flags.DEFINE_string("data_dir", None, "Dataset folder.")
flags.DEFINE_string("output_dir", None, "Folder for results.json, results.md, pairs.csv, "
                    "precision.png.")
flags.DEFINE_string("methods", "ours,rs_ours,rscs_ours,iss_ours,iss_fpfh",
                    "Comma-separated methods (registration), or ours,fpfh (descriptors).")
flags.DEFINE_integer("max_pairs", None, "Evaluate only the first N pairs.")
flags.DEFINE_integer("trials", None, "Random rotation/downsampling trials per pair (default 1; "
                     "30 for --dataset=example).")
flags.DEFINE_integer("seed", 0, "Seed of the whole evaluation.")
flags.DEFINE_integer("num_points", 16384, "Points per cloud after random downsampling.")
flags.DEFINE_bool("rotate", True, "Rotate each cloud by a random yaw (the paper's protocol).")
define_model_flags()
flags.DEFINE_float("ransac_threshold", 1.0, "RANSAC inlier threshold, metres.")
flags.DEFINE_integer("ransac_max_iterations", 10_000, "RANSAC iteration cap.")
flags.DEFINE_bool("progress", True, "Show a progress bar.")


def _methods(valid):
    from featnet_jax.errors import UserError
    ms = [m.strip() for m in FLAGS.methods.split(",") if m.strip()]
    bad = [m for m in ms if m not in valid]
    if not ms or bad:
        raise UserError(f"--methods: unknown {bad or '(none given)'}; choose from "
                        f"{', '.join(valid)}")
    return list(dict.fromkeys(ms))


def main(argv):
    if len(argv) > 1:
        raise flags.Error(f"unexpected arguments: {argv[1:]}")
    warnings.filterwarnings("default")
    logging.set_verbosity(logging.WARNING)   # no INFO lines of JAX backend probing
    from featnet_jax.errors import UserError
    from featnet_jax.evaluation import metrics, plots, protocol
    from featnet_jax.evaluation.baselines import METHOD_NAMES, METHODS, NEEDS_MODEL

    if not FLAGS.data_dir or not FLAGS.output_dir:
        raise UserError("pass --data_dir (dataset folder) and --output_dir (results folder)")
    if FLAGS.max_pairs is not None and FLAGS.max_pairs < 1:
        raise UserError("--max_pairs must be >= 1")
    dataset = protocol.get_eval_dataset(FLAGS.dataset, FLAGS.data_dir)
    os.makedirs(FLAGS.output_dir, exist_ok=True)
    out = lambda name: os.path.join(FLAGS.output_dir, name)  # noqa: E731

    if FLAGS.task == "descriptors":
        methods = _methods(["ours", "fpfh"])
        variables, config, wname = (protocol.load_model(FLAGS.checkpoint) if "ours" in methods
                                    else (None, protocol.FeatNetConfig(), None))
        res = protocol.evaluate_descriptors(dataset, variables, config, methods,
                                            FLAGS.max_pairs, FLAGS.progress)
        names = {"ours": "3DFeat-Net (ours)", "fpfh": "FPFH"}
        summary = {m: {k: r[k] for k in ("fpr95", "num_pairs", "num_matching")}
                   for m, r in res.items()}
        with open(out("descriptors.json"), "w") as fh:
            json.dump(metrics.json_safe({**summary, "_settings": {"weights": wname, "radius_m": 2.0,
                                                "dataset": FLAGS.dataset,
                                                "data_dir": FLAGS.data_dir}}), fh, indent=2)
        lines = ["# Descriptor matching (paper Table 1)", "",
                 "| Descriptor | FPR @ 95 % recall | Pairs (matching) |", "|---|---|---|"]
        lines += [f"| {names[m]} | {100 * r['fpr95']:.2f} % | {r['num_pairs']} "
                  f"({r['num_matching']}) |" for m, r in summary.items()]
        lines += ["", "Cluster radius r = 2 m for both; descriptors at the cluster centre; "
                  "Euclidean distances.", ""]
        with open(out("descriptors.md"), "w") as fh:
            fh.write("\n".join(lines))
        plots.plot_roc({names[m]: metrics.roc_curve(r["distances"], r["labels"])
                        for m, r in res.items()}, out("roc.png"),
                       {names[m]: r["fpr95"] for m, r in res.items()})
        print("\n".join(lines))
        print(f"written: {out('descriptors.json')}, {out('descriptors.md')}, {out('roc.png')}")
        return 0

    methods = _methods(list(METHODS))
    trials = FLAGS.trials if FLAGS.trials is not None else (30 if FLAGS.dataset == "example" else 1)
    if trials < 1:
        raise UserError("--trials must be >= 1")
    if any(m in NEEDS_MODEL for m in methods):
        variables, config, wname = protocol.load_model(FLAGS.checkpoint)
    else:
        variables, config, wname = None, protocol.FeatNetConfig(), None
    config = protocol.inference_config(config, FLAGS.nms_radius, FLAGS.beta, FLAGS.max_keypoints,
                                      FLAGS.matmul_dtype)
    rcfg = protocol.ransac_config(FLAGS.ransac_threshold, FLAGS.ransac_max_iterations)
    settings = protocol.EvalSettings(num_points=FLAGS.num_points, rotate=FLAGS.rotate,
                                     trials=trials, seed=FLAGS.seed)
    t0 = time.perf_counter()
    results = protocol.evaluate_registration(dataset, methods, variables, config, rcfg, settings,
                                             FLAGS.max_pairs, pairs_csv=out("pairs.csv"),
                                             progress=FLAGS.progress)
    wall = time.perf_counter() - t0
    with open(out("results.json"), "w") as fh:
        json.dump(metrics.json_safe(results), fh, indent=2)
    setting_dict = {"dataset": FLAGS.dataset, "data_dir": FLAGS.data_dir, "methods": methods,
                    "weights": wname, "trials": trials, "seed": FLAGS.seed,
                    "max_pairs": FLAGS.max_pairs, "num_points": FLAGS.num_points,
                    "rotate": FLAGS.rotate, "nms_radius": config.nms_radius, "beta": config.beta,
                    "matmul_dtype": config.matmul_dtype,
                    "max_keypoints": config.max_keypoints, "ransac_threshold": rcfg.threshold,
                    "ransac_max_iterations": rcfg.max_iterations, "wall_s": wall,
                    "rre_definition": metrics.RRE_DEFINITION}
    with open(out("settings.json"), "w") as fh:
        json.dump(metrics.json_safe(setting_dict), fh, indent=2)
    n = next(iter(results.values()))["num_pairs"]
    title = (f"Registration on {FLAGS.dataset} ({n // trials} pairs"
             + (f" x {trials} random-yaw trials" if trials > 1 else "") + ")")
    md = metrics.results_markdown(results, title, METHOD_NAMES)
    md += (f"\nWeights: {wname or 'not used'}. Seed {FLAGS.seed}; clouds randomly rotated about z: "
           f"{FLAGS.rotate}, downsampled to {FLAGS.num_points} points; M = "
           f"{config.max_keypoints}, r_nms = {config.nms_radius} m, beta = {config.beta}; "
           f"RANSAC threshold {rcfg.threshold} m, cap {rcfg.max_iterations}.\n")
    with open(out("results.md"), "w") as fh:
        fh.write(md)
    thr = next(iter(results.values()))["thresholds"]
    plots.plot_precision_curves(thr, {METHOD_NAMES[m]: r["precision_curve"]
                                      for m, r in results.items()}, out("precision.png"),
                                title=f"Keypoint match precision ({FLAGS.dataset})")
    print(md)
    files = ("results.json", "results.md", "pairs.csv", "precision.png")
    print(f"written: {', '.join(out(f) for f in files)} ({wall:.1f} s)")
    return 0


if __name__ == "__main__":
    run_main(main)
