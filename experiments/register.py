"""Register two point clouds with 3DFeat-Net keypoints + descriptors and RANSAC.

Each cloud is first prepared as the training clouds were (paper Sec. 5.1): optional range crop
(--max_range), VoxelGrid 0.2 m (--voxel_size; 0 turns it off), a seeded random subset of at most
16,384 points (--num_points), in a local frame (an origin subtracted in float64, so that
georeferenced clouds keep their precision). Prints each step's point counts, keypoints per cloud,
putative matches, RANSAC inliers and iterations, whether the result is trusted (a rule calibrated
on data, featnet_jax/acceptance.py), the 4x4 transform that maps the source cloud into the
target's frame (float64, the files' own frames), and the time of each stage.

Examples:

  # No files needed: a built-in synthetic pair (seeded), with its error against the ground truth
  python -m experiments.register --demo

  # The demo pair written as files (demo_pair/src.npy, tgt.npy, ground_truth.json), then
  # registered from the files, with a JSON result and a picture
  python -m experiments.register --demo --save_pair demo_pair
  python -m experiments.register --src demo_pair/src.npy --tgt demo_pair/tgt.npy \\
      --output result.json --viz registration.png

  # ICP's answer when it fits the dense clouds better, features saved; other preparation
  python -m experiments.register --src demo_pair/src.npy --tgt demo_pair/tgt.npy --icp \\
      --save_features features/ --voxel_size 0 --num_points 0

  # For scripts: the error against a known transform (--gt), an initial guess (--init: only
  # matches within --init_radius metres of it), the source cloud aligned into the target's
  # frame, and the transform as a plain 4x4 text matrix (result_transform.txt beside the JSON;
  # --transform_out FILE without JSON): numpy.loadtxt("result_transform.txt")
  python -m experiments.register --src demo_pair/src.npy --tgt demo_pair/tgt.npy \\
      --gt demo_pair/ground_truth.json --init demo_pair/ground_truth.json --init_radius 5 \\
      --save_aligned aligned.ply --output result.json

Your own clouds: raw Lidar scans (KITTI velodyne .bin: x y z reflectance), .npy, .ply, .pcd,
.csv/.xyz/.txt and the other formats of featnet_jax.io are read by extension (--cols for a .bin
whose column count is ambiguous), e.g. --src scan_a.bin --tgt scan_b.bin. The real Oxford
example pair of the original 3DFeat-Net (oxford_270.bin, oxford_456.bin, 6 columns) is in the
example_data/ folder of its repository.

Transform files (--gt, --init): a plain text 4x4 matrix (4 rows of 4 numbers, whitespace or
commas), 3 rows of 4, one line of 12 or 16 numbers (a KITTI pose line), or JSON with a
"transform" key (ground_truth.json of --save_pair, a --output result), mapping the source
file's points into the target file's frame.

Exit status: 0 on success; 2 with a one-line message for bad input (files, flags); 3 when
registration fails or is not trusted (too few keypoints, no RANSAC model, or evidence below the
calibrated rule: e.g. clouds that do not overlap, or a --init guess that no match agrees with),
and with --gt also when the answer is outside the success bounds (RTE < 2 m, RRE < 5 deg); the
reason is printed and, with --output, written as "failure_reason" beside "success": false. The
outputs (--output, its transform file, --transform_out, --save_aligned) are written either way.
"""
from __future__ import annotations

import json
import sys
import time
import warnings
from pathlib import Path

import numpy as np

from absl import flags, logging

from experiments._cli import define_model_flags, inference_config_from_flags, run_main
from experiments._preparation import (define_preparation_flags, describe_preparation,
                                      describe_steps, levelling_note, local_origin_note,
                                      preparation_from_flags)
from featnet_jax.config import ransac_config
from featnet_jax.errors import UserError
from featnet_jax.evaluation.metrics import SUCCESS_RRE, SUCCESS_RTE, is_success, json_safe
from featnet_jax.geometry import rre_deg, rte
from featnet_jax.io import WRITE_EXTENSIONS, read_transform, save_features, write_point_cloud
from featnet_jax.pipeline import INIT_RADIUS, register
from featnet_jax.preparation import load_points
from featnet_jax.pretrained import load_model
from featnet_jax.refinement import ICP_MAX_DISTANCE
from featnet_jax.registration import NULL_PERMUTATIONS

