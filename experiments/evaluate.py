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

  # The real Oxford example pair (example_data/ of the original 3DFeat-Net repository), 30 trials
  python -m experiments.evaluate --dataset=example \\
      --data_dir=example_data --output_dir=out/example --trials=30

  # The same pair with another keypoint budget, set against the first run trial by trial
  # (McNemar on success, a paired bootstrap of precision @1 m; OUT/compare.json)
  python -m experiments.evaluate --dataset=example --data_dir=example_data \
      --output_dir=out/example_r035 --methods=ours --nms_radius=0.35 --compare=out/example

  # KITTI (layout written by experiments.prepare_kitti)
  python -m experiments.evaluate --dataset=kitti --data_dir=data/kitti_test --output_dir=out/kitti

  # Descriptor matching on clusters/ (FPR@95, ROC)
  python -m experiments.evaluate --task=descriptors --dataset=synthetic --data_dir=data/tiny \\
      --output_dir=out/desc
"""
from __future__ import annotations

import csv
import json
import os
import time
import warnings

from absl import flags, logging

from experiments._cli import (define_model_flags, inference_config_from_flags, parse_methods,
                             run_main)
from featnet_jax.config import FeatNetConfig, ransac_config
from featnet_jax.datasets import get_dataset
from featnet_jax.errors import UserError
from featnet_jax.evaluation import protocol, report, sensor_table
from featnet_jax.evaluation.baselines import METHODS, NEEDS_MODEL
from featnet_jax.pretrained import load_model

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
# the choices are protocol.MATCH_DIRECTIONS, spelt out so that --help does not import JAX
flags.DEFINE_enum("match_direction", "1to2", ["1to2", "2to1"],
                  "1to2 (the original's): each keypoint of cloud 1 (idx1) is matched to its "
                  "nearest descriptor in cloud 2; 2to1: cloud 2's keypoints into cloud 1. The "
                  "estimate compared with the ground truth maps cloud 2 into cloud 1 either way.")
define_model_flags()
flags.DEFINE_float("ransac_threshold", 1.0, "RANSAC inlier threshold, metres.")
flags.DEFINE_integer("ransac_max_iterations", 10_000, "RANSAC iteration cap.")
flags.DEFINE_bool("progress", True, "Show a progress bar.")
flags.DEFINE_string("compare", None, "Output folder of an earlier registration run on the same "
                    "pairs and trials: this run's `ours` is set against its `ours` trial by trial "
                    "(McNemar's exact p on success, a paired-bootstrap 95 % interval of the "
                    "precision @1 m difference), printed and written to OUT/compare.json.")


def _methods(valid):
    return parse_methods(FLAGS.methods, valid, "--methods")


def _read_pairs_csv(path: str) -> list[dict[str, str]]:
    """The rows of an evaluation's ``pairs.csv``; UserError naming the file when unreadable."""
    try:
        with open(path, newline="") as fh:
            return list(csv.DictReader(fh))
    except FileNotFoundError:
        raise UserError(f"--compare: {path}: no such file (an output folder of a registration "
                        "run of experiments.evaluate has one)") from None
    except (OSError, csv.Error, UnicodeDecodeError) as e:
        raise UserError(f"--compare: {path}: not readable as CSV ({e})") from None


def compare_runs(mine_csv: str, other_csv: str, seed: int = 0) -> dict | None:
    """``ours`` of two runs' ``pairs.csv`` set side by side (sensor_table.paired_rows: this
    run A, the other B)."""
    mine, other = _read_pairs_csv(mine_csv), _read_pairs_csv(other_csv)
    try:
        return sensor_table.paired_rows(mine, other, seed=seed)
    except ValueError as e:   # a value of a row that does not parse
        raise UserError(f"--compare: {mine_csv} against {other_csv}: {e}") from None


