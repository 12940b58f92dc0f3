r"""The supervision study of issue 21: the paper's weak recipe beside pose supervision, from scratch.

  python -m experiments.make_synthetic --preset=default --out=data/synth --seed=0
  python -m experiments.train --config=configs/weak_study.py:weak      --data_dir=data/synth --workdir=runs/study_weak
  python -m experiments.train --config=configs/weak_study.py:weak+pose --data_dir=data/synth --workdir=runs/study_weak+pose
  python -m experiments.train --config=configs/weak_study.py:pose      --data_dir=data/synth --workdir=runs/study_pose
  python -m experiments.plot_curves --runs=runs/study_weak,runs/study_weak+pose,runs/study_pose --out=docs/supervision_study.png
  python -m experiments.train --config=configs/weak_study.py:weak_pca  --data_dir=data/synth --workdir=runs/weak_pca

The argument picks the loss; everything else is the same for the three runs: the same seed (hence
the same initial parameters and the same batches), the same data, the same schedule, the paper's
learned orientation. Only what the loss itself needs differs:

* ``weak``: the paper's recipe (Sec. 4): alignment triplet loss on GPS triplets (positives < 5 m,
  non-negatives < 50 m, from the simulator's *noisy* GPS), detector trained through the loss's
  attention weights (``detector_loss="weak"``). No pose information anywhere.
* ``weak+pose``, ``pose``: the simulator's exact poses add (or replace it with) the contrastive term
  on clusters at the same world location; the detector then learns from the pose-supervised
  matchability term (``detector_loss="match"``), since the pose term alone gives it no gradient.

Schedule scaled to a 2-core CPU (issue 21's probe: ~2 steps/s for K = 256 on an idle machine;
0.3-0.5 steps/s measured here with other jobs running): 200 pretrain + 800 full steps, Adam
1e-3 with cosine decay to 5 % (the paper's constant 1e-5 was tuned for ~250k steps on a GPU;
configs/synthetic.py records that it needed ~100x more steps here), validation FPR@95 every 100 steps on 1,000 cluster pairs.
"""
from __future__ import annotations

import ml_collections

from configs.oxford import get_base_config

#: The runs of the study, by the argument of ``--config=configs/weak_study.py:ARG``.
STUDY_LOSSES = ("weak", "weak+pose", "pose")
#: Issue 30 point 3: the weak recipe again from scratch with the PCA orientation (the learned
#: one stayed at chance in the study: BUILD_NOTES section 6) and a longer schedule, under the
#: present conventions (not pinned to dfc0fee): ``--config=configs/weak_study.py:weak_pca``.
LONG_RUNS = ("weak_pca",)


def get_config(arg: str | None = None) -> ml_collections.ConfigDict:
    loss = arg or "weak"
    if loss in LONG_RUNS:
        # issue 30 point 3: the weak recipe with the PCA orientation of the shipped default, 200
        # pretrain + 2,300 full steps, validation and a checkpoint every 250 steps; the present
        # conventions of configs/oxford.py otherwise (not pinned)
        return _study("weak", orientation="pca", full_steps=2300, every=250)
    if loss not in STUDY_LOSSES:
        raise ValueError(f"configs/weak_study.py: argument must be one of "
                         f"{STUDY_LOSSES + LONG_RUNS}, got {loss!r}")
    c = _study(loss, orientation="learned", full_steps=800, every=100)   # the paper's
    # Pinned to the conventions of the code that started these runs (commit dfc0fee), so that
    # the runs resume and compare like with like: the augmentation order before Rotate1D came
    # first, anchors never their own positive, validation on a random 1,000 of all 5,000 pairs.
    c.augment_order = "rigid_then_jitter"
    c.anchor_as_positive = False
    c.val_skip_pairs = 0
    return c


def _study(loss: str, orientation: str, full_steps: int, every: int
           ) -> ml_collections.ConfigDict:
    """What every run here shares: the synthetic set, ``loss`` (the weak one trains the
    detector through its attention weights, the others through the pose-supervised
    matchability term), K = 256, Adam 1e-3 with cosine decay and 50 warm-up steps, 200 pretrain
    steps, validation FPR@95 on 1,000 cluster pairs and a checkpoint every ``every`` steps."""
    c = get_base_config()
    c.dataset = "synthetic"
    c.loss = loss
    c.model.orientation = orientation
    c.model.detector_loss = "weak" if loss == "weak" else "match"
    c.model.pose_weighting = "uniform"
    c.model.num_clusters = 256
    c.optimizer.lr = 1e-3
    c.optimizer.schedule = "cosine"
    c.optimizer.warmup_steps = 50
    c.pretrain_steps = 200
    c.full_steps = full_steps
    c.checkpoint_every_steps = every
    c.eval_every_steps = every
    c.eval_num_pairs = 1000
    c.log_every_steps = 10
    return c