FLAGS = flags.FLAGS
flags.DEFINE_string("src", None, "Source point cloud (mapped into the target's frame).")
flags.DEFINE_string("tgt", None, "Target point cloud.")
flags.DEFINE_integer("cols", None, "Columns of a float32 .bin file (3, 4 or 6; default: "
                     "inferred from its size and data).")
define_model_flags()
flags.DEFINE_float("ransac_threshold", 1.0, "RANSAC inlier threshold, metres.")
flags.DEFINE_integer("ransac_max_iterations", 10_000, "RANSAC iteration cap.")
flags.DEFINE_integer("seed", 0, "Seed of RANSAC (and of the demo pair).")
define_preparation_flags()
flags.DEFINE_string("gravity_tgt", None, "The target cloud's gravity vector gx,gy,gz in its own "
                    "frame, when it differs from --gravity (e.g. two hand-held scans).")
flags.DEFINE_string("output", None, "Write the result as JSON to this file, and its 4x4 "
                    "transform as a plain text matrix beside it (result.json -> "
                    "result_transform.txt; numpy.loadtxt reads it).")
flags.DEFINE_string("transform_out", None, "Write the 4x4 source -> target transform to this "
                    "file as a plain text matrix (4 rows, full float64 precision), with or "
                    "without --output.")
flags.DEFINE_string("gt", None, "A known source -> target transform (a 4x4 / 3x4 text matrix, "
                    "12 or 16 numbers on a line, or JSON with a \"transform\" key such as "
                    "--save_pair's ground_truth.json): print the answer's RTE (m) and RRE (deg) "
                    "against it and whether they are within the success bounds (RTE < 2 m, "
                    "RRE < 5 deg; outside them: exit status 3).")
flags.DEFINE_string("init", None, "An initial guess of the source -> target transform (the "
                    "formats of --gt): RANSAC then uses only the putative matches whose target "
                    "keypoint lies within --init_radius of the source keypoint mapped by it "
                    "(ICP starts from RANSAC's estimate on them); the trust rule judges the "
                    "result as without it.")
flags.DEFINE_float("init_radius", INIT_RADIUS, "With --init: the radius, metres, within which a "
                   "putative match must agree with the guess.")
flags.DEFINE_string("save_aligned", None, "Write the source cloud as read (all its points) "
                    "mapped by the answer's transform into the target's frame, by extension: "
                    f"{', '.join(WRITE_EXTENSIONS)} (.ply/.npy/text float64; .pcd/.bin "
                    "float32, .bin as 3 columns).")
flags.DEFINE_string("save_features", None, "Write each cloud's keypoints and descriptors to this "
                    "folder as float32 .bin rows 'x y z f_1 .. f_d'.")
flags.DEFINE_bool("icp", False, "Answer with the point-to-plane ICP of the dense clouds from "
                  "RANSAC's estimate when it fits them at least as well (the trust check runs "
                  "that ICP either way; the trust rule judges the answer kept).")
flags.DEFINE_float("icp_distance", ICP_MAX_DISTANCE, "ICP max correspondence distance, metres.")
flags.DEFINE_string("viz", None, "Draw both clouds aligned (top and side view) with inlier and "
                    "outlier matches into this image (.png).")
flags.DEFINE_bool("demo", False, "Register a built-in synthetic pair and print the error "
                  "against its ground truth (no files needed).")
flags.DEFINE_string("save_pair", None, "With --demo: also write the pair to this folder "
                    "(src.npy, tgt.npy: (N, 3) float32 metres; ground_truth.json: 4x4 src -> "
                    "tgt), to try --src/--tgt on.")

#: Exit status of a registration that failed or is not trusted (bad input is 2).
REGISTRATION_FAILED_STATUS = 3


def _fmt_matrix(T) -> str:
    return "\n".join("    [" + "  ".join(f"{v:+11.5f}" for v in row) + " ]" for row in T)


