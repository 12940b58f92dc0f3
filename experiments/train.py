r"""Train 3DFeat-Net: phase 1 (pretrain) then phase 2 (full), resumable, on all devices.

  python -m experiments.train --dataset=synthetic --data_dir=DATA --workdir=RUN
  python -m experiments.train --dataset=oxford --data_dir=OXFORD --workdir=RUN --phase=pretrain
  python -m experiments.train --config=configs/synthetic.py --config.optimizer.lr=3e-4 \
      --data_dir=DATA --workdir=RUN
  python -m experiments.train --dataset=tiny --data_dir=DATA --workdir=RUN \
      --set=optimizer.lr=1e-4 --set=full_steps=50

Fine-tuning shipped weights (or any weights file or run) with the config's loss, e.g. the
paper's weak loss on your own drive (``experiments.make_training_set``), full phase only:

  python -m experiments.train --dataset=oxford --data_dir=DATA --workdir=RUN --init_from=default

``--dataset`` picks ``configs/<dataset>.py`` (oxford, kitti, synthetic, tiny); ``--config`` names a
config file instead, and ``--config.FIELD=VALUE`` overrides its fields; ``--set FIELD=VALUE``
(repeatable) overrides fields of either. The resolved config is written to WORKDIR/config.json.
Restarting the same command resumes from the latest checkpoint in WORKDIR.

Several hosts: start the same command on every host with ``--coordinator_address=HOST:PORT
--num_processes=N --process_id=I``; it calls ``jax.distributed.initialize`` and shards the
batch over the devices of all hosts.
"""
from __future__ import annotations

import ast
import logging
import sys

import jax
import ml_collections
from absl import flags
from absl import logging as absl_logging
from ml_collections import config_flags

import configs
from experiments._cli import run_main
from featnet_jax import pretrained, warm_start
from featnet_jax.errors import UserError
from featnet_jax.train_loop import train_and_evaluate

FLAGS = flags.FLAGS
flags.DEFINE_string("dataset", None, "config to use: oxford, kitti, synthetic or tiny "
                    "(configs/<dataset>.py); ignored when --config is given")
config_flags.DEFINE_config_file("config", None, "a config file (configs/*.py); its fields can "
                                "be overridden with --config.FIELD=VALUE", lock_config=False)
flags.DEFINE_multi_string("set", [], "FIELD=VALUE override of the config (dotted, repeatable)")
flags.DEFINE_string("data_dir", None, "dataset root (train/, clusters/); sets config.data_dir")
flags.DEFINE_string("workdir", None, "output folder: checkpoints, logs, config.json", required=True)
flags.DEFINE_enum("phase", "both", ["pretrain", "full", "both"], "training phase(s) to run "
                  "(with --init_from: full)")
flags.DEFINE_string("init_from", None, "fine-tune: start the full phase from these weights, the "
                    "whole network, skipping pretraining: the name of shipped weights ("
                    + (", ".join(pretrained.available_weights()) or "none") + ") or a weights "
                    "file / folder / training run. Sets config.init_from and init_parts='all' "
                    "and takes the weights' architecture (model.orientation, widths, radius, ...; "
                    "featnet_jax/warm_start.py ARCHITECTURE_FIELDS); --set still overrides")
flags.DEFINE_integer("stop_at_step", None, "stop after this global step (pretrain steps count "
                     "first), saving a checkpoint; restart the command to continue")
flags.DEFINE_bool("progress", True, "show a progress bar")
flags.DEFINE_string("coordinator_address", None, "multi-host: HOST:PORT of process 0")
flags.DEFINE_integer("num_processes", None, "multi-host: number of processes")
flags.DEFINE_integer("process_id", None, "multi-host: index of this process")


