r"""Oxford RobotCar, the paper's recipe (Yew & Lee, ECCV 2018, Sec. 4 and 5; REFERENCE.md).

  python -m experiments.train --dataset=oxford --data_dir=DATA --workdir=RUN
  python -m experiments.train --config=configs/oxford.py --config.data_dir=DATA \
      --config.optimizer.lr=1e-4 --workdir=RUN

Weak supervision only (GPS-tagged triplets), Adam with a constant learning rate of 1e-5, batches of
6 triplets of 4,096 points, K = 512 clusters of nsample = 64 points, r = 2 m; phase 1 "pretrain"
(2 epochs: no rotation, uniform attention, no Rotate1D), then phase 2 "full" (~65 epochs; the
paper trains 60-70) with the detector freshly initialised and the descriptor from phase 1.
Augmentations in the original's order, and an anchor may be its own positive (as the original).

What this recipe gave here (issue 21, BUILD_NOTES.md section 6; ``configs/weak_study.py``, the
same recipe scaled to a 2-core CPU: 200 + 800 steps, Adam 1e-3 cosine, K = 256, on the simulator's
``default`` preset): validation FPR@95 0.578-0.588 in pretraining and 0.616 at phase-2 step 300,
below FPFH's 0.624 on the same 1,000 cluster pairs, then 0.62-0.79 (above it) from step 400 on,
while the same run with the pose term added (``weak+pose``) or alone (``pose``) stays at
0.42-0.45. On yaw-turned pairs every learned model is at 0.92-0.96. The weak model
registers 63 % of 30 synthetic test pairs and 50 % of 10 trials of the real pair (shipped as
``--weights=weak``). The measured cause is the learned orientation (it follows a turned cluster
within 15 deg only 10 % of the time); ``--config.model.orientation=pca`` is the next experiment.
A GPU run at the paper's length may behave differently; this is what a CPU user should expect.

Validation: the ``clusters/`` of the Oxford data is the paper's Table 1 test set, so it never
validates; without ``--config.val_dir=FOLDER`` (a ``clusters/`` made from held-out training
clouds) the run has no validation FPR@95, and ``export_weights --which=best`` takes the latest
checkpoint, with a warning.
"""
from __future__ import annotations

import ml_collections

from featnet_jax.config import FeatNetConfig