def main(argv):
    if len(argv) > 1:
        raise flags.Error(f"unexpected arguments: {argv[1:]}")
    warnings.filterwarnings("default")
    logging.set_verbosity(logging.WARNING)   # no INFO lines of JAX backend probing
    if FLAGS.demo:
        if FLAGS.src or FLAGS.tgt:
            raise UserError("--demo registers a built-in pair; do not pass --src/--tgt with it")
    elif not FLAGS.src or not FLAGS.tgt:
        raise UserError("pass --src and --tgt (point cloud files), or --demo")
    if FLAGS.save_pair and not FLAGS.demo:
        raise UserError("--save_pair writes the demo pair: pass it with --demo")
    if FLAGS.gt and FLAGS.demo:
        raise UserError("--demo has its own ground truth: do not pass --gt with it")
    if FLAGS["init_radius"].present and not FLAGS.init:
        raise UserError("--init_radius applies to an initial guess: pass --init FILE with it")
    if not FLAGS.init_radius > 0:
        raise UserError(f"--init_radius must be > 0 metres, got {FLAGS.init_radius}")
    if FLAGS.save_aligned and Path(FLAGS.save_aligned).suffix.lower() not in WRITE_EXTENSIONS:
        raise UserError(f"--save_aligned {FLAGS.save_aligned}: unknown point cloud extension "
                        f"'{Path(FLAGS.save_aligned).suffix or '(none)'}'; supported: "
                        f"{', '.join(WRITE_EXTENSIONS)}")
    T_gt = read_transform(FLAGS.gt) if FLAGS.gt else None
    T_init = read_transform(FLAGS.init) if FLAGS.init else None
    preparation = preparation_from_flags()
    preparation_tgt = preparation_from_flags("gravity_tgt")

    t0 = time.perf_counter()
    variables, config, weights_name = load_model(FLAGS.checkpoint, FLAGS.weights)
    config = inference_config_from_flags(config)
    rcfg = ransac_config(FLAGS.ransac_threshold, FLAGS.ransac_max_iterations)
    t_load = time.perf_counter() - t0

    if FLAGS.demo:
        # lazy: the simulator (world building, Open3D ray casting) is imported only for --demo
        from featnet_jax.sim import demo
        t0 = time.perf_counter()
        src, tgt, T_gt = demo.demo_pair(FLAGS.seed)
        t_pair = {"demo_pair": time.perf_counter() - t0}   # the simulator's work, a stage
        src_name = f"demo source ({demo.DESCRIPTION})"
        tgt_name = f"demo target ({demo.DESCRIPTION})"
        if FLAGS.save_pair:
            _save_pair(Path(FLAGS.save_pair), src, tgt, T_gt)
    else:
        t0 = time.perf_counter()
        src = load_points(FLAGS.src, FLAGS.cols, config.min_points)
        tgt = load_points(FLAGS.tgt, FLAGS.cols, config.min_points)
        t_pair = {"read_clouds": time.perf_counter() - t0}
        src_name, tgt_name = FLAGS.src, FLAGS.tgt

    result = register(src, tgt, variables, config, rcfg, seed=FLAGS.seed, icp=FLAGS.icp,
                      icp_distance=FLAGS.icp_distance, preparation=preparation,
                      preparation_tgt=preparation_tgt, init=T_init,
                      init_radius=FLAGS.init_radius)
    res = result.to_dict()
    res["weights"] = weights_name
    res["timing_s"]["load_weights"] = t_load
    res["timing_s"].update(t_pair)
    res["src"], res["tgt"] = src_name, tgt_name
    res["compilation"] = {k: c.to_dict() for k, c in result.compilation.items()}
    if "init" in res:
        res["init"]["file"] = FLAGS.init
    if T_gt is not None:       # the demo's own ground truth, or --gt FILE
        res["ground_truth"] = T_gt.tolist()
        if FLAGS.gt:
            res["ground_truth_file"] = FLAGS.gt
        res["rte_m"] = rte(result.transform, T_gt)
        res["rre_deg"] = rre_deg(result.transform, T_gt)
        res["within_success_bounds"] = is_success(res["rte_m"], res["rre_deg"])
        if res["success"] and not res["within_success_bounds"]:
            pair = "the demo pair" if FLAGS.demo else f"the pair (against --gt {FLAGS.gt})"
            res["success"] = False
            res["failure_reason"] = (f"{pair} was registered wrongly (RTE "
                                     f"{res['rte_m']:.2f} m, RRE {res['rre_deg']:.2f} deg; "
                                     f"weights: {res['weights']})")

    _print_summary(res, result, preparation)
    if FLAGS.save_features:
        # keypoints back in each file's own frame (float32 rows, as the original's files)
        feats = [f._replace(keypoints=c.to_caller(f.keypoints).astype(np.float32))
                 for f, c in ((result.features_src, result.src),
                              (result.features_tgt, result.tgt))]
        paths = save_features(FLAGS.save_features, feats,
                              [src_name if not FLAGS.demo else "demo_src.bin",
                               tgt_name if not FLAGS.demo else "demo_tgt.bin"])
        res["features_files"] = paths
        print("features written: " + ", ".join(paths))
    if FLAGS.viz:
        # lazy: matplotlib is imported only when a picture is asked for
        from featnet_jax.evaluation.plots import plot_registration
        m = result.matches
        plot_registration(result.points_src, result.points_tgt, result.transform_local,
                          FLAGS.viz, m.src, m.tgt, m.inliers, title=f"{Path(src_name).name} -> "
                          f"{Path(tgt_name).name}: {res['num_inliers']} inliers")
        print(f"picture written: {FLAGS.viz}")
    if FLAGS.save_aligned:
        T = np.asarray(result.transform, np.float64)
        write_point_cloud(FLAGS.save_aligned, np.asarray(src, np.float64) @ T[:3, :3].T + T[:3, 3])
        res["aligned_file"] = FLAGS.save_aligned
        print(f"aligned source written: {FLAGS.save_aligned} ({len(src)} points, target frame)")
    transform_files = [f for f in (FLAGS.transform_out,
                                   FLAGS.output and transform_file_of(FLAGS.output)) if f]
    for path in dict.fromkeys(transform_files):
        _write_transform(path, result.transform)
        print(f"transform written: {path}")
    if FLAGS.output:
        res["transform_file"] = transform_file_of(FLAGS.output)
        Path(FLAGS.output).parent.mkdir(parents=True, exist_ok=True)
        with open(FLAGS.output, "w") as fh:
            json.dump(json_safe(res), fh, indent=2)
        print(f"result written: {FLAGS.output}")
    if not res["success"]:
        print(f"registration failed: {res['failure_reason']}", file=sys.stderr)
        sys.exit(REGISTRATION_FAILED_STATUS)
    return 0


