r"""One model for every Lidar (issue 28): the generalist run on the training mixture, sampled
balanced over its sensor x scene cells.

  python -m experiments.make_mixture --out=data/mixture --preset=default --seed=0
  python -m experiments.train --config=configs/generalist.py --data_dir=data/mixture \
      --workdir=runs/generalist --phase=full

configs/mixture.py's recipe (the shipped weights' ``weak+pose`` loss, ``match`` detector loss,
``attention`` pose weighting, ``pca`` orientation, K = 256, continued from the shipped
``default.msgpack``), as a first-class run rather than a short fine-tune: anchors drawn with
every cell of the mixture equally likely (``balance="group"``, ``train/groups.txt``; plain
sampling follows the cells' cloud counts, 12-270 clouds a cell in the default preset), 2,500
steps of cosine decay from 3e-4 to 5 % (47 min on a 2-vCPU AMD EPYC, 2026-12-25, commit
1c362ba), checkpoints every 50 steps (a killed run resumes from the last) and validation FPR@95
on 500 of the mixture's cluster pairs every 500. Candidates are
chosen on the validation per-sensor cells (``make_sensor_tests --seed=1``), never on the test
cells.
"""
from __future__ import annotations

import ml_collections

from configs.mixture import get_config as mixture_config


def get_config(arg: str | None = None) -> ml_collections.ConfigDict:
    del arg
    c = mixture_config()
    c.balance = "group"
    c.full_steps = 2500
    c.eval_every_steps = 500
    c.checkpoint_every_steps = 50
    return c