def compare_line(paired: dict | None, other: str) -> str:
    """One line of :func:`compare_runs`' figures for the terminal."""
    if paired is None:
        return (f"against {other}: no trial of `ours` in both runs (or a pairs.csv without "
                "the columns " + ", ".join(sensor_table.PAIR_KEYS) + ")")
    m, pr = paired["mcnemar"], paired["precision"]
    prec = ("n/a" if None in (pr["difference"], pr["lo"], pr["hi"], pr["p"]) else
            f"{100 * pr['difference']:+.2f} pp [{100 * pr['lo']:+.2f}, {100 * pr['hi']:+.2f}], "
            f"p {pr['p']:.3f}")
    return (f"against {other} ({paired['pairs']} trials): success McNemar p {m['p_value']:.3f} "
            f"({m['a_only']} only here vs {m['b_only']} only there); precision @1 m {prec}")


def main(argv):
    if len(argv) > 1:
        raise flags.Error(f"unexpected arguments: {argv[1:]}")
    warnings.filterwarnings("default")
    logging.set_verbosity(logging.WARNING)   # no INFO lines of JAX backend probing
    if not FLAGS.data_dir or not FLAGS.output_dir:
        raise UserError("pass --data_dir (dataset folder) and --output_dir (results folder)")
    if FLAGS.max_pairs is not None and FLAGS.max_pairs < 1:
        raise UserError("--max_pairs must be >= 1")
    if FLAGS.compare is not None:
        if FLAGS.task != "registration":
            raise UserError("--compare sets two registration runs side by side; not with "
                            "--task=descriptors")
        other_csv = os.path.join(FLAGS.compare, "pairs.csv")
        _read_pairs_csv(other_csv)   # a missing or broken file fails before the evaluation
    dataset = get_dataset(FLAGS.dataset, FLAGS.data_dir)
    os.makedirs(FLAGS.output_dir, exist_ok=True)
    out = lambda name: os.path.join(FLAGS.output_dir, name)  # noqa: E731

    if FLAGS.task == "descriptors":
        methods = _methods(["ours", "fpfh"])
        variables, config, wname = (load_model(FLAGS.checkpoint, FLAGS.weights) if "ours" in methods
                                    else (None, FeatNetConfig(), None))
        res = protocol.evaluate_descriptors(dataset, variables, config, methods,
                                            FLAGS.max_pairs, FLAGS.progress)
        print(report.write_descriptor_report(FLAGS.output_dir, res, wname, FLAGS.dataset,
                                             FLAGS.data_dir))
        print(f"written: {out('descriptors.json')}, {out('descriptors.md')}, {out('roc.png')}")
        return 0

    methods = _methods(list(METHODS))
    trials = FLAGS.trials if FLAGS.trials is not None else (30 if FLAGS.dataset == "example" else 1)
    if trials < 1:
        raise UserError("--trials must be >= 1")
    if any(m in NEEDS_MODEL for m in methods):
        variables, config, wname = load_model(FLAGS.checkpoint, FLAGS.weights)
    else:
        variables, config, wname = None, FeatNetConfig(), None
    config = inference_config_from_flags(config)
    rcfg = ransac_config(FLAGS.ransac_threshold, FLAGS.ransac_max_iterations)
    settings = protocol.EvalSettings(num_points=FLAGS.num_points, rotate=FLAGS.rotate,
                                     trials=trials, seed=FLAGS.seed,
                                     match_direction=FLAGS.match_direction)
    t0 = time.perf_counter()
    results = protocol.evaluate_registration(dataset, methods, variables, config, rcfg, settings,
                                             FLAGS.max_pairs, pairs_csv=out("pairs.csv"),
                                             progress=FLAGS.progress)
    wall = time.perf_counter() - t0
    setting_dict = {**report.registration_settings(FLAGS.dataset, FLAGS.data_dir, methods, wname,
                                                   settings, FLAGS.max_pairs, config, rcfg),
                    "wall_s": wall}
    print(report.write_registration_report(FLAGS.output_dir, results, setting_dict))
    files = ("results.json", "results.md", "pairs.csv", "precision.png")
    print(f"written: {', '.join(out(f) for f in files)} ({wall:.1f} s)")
    if FLAGS.compare is not None:
        paired = compare_runs(out("pairs.csv"), other_csv, FLAGS.seed)
        print(compare_line(paired, FLAGS.compare))
        with open(out("compare.json"), "w") as fh:
            json.dump({"other": FLAGS.compare, "paired": paired}, fh, indent=1)
    return 0


if __name__ == "__main__":
    run_main(main)