def transform_file_of(output: str) -> str:
    """The plain-text transform written beside ``--output``: ``result.json`` ->
    ``result_transform.txt`` (same folder)."""
    p = Path(output)
    return str(p.with_name(f"{p.stem}_transform.txt"))


def _write_transform(path: str, T) -> None:
    """``T (4, 4)`` as 4 rows of 4 numbers, full float64 precision (``numpy.loadtxt`` gives it
    back exactly; ``--gt`` / ``--init`` read it)."""
    Path(path).parent.mkdir(parents=True, exist_ok=True)
    np.savetxt(path, np.asarray(T, np.float64), fmt="%.17g")


def _save_pair(folder: Path, src, tgt, T_gt) -> None:
    """The demo pair as files: ``src.npy``, ``tgt.npy`` and ``ground_truth.json`` (not a
    point cloud extension: the folder is a folder of two clouds for ``extract``)."""
    folder.mkdir(parents=True, exist_ok=True)
    np.save(folder / "src.npy", np.asarray(src, np.float32))
    np.save(folder / "tgt.npy", np.asarray(tgt, np.float32))
    with open(folder / "ground_truth.json", "w") as fh:
        json.dump({"transform": np.asarray(T_gt).tolist(),
                   "maps": "src.npy's points into tgt.npy's frame"}, fh, indent=2)
    print(f"demo pair written: {folder}/src.npy, tgt.npy, ground_truth.json")


