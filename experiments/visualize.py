"""Draw the detector's attention of every point as a colour map, with the detected keypoints
(paper Fig. 5: brighter = higher attention; keypoints in red over a height map).

The cloud is prepared as register prepares it (VoxelGrid 0.2 m, at most 16,384 points;
featnet_jax.preparation.prepare) and drawn in its local frame.

Examples:

  # a cloud to try it on: the demo pair written as files
  python -m experiments.register --demo --save_pair demo_pair
  python -m experiments.visualize --cloud demo_pair/tgt.npy --out attention.png
  python -m experiments.visualize --cloud demo_pair/src.npy --out att.png \\
      --max_keypoints 512 --save_attention attention.npy
"""
from __future__ import annotations

import warnings

import numpy as np
from absl import flags, logging

from experiments._cli import define_model_flags, inference_config_from_flags, run_main
from experiments._preparation import (define_preparation_flags, describe_preparation,
                                      describe_steps, levelling_note, local_origin_note,
                                      preparation_from_flags)
from featnet_jax.errors import UserError
from featnet_jax.evaluation.plots import plot_attention
from featnet_jax.features import valid_rows
from featnet_jax.pipeline import extract_features, point_attention
from featnet_jax.preparation import fixed_order, load_points, only_reordered, prepare
from featnet_jax.pretrained import load_model

FLAGS = flags.FLAGS
flags.DEFINE_string("cloud", None, "Point cloud file (.bin .npy .ply .pcd .csv .xyz .txt).")
flags.DEFINE_string("out", "attention.png", "Output image.")
flags.DEFINE_integer("cols", None, "Columns of a float32 .bin file (3, 4 or 6; default: "
                     "inferred from its size and data).")
define_model_flags()
define_preparation_flags()
flags.DEFINE_integer("seed", 0, "Seed of the random subset.")
flags.DEFINE_string("save_attention", None, "Also save the attention of every point (.npy, (N,)): "
                    "in the file's row order when the preparation keeps every point (e.g. "
                    "--voxel_size=0 on a cloud of at most --num_points), else per row of the "
                    "prepared cloud.")


def main(argv):
    if len(argv) > 1:
        raise flags.Error(f"unexpected arguments: {argv[1:]}")
    warnings.filterwarnings("default")
    logging.set_verbosity(logging.WARNING)   # no INFO lines of JAX backend probing
    if not FLAGS.cloud:
        raise UserError("pass --cloud (a point cloud file)")
    variables, config, wname = load_model(FLAGS.checkpoint, FLAGS.weights)
    config = inference_config_from_flags(config)
    preparation = preparation_from_flags()
    cloud = prepare(load_points(FLAGS.cloud, FLAGS.cols, config.min_points),
                    np.random.default_rng(FLAGS.seed), preparation, FLAGS.cloud)
    print(f"preparation ({describe_preparation(preparation)}): {describe_steps(cloud.steps)}"
          f"{local_origin_note(cloud)}{levelling_note(cloud)}")
    points = cloud.points
    attention = point_attention(variables, points, config)
    kp, _ = valid_rows(extract_features(variables, points, config))
    plot_attention(points, attention, FLAGS.out, kp,
                   title=f"{FLAGS.cloud}: attention and {len(kp)} keypoints")
    if FLAGS.save_attention:
        rows = np.asarray(attention, np.float32)
        if only_reordered(cloud):            # every input point kept: back in the file's order
            rows = np.empty_like(rows)
            rows[fixed_order(len(rows))] = attention
        np.save(FLAGS.save_attention, rows)   # else rows of the prepared cloud
    q = np.quantile(attention, [0.0, 0.5, 0.99, 1.0])
    print(f"{FLAGS.cloud}: {len(points)} points, {len(kp)} keypoints (weights: {wname})")
    print(f"attention min {q[0]:.4g}, median {q[1]:.4g}, 99th pct {q[2]:.4g}, max {q[3]:.4g}")
    print(f"picture written: {FLAGS.out}")
    return 0


if __name__ == "__main__":
    run_main(main)
