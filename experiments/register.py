"""Register two point clouds with 3DFeat-Net keypoints + descriptors and RANSAC.

Prints keypoints per cloud, putative matches, RANSAC inliers and iterations, the 4x4 transform
that maps the source cloud into the target's frame, and the time of each stage.

Examples:

  # No files needed: a built-in synthetic pair (seeded), with its error against the ground truth
  python -m experiments.register --demo

  # The real Oxford example pair (float32 .bin, 6 columns x y z nx ny nz)
  python -m experiments.register \\
      --src ../shared/data/3dfeatnet_example/oxford_456.bin \\
      --tgt ../shared/data/3dfeatnet_example/oxford_270.bin \\
      --output result.json --viz registration.png

  # Raw KITTI velodyne scans (4 columns), other weights, ICP refinement, features saved
  python -m experiments.register --src a.bin --tgt b.bin --cols 4 \\
      --checkpoint workdir/ --icp --save_features features/

  # Other formats (.npy, .ply, .pcd, .csv/.xyz/.txt) are read by extension
  python -m experiments.register --src a.ply --tgt b.pcd --max_keypoints 512 --nms_radius 0.3

Exit status: 0 on success, 2 with a one-line message for bad input or when registration fails
(too few keypoints, no RANSAC model).
"""
from __future__ import annotations

import json
import time
import warnings
from pathlib import Path

from absl import flags, logging

from experiments._cli import define_model_flags, run_main

FLAGS = flags.FLAGS
flags.DEFINE_string("src", None, "Source point cloud (mapped into the target's frame).")
flags.DEFINE_string("tgt", None, "Target point cloud.")
flags.DEFINE_integer("cols", None, "Columns of a float32 .bin file (3, 4 or 6; default 6).")
define_model_flags()
flags.DEFINE_float("ransac_threshold", 1.0, "RANSAC inlier threshold, metres.")
flags.DEFINE_integer("ransac_max_iterations", 10_000, "RANSAC iteration cap.")
flags.DEFINE_integer("seed", 0, "Seed of RANSAC (and of the demo pair).")
flags.DEFINE_integer("num_points", 0, "Randomly downsample each cloud to this many points "
                     "(0: use all points).")
flags.DEFINE_string("output", None, "Write the result as JSON to this file.")
flags.DEFINE_string("save_features", None, "Write each cloud's keypoints and descriptors to this "
                    "folder as float32 .bin rows 'x y z f_1 .. f_d'.")
flags.DEFINE_bool("icp", False, "Refine with Open3D point-to-plane ICP.")
flags.DEFINE_float("icp_distance", 1.0, "ICP max correspondence distance, metres.")
flags.DEFINE_string("viz", None, "Draw both clouds aligned (top and side view) with inlier and "
                    "outlier matches into this image (.png).")
flags.DEFINE_bool("demo", False, "Register a built-in synthetic pair and print the error "
                  "against its ground truth (no files needed).")


def _fmt_matrix(T) -> str:
    return "\n".join("    [" + "  ".join(f"{v:+11.5f}" for v in row) + " ]" for row in T)