def get_base_config() -> ml_collections.ConfigDict:
    """Every field of a training run with the paper's values (shared by all datasets)."""
    c = ml_collections.ConfigDict()
    c.dataset = "oxford"          # reader name in featnet_jax.datasets.DATASETS
    c.data_dir = ""               # dataset root (train/, clusters/); --data_dir sets it
    c.seed = 0                    # parameters, data order, augmentations: all from this seed

    # Network: every FeatNetConfig field (featnet_jax/config.py documents them), with the
    # paper's values; the ones that matter most for training are repeated here.
    c.model = ml_collections.ConfigDict(FeatNetConfig().to_dict())
    c.model.radius = 2.0          # r, metres (paper Sec. 3.1)
    c.model.nsample = 64          # points per cluster (original code)
    c.model.num_clusters = 512    # K, FPS centres per training cloud (paper Sec. 4)
    c.model.descriptor_dim = 32   # d (paper Sec. 5)
    c.model.margin = 0.2          # triplet margin gamma (paper Sec. 4)

    # Input pipeline (REFERENCE.md "Training protocol").
    c.batch_size = 6              # triplets per step (paper Sec. 4)
    c.num_points = 4096           # points per cloud after random downsampling (paper Sec. 4)
    c.crop_radius = 20.0          # R, metres, crop around the cloud origin (paper Sec. 4)
    c.prefetch = 4                # batches prepared ahead by background threads
    c.num_workers = 2             # data threads
    c.augment_order = "original"  # the original's: Rotate1D, jitter, small rotation, shift
                                  # ("rigid_then_jitter": this project's earlier order, with
                                  # which the shipped weights were trained)
    c.anchor_as_positive = True   # an anchor may be its own positive (original: d < 5 m, itself
                                  # included; datasets/oxford.py sample_triplet)
    c.balance = "none"            # anchors: "none" (each once an epoch, the original) or "group"
                                  # (train/groups.txt's cells equally likely: the mixture)

    # Schedule. Phase lengths in epochs (over the training clouds) unless *_steps > 0.
    c.pretrain_epochs = 2.0       # phase 1 (paper Sec. 4)
    c.pretrain_steps = -1
    c.full_epochs = 65.0          # phase 2 (paper: 60-70 epochs)
    c.full_steps = -1

    # Loss: "weak" (paper, GPS triplets), "pose", "weak+pose" (need exact poses: synthetic data).
    c.loss = "weak"
    c.pretrain_loss = ""          # loss of phase 1 ("": same as c.loss)
    c.init_from = ""              # phase 2: take the descriptor from this run's workdir (or
                                  # checkpoint folder); "": this workdir's pretrain phase
    c.init_parts = "descriptor"   # what init_from gives phase 2: "descriptor" (paper: detector
                                  # fresh) or "all" (continue a run under a changed setting)

    c.optimizer = ml_collections.ConfigDict()
    c.optimizer.name = "adam"     # adam | adamw | sgd
    c.optimizer.lr = 1e-5         # paper Sec. 4: constant 1e-5
    c.optimizer.schedule = "constant"   # constant | cosine | step (per phase, over its steps)
    c.optimizer.warmup_steps = 0
    c.optimizer.decay_every = 1000      # step schedule: multiply by decay_rate every N steps
    c.optimizer.decay_rate = 0.5
    c.optimizer.final_lr_fraction = 0.05  # cosine: final lr = lr * this
    c.optimizer.weight_decay = 0.0        # adamw only
    c.optimizer.grad_clip_norm = 0.0      # 0: no clipping
    c.optimizer.trainable = "all"         # all | detector | descriptor (the other is frozen)

    # Clusters packed by occupancy (featnet_jax.packing): the same step on fewer rows, with
    # tiers of step, 2*step, ..., nsample slots planned from the first calibration_batches
    # batches of a phase (+ margin, a fraction of the clusters); a batch that does not fit its
    # tiers runs on the dense layout (metric "packed" 0).
    c.packing = ml_collections.ConfigDict()
    c.packing.enabled = True
    c.packing.step = 8
    c.packing.margin = 0.02
    c.packing.calibration_batches = 4

    # Checkpoints, validation, logging (steps are counted within a phase).
    c.checkpoint_every_steps = 500
    c.keep_checkpoints = 3        # the last few; the best by validation FPR@95 is kept as well
    c.eval_every_steps = 1000     # validation FPR@95 (0: only at the end of each phase)
    c.eval_num_pairs = 2000       # validation cluster pairs used (0: all), a fixed random subset
    c.eval_batch_size = 512       # clusters per jitted call
    # Validation pairs are never a test set (featnet_jax/datasets/validation_source.py). The
    # clusters/ of real Oxford data is the paper's Table 1 test set, so by default a real-data
    # run has no validation and which="best" exports its latest checkpoint.
    c.val_dir = ""                # a folder whose clusters/ validates (e.g. clusters cut from
                                  # held-out training clouds); used whenever set
    c.val_source = "auto"         # without val_dir: "auto" ("data" for the simulator's layout,
                                  # "none" for real data), "data" or "none"
    c.val_skip_pairs = 2000       # "data": the first pairs of data_dir/clusters/ are left out,
                                  # for the reported FPR@95 (evaluate --task=descriptors
                                  # --max_pairs=2000, README and BUILD_NOTES)
    c.log_every_steps = 50        # scalars to TensorBoard and metrics.jsonl
    return c


def get_config(arg: str | None = None) -> ml_collections.ConfigDict:
    del arg
    return get_base_config()