def _stage_time(result, stage: str) -> str:
    """``"9.12 s, includes JIT compilation"``: a stage's seconds, with what XLA did in it when
    it compiled or read compiled programs from the persistent cache
    (featnet_jax/compilation_cache.py)."""
    c = result.compilation.get(stage)
    note = c.note() if c is not None else ""
    return f"{result.timing_s[stage]:.2f} s" + (f", {note}" if note else "")


def _print_summary(res, result, preparation) -> None:
    t = res["timing_s"]
    print(f"3DFeat-Net registration (weights: {res['weights']})")
    print(f"  preparation ({t['prepare']:.2f} s): {describe_preparation(preparation)}")
    for side, cloud in (("source", result.src), ("target", result.tgt)):
        print(f"    {side} {res['src' if side == 'source' else 'tgt']}: "
              f"{describe_steps(cloud.steps)}{local_origin_note(cloud)}"
              f"{levelling_note(cloud)}")
    print(f"  source: {res['keypoints_src']} keypoints ({_stage_time(result, 'features_src')}); "
          f"target: {res['keypoints_tgt']} keypoints ({_stage_time(result, 'features_tgt')})")
    print(f"  putative matches (nearest descriptor): {res['putative_matches']}")
    if "init" in res:
        g = res["init"]
        print(f"    initial guess {g['file']}: {g['matches_kept']} of {g['matches_total']} "
              f"matches within {g['radius_m']:g} m of it kept for RANSAC")
    print(f"  RANSAC: {res['num_inliers']} inliers ({res['inlier_ratio']:.1%}), "
          f"{res['ransac_iterations']} iterations"
          f"{' (the cap)' if res['ransac_hit_cap'] else ''} ({t['ransac']:.2f} s, threshold "
          f"{res['ransac_threshold']} m)")
    print(f"  chance consensus (the same RANSAC on the matches randomly re-paired, "
          f"{NULL_PERMUTATIONS} times): {res['null_inliers']} inliers ({t['null']:.2f} s); "
          f"inlier excess {res['inlier_excess']}")
    if "trust" in res:
        c = res["trust"]["checks"]
        fs = c.get("free_space_icp")
        free = (f"; free space: {fs:.1%} of the points lie where the other sensor saw through"
                if fs is not None else
                "; free space not checked (a viewpoint unknown: --viewpoint)")
        spent = t["distinct_mode"] + t["dense_check"] + t.get("free_space", 0.0)
        print(f"  checks ({spent:.2f} s): best distinct RANSAC "
              f"answer {c['second_inliers']} inliers; inlier spread {c['inlier_spread']:.1f} m; "
              f"ICP of the dense clouds from RANSAC's estimate moved it {c['icp_shift_m']:.2f} m, "
              f"{c['icp_shift_deg']:.2f} deg, fitness {c['fitness_ransac']:.3f} -> "
              f"{c['fitness_icp']:.3f}{free}")
    if "icp" in res:
        print(f"  ICP (point-to-plane): {res['icp']['reason']}")
    print(f"  result: {'trusted' if res['success'] else 'NOT trusted: ' + res['failure_reason']}")
    print("  transform (source -> target frame):")
    print(_fmt_matrix(res["transform"]))
    if "rte_m" in res:
        ok = is_success(res["rte_m"], res["rre_deg"])
        print(f"  error vs ground truth: RTE {res['rte_m']:.3f} m, RRE {res['rre_deg']:.3f} deg "
              f"({'success' if ok else 'FAILED'}: RTE < {SUCCESS_RTE:g} m and RRE < "
              f"{SUCCESS_RRE:g} deg)")
    pair = (f", demo pair {t['demo_pair']:.2f} s" if "demo_pair" in t
            else f", reading {t['read_clouds']:.2f} s")
    print(f"  total {sum(t.values()):.2f} s (weights {t['load_weights']:.2f} s{pair})")


if __name__ == "__main__":
    run_main(main)
