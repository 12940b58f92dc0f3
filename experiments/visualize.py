"""Draw the detector's attention of every point as a colour map, with the detected keypoints
(paper Fig. 5: brighter = higher attention; keypoints in red over a height map).

Examples:

  python -m experiments.visualize \\
      --cloud ../shared/data/3dfeatnet_example/oxford_270.bin --out attention.png
  python -m experiments.visualize --cloud scan.ply --out att.png --checkpoint workdir/ \\
      --max_keypoints 512 --save_attention attention.npy
"""
from __future__ import annotations

import warnings

from absl import flags, logging

from experiments._cli import define_model_flags, run_main

FLAGS = flags.FLAGS
flags.DEFINE_string("cloud", None, "Point cloud file (.bin .npy .ply .pcd .csv .xyz .txt).")
flags.DEFINE_string("out", "attention.png", "Output image.")
flags.DEFINE_integer("cols", None, "Columns of a float32 .bin file (3, 4 or 6; default 6).")
define_model_flags()
flags.DEFINE_integer("num_points", 0, "Randomly downsample the cloud to this many points first "
                     "(0: all points).")
flags.DEFINE_integer("seed", 0, "Seed of the downsampling.")
flags.DEFINE_string("save_attention", None, "Also save the attention of every point (.npy, (N,)).")


def main(argv):
    if len(argv) > 1:
        raise flags.Error(f"unexpected arguments: {argv[1:]}")
    warnings.filterwarnings("default")
    logging.set_verbosity(logging.WARNING)   # no INFO lines of JAX backend probing
    import jax
    import numpy as np

    from featnet_jax.errors import UserError
    from featnet_jax.evaluation import protocol
    from featnet_jax.evaluation.plots import plot_attention
    from featnet_jax.inference import detect_and_describe

    if not FLAGS.cloud:
        raise UserError("pass --cloud (a point cloud file)")
    variables, config, wname = protocol.load_model(FLAGS.checkpoint)
    config = protocol.inference_config(config, FLAGS.nms_radius, FLAGS.beta, FLAGS.max_keypoints,
                                      FLAGS.matmul_dtype)
    points = protocol.load_cloud(FLAGS.cloud, FLAGS.cols, config.min_points)
    if FLAGS.num_points:
        rng = np.random.default_rng(FLAGS.seed)
        points = points[rng.permutation(len(points))[:FLAGS.num_points]]
    attention = np.asarray(protocol.point_attention(variables, points, config))
    f = jax.block_until_ready(detect_and_describe(variables, points, config=config))
    kp = np.asarray(f.keypoints)[np.asarray(f.mask)]
    plot_attention(points, attention, FLAGS.out, kp,
                   title=f"{FLAGS.cloud}: attention and {len(kp)} keypoints")
    if FLAGS.save_attention:
        np.save(FLAGS.save_attention, attention.astype(np.float32))
    q = np.quantile(attention, [0.0, 0.5, 0.99, 1.0])
    print(f"{FLAGS.cloud}: {len(points)} points, {len(kp)} keypoints (weights: {wname})")
    print(f"attention min {q[0]:.4g}, median {q[1]:.4g}, 99th pct {q[2]:.4g}, max {q[3]:.4g}")
    print(f"picture written: {FLAGS.out}")
    return 0


if __name__ == "__main__":
    run_main(main)