def apply_override(config: ml_collections.ConfigDict, assignment: str) -> None:
    """``config.a.b = value`` from ``"a.b=value"`` (value parsed as a Python literal, else str)."""
    if "=" not in assignment:
        raise UserError(f"--set {assignment!r}: expected FIELD=VALUE")
    name, text = assignment.split("=", 1)
    *parents, leaf = name.strip().split(".")
    node = config
    for p in parents:
        if p not in node:
            raise UserError(f"--set {assignment!r}: no config field {name!r}")
        node = node[p]
    if leaf not in node:
        raise UserError(f"--set {assignment!r}: no config field {name!r}; fields here: "
                        f"{sorted(node.keys())}")
    try:
        value = ast.literal_eval(text)
    except (ValueError, SyntaxError):
        value = text
    old = node[leaf]
    if isinstance(old, bool) and isinstance(value, str):
        value = {"true": True, "false": False}.get(value.lower(), value)
    if isinstance(old, float) and isinstance(value, int) and not isinstance(value, bool):
        value = float(value)
    if isinstance(old, str) and not isinstance(value, str):
        value = text
    if old is not None and type(value) is not type(old):
        raise UserError(f"--set {assignment!r}: {name} is a {type(old).__name__}, "
                        f"got {type(value).__name__}")
    node[leaf] = value


def apply_init_from(config: ml_collections.ConfigDict, init_from: str) -> None:
    """Fine-tune from ``init_from`` (a shipped name or a path, ``warm_start.resolve_init_source``):
    ``config.init_from`` its path, ``init_parts = "all"``, and the weights' architecture fields
    (``warm_start.init_model_fields``) in ``config.model``."""
    source = warm_start.resolve_init_source(init_from)
    config.init_from = str(source)
    config.init_parts = "all"
    for name, value in warm_start.init_model_fields(source).items():
        old = config.model.get(name)
        config.model[name] = type(old)(value) if isinstance(old, (list, tuple)) else value


def resolve_config() -> ml_collections.ConfigDict:
    """The config from --config or --dataset, with --init_from, --set and --data_dir applied
    (in that order)."""
    if FLAGS.config is not None:
        config = FLAGS.config
    elif FLAGS.dataset:
        config = configs.get_config(FLAGS.dataset)
    else:
        raise UserError("pass --dataset (one of " + ", ".join(sorted(configs.CONFIGS)) +
                        ") or --config=configs/NAME.py")
    if FLAGS.init_from:
        apply_init_from(config, FLAGS.init_from)
    for a in FLAGS.set:
        apply_override(config, a)
    if FLAGS.data_dir:
        config.data_dir = FLAGS.data_dir
    return config


def main(argv: list[str]) -> int:
    if len(argv) > 1:
        raise UserError(f"unexpected arguments: {' '.join(argv[1:])}")
    absl_logging.set_verbosity(absl_logging.WARNING)          # Orbax's INFO lines are noise
    logging.getLogger("featnet_jax").setLevel(logging.INFO)   # ours stay
    if FLAGS.coordinator_address or FLAGS.num_processes:
        jax.distributed.initialize(coordinator_address=FLAGS.coordinator_address,
                                   num_processes=FLAGS.num_processes,
                                   process_id=FLAGS.process_id)
    phase = FLAGS.phase
    if FLAGS.init_from:
        if FLAGS["phase"].present and phase != "full":
            raise UserError(f"--init_from starts the full phase from those weights (no "
                            f"pretraining); drop --phase={phase} or pass --phase=full")
        phase = "full"
    config = resolve_config()
    summary = train_and_evaluate(config, FLAGS.workdir, phase=phase,
                                 stop_at_step=FLAGS.stop_at_step, progress=FLAGS.progress)
    if jax.process_index() == 0:
        for name, res in summary["phases"].items():
            fpr = res.get("last_fpr95")
            print(f"{name}: steps {res['start_step']} -> {res['final_step']} of "
                  f"{res['num_steps']}" + (f", loss {res['final_loss']:.4f}"
                                            if res.get("final_loss") is not None else "")
                  + (f", FPR@95 {fpr:.4f}" if fpr is not None else ""), file=sys.stderr)
        print(f"checkpoints and logs in {summary['workdir']}", file=sys.stderr)
    return 0


if __name__ == "__main__":
    run_main(main, resume="the same command resumes from the last checkpoint in --workdir")
