r"""Synthetic drives from the simulator (``experiments.make_synthetic``), with exact poses.

  python -m experiments.make_synthetic --preset=default --out=DATA --seed=0
  python -m experiments.train --dataset=synthetic --data_dir=DATA --workdir=RUN
  python -m experiments.train --dataset=synthetic --data_dir=DATA --workdir=RUN \
      --config.loss=weak --config.model.detector_loss=weak --config.optimizer.lr=1e-5 \
      --config.optimizer.schedule=constant
  # run 4 of BUILD_NOTES.md: fine-tune only the detector of a trained run with the "match" loss
  python -m experiments.train --dataset=synthetic --data_dir=DATA --workdir=RUN4 --phase=full \
      --set init_from=RUN/checkpoints/full/750 --set init_parts=all --set full_steps=800 \
      --set optimizer.trainable=detector --set model.pose_weighting=uniform \
      --set optimizer.warmup_steps=0

Faster than the paper's recipe, because a CPU affords a few thousand steps rather than the
paper's ~250k (34 h on a GPU), and why:
* loss "weak+pose": the simulator knows exact poses, so a pose-supervised contrastive term on
  clusters at the same world location gives a dense, direct signal beside the paper's weak
  triplet loss (a trial with the weak loss alone at 1,200 steps left it at the margin);
* Adam 1e-3 with cosine decay to 5 %: converges within a short run (1e-5 constant needs ~100x
  more steps);
* K = 256 clusters per cloud: half the cost of a step; K only matters in training (inference
  uses every point as a centre). nsample stays 64 so the shipped config matches inference;
* detector_loss "match" in phase 2: the detector's attention is trained to predict whether a
  cluster's nearest descriptor in the other cloud is correct within 1 m (pose-supervised BCE,
  loss.matchability_loss) instead of only through the weak loss's attention weights, which are
  near zero once its margin is met; on the shipped weights this took synthetic registration
  success from 92 % to 98 % (BUILD_NOTES.md section 3, run 4);
* pose_weighting "attention": the pose term weighted by that probability, so the descriptor is
  trained most where keypoints are detected, as the paper weights its loss by attention (run 5:
  real-pair precision 15.3 % -> 17.0 %, RANSAC iterations 4,243 -> 2,654);
* orientation "pca" (each cluster's principal x-y axis): the learned orientation trained on the
  simulator did not transfer to the real Oxford scans (BUILD_NOTES.md section 3, item 2);
* phases by steps (not epochs): 400 pretrain + 3,000 full steps; frequent validation/checkpoints.
  Validation (and which="best"): a random 2,000 of the cluster pairs after the first 2,000 of
  ``clusters/`` (``val_skip_pairs``), which are left to the reported FPR@95
  (``evaluate --task=descriptors --max_pairs=2000``); runs before issue 21 drew them from all
  5,000, the reported ones included.
Everything else (B = 6, 4,096 points, r = 2 m, d = 32, margin 0.2) is the paper's.
"""
from __future__ import annotations

import ml_collections

from configs.oxford import get_base_config


def get_config(arg: str | None = None) -> ml_collections.ConfigDict:
    del arg
    c = get_base_config()
    c.dataset = "synthetic"
    c.loss = "weak+pose"
    c.model.detector_loss = "match"
    c.model.pose_weighting = "attention"
    c.model.orientation = "pca"   # the learned orientation did not transfer to real scans (run 1)
    c.model.num_clusters = 256
    c.optimizer.lr = 1e-3
    c.optimizer.schedule = "cosine"
    c.optimizer.warmup_steps = 50
    c.pretrain_steps = 400
    c.full_steps = 3000
    c.checkpoint_every_steps = 100
    c.eval_every_steps = 250
    c.eval_num_pairs = 2000
    c.log_every_steps = 10
    return c
