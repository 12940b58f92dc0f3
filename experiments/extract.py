"""Keypoints and descriptors for every point cloud of a folder (as the original's inference script).

Each cloud ``NAME.ext`` gives ``OUT/NAME.bin``: float32 rows ``x y z f_1 .. f_d`` (keypoint and
its descriptor), in the cloud's own frame. Clouds are spread round-robin over all
``jax.devices()`` (dispatched asynchronously, one cloud per device at a time).

Examples:

  python -m experiments.extract --data_dir=../shared/data/3dfeatnet_example --output_dir=out/feat
  python -m experiments.extract --data_dir=data/tiny/test_models --output_dir=out/feat \\
      --max_keypoints=512 --checkpoint=workdir/
  # raw KITTI velodyne scans (4 columns)
  python -m experiments.extract --data_dir=kitti/sequences/00/velodyne --cols=4 --output_dir=out/k
"""
from __future__ import annotations

import os
import sys
import warnings

from absl import flags, logging

from experiments._cli import define_model_flags, run_main

FLAGS = flags.FLAGS
flags.DEFINE_string("data_dir", None, "Folder of point clouds (.bin .npy .ply .pcd .csv .xyz "
                    ".txt; not recursive).")
flags.DEFINE_string("output_dir", None, "Folder for the feature files.")
flags.DEFINE_integer("cols", None, "Columns of float32 .bin files (3, 4 or 6; default 6).")
define_model_flags()
flags.DEFINE_integer("num_points", 0, "Randomly downsample each cloud to this many points first "
                     "(0: all points).")
flags.DEFINE_integer("seed", 0, "Seed of the downsampling.")
flags.DEFINE_bool("progress", True, "Show a progress bar.")


def list_clouds(folder: str) -> list[str]:
    """Point cloud files of ``folder`` (sorted), or a DatasetError."""
    from featnet_jax.datasets import GenericDataset
    return [str(p) for p in GenericDataset(folder).paths]


def extract_folder(paths, out_dir, variables, config, num_points=0, seed=0, cols=None,
                   progress=True):
    """Features of every cloud in ``paths`` into ``out_dir``; clouds round-robin over devices.

    Returns ``(written paths, {path: error message})``.
    """
    import jax
    import numpy as np
    from tqdm import tqdm

    from featnet_jax.errors import UserError
    from featnet_jax.evaluation.baselines import to_numpy
    from featnet_jax.evaluation.protocol import features_array, load_cloud
    from featnet_jax.inference import detect_and_describe
    from featnet_jax.io import write_bin

    devices = jax.devices()
    var_on = [jax.device_put(variables, d) for d in devices]
    written, failed = [], {}
    bar = tqdm(total=len(paths), desc="clouds", unit="cloud", disable=not progress,
               dynamic_ncols=True)
    for start in range(0, len(paths), len(devices)):
        group = paths[start:start + len(devices)]
        pending = []
        for j, p in enumerate(group):           # dispatch (asynchronous) ...
            try:
                pts = load_cloud(p, cols, config.min_points)
            except UserError as e:
                failed[p] = str(e)
                continue
            if num_points:
                rng = np.random.default_rng([seed, start + j])
                pts = pts[rng.permutation(len(pts))[:num_points]]
            x = jax.device_put(pts, devices[j])
            pending.append((p, detect_and_describe(var_on[j], x, config=config)))
        for p, f in pending:                    # ... then collect
            name = os.path.splitext(os.path.basename(p))[0] + ".bin"
            dst = os.path.join(out_dir, name)
            write_bin(dst, features_array(to_numpy(f)))
            written.append(dst)
        bar.update(len(group))
    bar.close()
    return written, failed


def main(argv):
    if len(argv) > 1:
        raise flags.Error(f"unexpected arguments: {argv[1:]}")
    warnings.filterwarnings("default")
    logging.set_verbosity(logging.WARNING)   # no INFO lines of JAX backend probing
    import jax

    from featnet_jax.errors import UserError
    from featnet_jax.evaluation import protocol

    if not FLAGS.data_dir or not FLAGS.output_dir:
        raise UserError("pass --data_dir (folder of clouds) and --output_dir")
    paths = list_clouds(FLAGS.data_dir)
    variables, config, wname = protocol.load_model(FLAGS.checkpoint)
    config = protocol.inference_config(config, FLAGS.nms_radius, FLAGS.beta, FLAGS.max_keypoints,
                                      FLAGS.matmul_dtype)
    os.makedirs(FLAGS.output_dir, exist_ok=True)
    print(f"{len(paths)} clouds, {len(jax.devices())} device(s) "
          f"({jax.devices()[0].platform}), weights: {wname}")
    written, failed = extract_folder(paths, FLAGS.output_dir, variables, config,
                                     FLAGS.num_points, FLAGS.seed, FLAGS.cols, FLAGS.progress)
    print(f"wrote {len(written)} feature files (float32 rows x y z f_1..f_"
          f"{config.descriptor_dim}) to {FLAGS.output_dir}")
    if failed:
        for p, msg in failed.items():
            print(f"skipped: {msg}", file=sys.stderr)
        raise UserError(f"{len(failed)} of {len(paths)} clouds could not be processed")
    return 0


if __name__ == "__main__":
    run_main(main)
