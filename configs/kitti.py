r"""KITTI odometry, trained on the ``train/`` layout that ``experiments.prepare_kitti`` writes.

  python -m experiments.prepare_kitti --kitti_root=KITTI --out=DATA   # with its train option
  python -m experiments.train --dataset=kitti --data_dir=DATA --workdir=RUN

The paper trains on Oxford only and tests on KITTI; this config lets users train or fine-tune on
their own sequences with the paper's recipe (weak loss, Adam 1e-5, B = 6, 4,096 points, K = 512).
The layout is the Oxford one, so the same reader serves it. When the preparation wrote exact
poses (``train/poses.txt``), ``--config.loss=weak+pose`` adds pose supervision.
"""
from __future__ import annotations

import ml_collections

from configs.oxford import get_base_config


def get_config(arg: str | None = None) -> ml_collections.ConfigDict:
    del arg
    c = get_base_config()
    c.dataset = "kitti"
    return c
