r"""Tiny sizes for tests and smoke runs (seconds on a CPU), on the simulator's tiny preset.

  python -m experiments.make_synthetic --preset=tiny --out=DATA
  python -m experiments.train --dataset=tiny --data_dir=DATA --workdir=RUN

K = 16 clusters of nsample = 8 points, 256 points per cloud, batches of 2, a few steps a phase.
Not meant to learn anything; it exercises every code path of a run (both phases, validation,
checkpoints, resume).
"""
from __future__ import annotations

import ml_collections

from configs.oxford import get_base_config


def get_config(arg: str | None = None) -> ml_collections.ConfigDict:
    del arg
    c = get_base_config()
    c.dataset = "synthetic"
    c.loss = "weak+pose"
    c.model.detector_loss = "match"   # as configs/synthetic.py
    c.model.pose_weighting = "attention"
    c.model.num_clusters = 16
    c.model.nsample = 8
    c.num_points = 256
    c.batch_size = 2
    c.prefetch = 2
    c.num_workers = 1
    c.optimizer.lr = 1e-3
    c.optimizer.schedule = "cosine"
    c.pretrain_steps = 3
    c.full_steps = 3
    c.checkpoint_every_steps = 2
    c.keep_checkpoints = 2
    c.eval_every_steps = 2
    c.eval_num_pairs = 16
    c.val_skip_pairs = 4          # as synthetic's first 2,000: pairs left to a report
    c.eval_batch_size = 8
    c.log_every_steps = 1
    c.packing.step = 8            # one tier of nsample = 8 slots: the dense layout (fast compile)
    return c