def main(argv):
    if len(argv) > 1:
        raise flags.Error(f"unexpected arguments: {argv[1:]}")
    warnings.filterwarnings("default")
    logging.set_verbosity(logging.WARNING)   # no INFO lines of JAX backend probing
    import numpy as np

    from featnet_jax.errors import RegistrationError, UserError
    from featnet_jax.evaluation import protocol
    from featnet_jax.evaluation.metrics import json_safe

    if FLAGS.demo:
        if FLAGS.src or FLAGS.tgt:
            raise UserError("--demo registers a built-in pair; do not pass --src/--tgt with it")
    elif not FLAGS.src or not FLAGS.tgt:
        raise UserError("pass --src and --tgt (point cloud files), or --demo")

    t0 = time.perf_counter()
    variables, config, weights_name = protocol.load_model(FLAGS.checkpoint)
    config = protocol.inference_config(config, FLAGS.nms_radius, FLAGS.beta, FLAGS.max_keypoints,
                                      FLAGS.matmul_dtype)
    ransac_config = protocol.ransac_config(FLAGS.ransac_threshold, FLAGS.ransac_max_iterations)
    t_load = time.perf_counter() - t0

    T_gt = None
    if FLAGS.demo:
        src, tgt, T_gt, demo_source = protocol.demo_pair(FLAGS.seed)
        src_name, tgt_name = f"demo source ({demo_source})", f"demo target ({demo_source})"
    else:
        src = protocol.load_cloud(FLAGS.src, FLAGS.cols, config.min_points)
        tgt = protocol.load_cloud(FLAGS.tgt, FLAGS.cols, config.min_points)
        src_name, tgt_name = FLAGS.src, FLAGS.tgt
    if FLAGS.num_points:
        rng = np.random.default_rng(FLAGS.seed)
        src = src[rng.permutation(len(src))[:FLAGS.num_points]]
        tgt = tgt[rng.permutation(len(tgt))[:FLAGS.num_points]]

    res = protocol.register_clouds(src, tgt, variables, config, ransac_config, seed=FLAGS.seed,
                                   icp=FLAGS.icp, icp_distance=FLAGS.icp_distance)
    res["weights"] = weights_name
    res["timing_s"]["load_weights"] = t_load
    res["src"], res["tgt"] = src_name, tgt_name
    if T_gt is not None:
        from featnet_jax.geometry import rre_deg, rte
        res["ground_truth"] = T_gt.tolist()
        res["rte_m"] = rte(np.asarray(res["transform"]), T_gt)
        res["rre_deg"] = rre_deg(np.asarray(res["transform"]), T_gt)

    _print_summary(res, src, tgt)
    if FLAGS.save_features:
        paths = protocol.save_features(FLAGS.save_features, res.pop("_features"),
                                       [src_name if not FLAGS.demo else "demo_src.bin",
                                        tgt_name if not FLAGS.demo else "demo_tgt.bin"])
        res["features_files"] = paths
        print("features written: " + ", ".join(paths))
    res.pop("_features", None)
    matches = res.pop("_matches")
    if FLAGS.viz:
        from featnet_jax.evaluation.plots import plot_registration
        plot_registration(src, tgt, np.asarray(res["transform"]), FLAGS.viz, matches[0],
                          matches[1], matches[2], title=f"{Path(src_name).name} -> "
                          f"{Path(tgt_name).name}: {res['num_inliers']} inliers")
        print(f"picture written: {FLAGS.viz}")
    if FLAGS.output:
        Path(FLAGS.output).parent.mkdir(parents=True, exist_ok=True)
        with open(FLAGS.output, "w") as fh:
            json.dump(json_safe(res), fh, indent=2)
        print(f"result written: {FLAGS.output}")
    if not res["success"]:
        raise RegistrationError(res["failure"])
    if "rte_m" in res and not (res["rte_m"] < 2.0 and res["rre_deg"] < 5.0):
        raise RegistrationError(f"the demo pair was registered wrongly (RTE {res['rte_m']:.2f} m, "
                                f"RRE {res['rre_deg']:.2f} deg; weights: {res['weights']})")
    return 0


def _print_summary(res, src, tgt) -> None:
    t = res["timing_s"]
    print(f"3DFeat-Net registration (weights: {res['weights']})")
    print(f"  source {res['src']}: {len(src)} points -> {res['keypoints_src']} keypoints "
          f"({t['features_src']:.2f} s, includes JIT compilation)")
    print(f"  target {res['tgt']}: {len(tgt)} points -> {res['keypoints_tgt']} keypoints "
          f"({t['features_tgt']:.2f} s)")
    print(f"  putative matches (nearest descriptor): {res['putative_matches']}")
    print(f"  RANSAC: {res['num_inliers']} inliers, {res['ransac_iterations']} iterations "
          f"({t['ransac']:.2f} s, threshold {res['ransac_threshold']} m)")
    if "icp" in res:
        i = res["icp"]
        print(f"  ICP (point-to-plane): fitness {i['fitness']:.3f}, inlier RMSE "
              f"{i['inlier_rmse']:.3f} m ({t['icp']:.2f} s)")
    print("  transform (source -> target frame):")
    print(_fmt_matrix(res["transform"]))
    if "rte_m" in res:
        ok = res["rte_m"] < 2.0 and res["rre_deg"] < 5.0
        print(f"  error vs ground truth: RTE {res['rte_m']:.3f} m, RRE {res['rre_deg']:.3f} deg "
              f"({'success' if ok else 'FAILED'}: RTE < 2 m and RRE < 5 deg)")
    print(f"  total {sum(t.values()):.2f} s (weights {t['load_weights']:.2f} s)")


if __name__ == "__main__":
    run_main(main)
