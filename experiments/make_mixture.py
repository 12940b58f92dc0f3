"""The training mixture over sensors and scenes (featnet_jax/sim/mixture.py): single scans of
every sensor of the catalogue in the scenes it is used in, push-broom street drives, domain
randomisation of density, noise, dropout and ground share; the Oxford layout (train/ with exact
poses, clusters/ for validation) that experiments.train reads (--dataset=synthetic).

    python -m experiments.make_mixture --out=data/mixture --preset=default --seed=0
    python -m experiments.train --config=configs/mixture.py --data_dir=data/mixture \\
        --workdir=runs/mixture

Re-running the same command resumes (finished routes are kept); the same seed gives the same
bytes.
"""
from __future__ import annotations

import json

from absl import flags

from experiments._cli import run_main
from featnet_jax.errors import UserError
from featnet_jax.sim.mixture import MIXTURE_PRESETS, make_mixture

FLAGS = flags.FLAGS
flags.DEFINE_string("out", None, "output folder")
flags.DEFINE_enum("preset", "default", list(MIXTURE_PRESETS), "mixture size")
flags.DEFINE_integer("seed", 0, "random seed (same seed, same bytes)")
flags.DEFINE_integer("workers", 2, "worker processes")
flags.DEFINE_bool("progress", True, "show a progress bar")


def main(argv):
    if len(argv) > 1:
        raise flags.Error(f"unexpected arguments: {argv[1:]}")
    if not FLAGS.out:
        raise UserError("--out is required (the folder of the mixture)")
    if FLAGS.workers < 1:
        raise UserError(f"--workers must be >= 1, got {FLAGS.workers}")
    summary = make_mixture(FLAGS.out, MIXTURE_PRESETS[FLAGS.preset], FLAGS.seed, FLAGS.workers,
                           progress=FLAGS.progress)
    print(json.dumps({k: v for k, v in summary.items() if k != "config"}, indent=1,
                     sort_keys=True))


if __name__ == "__main__":
    run_main(main, resume="the same command resumes, keeping the finished routes")
