"""Simulate Lidar drives and write them in the 3DFeat-Net dataset layouts.

    python -m experiments.make_synthetic --preset=default --out=/work/data/synth_default --seed=0

Re-running on an interrupted output resumes it; ``OUT/COMPLETE`` marks a finished dataset.
"""
from __future__ import annotations

import json

from absl import flags

from experiments._cli import run_main
from featnet_jax.errors import UserError
from featnet_jax.sim.generate import generate
from featnet_jax.sim.presets import PRESETS

FLAGS = flags.FLAGS
flags.DEFINE_enum("preset", "default", list(PRESETS), "dataset size")
flags.DEFINE_string("out", None, "output directory")
flags.DEFINE_integer("seed", 0, "random seed (same seed, same bytes)")
flags.DEFINE_integer("workers", 2, "worker processes")


def main(argv):
    del argv
    if not FLAGS.out:
        raise UserError("--out is required")
    summary = generate(FLAGS.out, PRESETS[FLAGS.preset], FLAGS.seed, workers=FLAGS.workers)
    print(json.dumps(summary, indent=1, sort_keys=True))


if __name__ == "__main__":
    run_main(main, resume="the same command resumes the dataset, keeping what is already written")
