"""Keypoints and descriptors for every point cloud of a folder (as the original's inference script).

Each cloud ``NAME.ext`` gives ``OUT/NAME.bin``: float32 rows ``x y z f_1 .. f_d`` (keypoint and
its descriptor), in the cloud's own frame. Clouds are spread round-robin over all
``jax.devices()`` (dispatched asynchronously, one cloud per device at a time).

Each cloud is prepared as register prepares it (VoxelGrid 0.2 m, at most 16,384 points;
featnet_jax.preparation.prepare); the keypoints are written in the cloud file's own frame.

Examples:

  # a folder of clouds to try it on: the demo pair written as files
  python -m experiments.register --demo --save_pair demo_pair
  python -m experiments.extract --data_dir=demo_pair --output_dir=out/feat
  python -m experiments.extract --data_dir=demo_pair --output_dir=out/feat \\
      --max_keypoints=512 --voxel_size=0 --num_points=0
"""
from __future__ import annotations

import os
import sys
import warnings

import jax
import numpy as np
from absl import flags, logging
from tqdm import tqdm

from experiments._cli import define_model_flags, inference_config_from_flags, run_main
from experiments._preparation import (define_preparation_flags, describe_preparation,
                                      preparation_from_flags)
from featnet_jax.datasets import GenericDataset
from featnet_jax.errors import UserError
from featnet_jax.inference import detect_and_describe
from featnet_jax.io import features_array, write_bin
from featnet_jax.preparation import Preparation, load_points, prepare
from featnet_jax.pretrained import load_model

FLAGS = flags.FLAGS
flags.DEFINE_string("data_dir", None, "Folder of point clouds (.bin .npy .ply .pcd .csv .xyz "
                    ".txt; not recursive).")
flags.DEFINE_string("output_dir", None, "Folder for the feature files.")
flags.DEFINE_integer("cols", None, "Columns of float32 .bin files (3, 4 or 6; default: "
                     "inferred per file from its size and data).")
define_model_flags()
define_preparation_flags()
flags.DEFINE_integer("seed", 0, "Seed of the random subsets.")
flags.DEFINE_bool("progress", True, "Show a progress bar.")


def list_clouds(folder: str) -> list[str]:
    """Point cloud files of ``folder`` (sorted), or a DatasetError."""
    return [str(p) for p in GenericDataset(folder).paths]


def extract_folder(paths, out_dir, variables, config, preparation=Preparation(), seed=0,
                   cols=None, progress=True):
    """Features of every cloud in ``paths`` into ``out_dir``; clouds round-robin over devices.

    Returns ``(written paths, {path: error message})``.
    """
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
                cloud = prepare(load_points(p, cols, config.min_points),
                                np.random.default_rng([seed, start + j]), preparation, p)
            except UserError as e:
                failed[p] = str(e)
                continue
            x = jax.device_put(cloud.points, devices[j])
            # not pipeline.extract_features, which waits for its result: the devices run at once
            pending.append((p, cloud, detect_and_describe(var_on[j], x, config=config)))
        for p, cloud, f in pending:             # ... then collect
            name = os.path.splitext(os.path.basename(p))[0] + ".bin"
            dst = os.path.join(out_dir, name)
            rows = features_array(f)
            rows[:, :3] = cloud.to_caller(rows[:, :3])   # the file's frame (levelling undone)
            write_bin(dst, rows)
            written.append(dst)
        bar.update(len(group))
    bar.close()
    return written, failed


def main(argv):
    if len(argv) > 1:
        raise flags.Error(f"unexpected arguments: {argv[1:]}")
    warnings.filterwarnings("default")
    logging.set_verbosity(logging.WARNING)   # no INFO lines of JAX backend probing
    if not FLAGS.data_dir or not FLAGS.output_dir:
        raise UserError("pass --data_dir (folder of clouds) and --output_dir")
    paths = list_clouds(FLAGS.data_dir)
    variables, config, wname = load_model(FLAGS.checkpoint, FLAGS.weights)
    config = inference_config_from_flags(config)
    os.makedirs(FLAGS.output_dir, exist_ok=True)
    print(f"{len(paths)} clouds, {len(jax.devices())} device(s) "
          f"({jax.devices()[0].platform}), weights: {wname}")
    preparation = preparation_from_flags()
    print(f"preparation: {describe_preparation(preparation)}")
    written, failed = extract_folder(paths, FLAGS.output_dir, variables, config, preparation,
                                     FLAGS.seed, FLAGS.cols, FLAGS.progress)
    print(f"wrote {len(written)} feature files (float32 rows x y z f_1..f_"
          f"{config.descriptor_dim}) to {FLAGS.output_dir}")
    if failed:
        for p, msg in failed.items():
            print(f"skipped: {msg}", file=sys.stderr)
        raise UserError(f"{len(failed)} of {len(paths)} clouds could not be processed")
    return 0


if __name__ == "__main__":
    run_main(main)
