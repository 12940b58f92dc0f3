r"""One model for every Lidar (issue 19): the shipped weights fine-tuned on the training mixture
over sensors and scenes (featnet_jax/sim/mixture.py).

  python -m experiments.make_mixture --out=data/mixture --preset=default --seed=0
  python -m experiments.train --config=configs/mixture.py --data_dir=data/mixture \
      --workdir=runs/mixture --phase=full

The recipe of the shipped weights (configs/synthetic.py: loss ``weak+pose``, ``detector_loss=
"match"``, ``pose_weighting="attention"``, ``orientation="pca"``, K = 256), continued from those
weights (``init_from`` the shipped ``default.msgpack``, the whole network) on the mixture, so the
push-broom street drives the weights were trained on stay a part of what it sees (about a sixth
of the mixture's clouds). Adam 3e-4 without warm-up, cosine decay to 5 % over 800 steps (run 5
of BUILD_NOTES.md section 3 used the same rate for its fine-tuning). Validation: FPR@95 on 500
of the mixture's own cluster pairs (none of them are a reported test set, so none are skipped);
the reported tests are the per-sensor sets (``experiments.make_sensor_tests``) and the real pair.
"""
from __future__ import annotations

import ml_collections

from configs.synthetic import get_config as synthetic_config
from featnet_jax.pretrained import DEFAULT_WEIGHTS_DIR


def get_config(arg: str | None = None) -> ml_collections.ConfigDict:
    del arg
    c = synthetic_config()
    c.init_from = str(DEFAULT_WEIGHTS_DIR / "default.msgpack")
    c.init_parts = "all"
    c.full_steps = 800
    c.optimizer.lr = 3e-4
    c.optimizer.warmup_steps = 0
    c.eval_every_steps = 200
    c.eval_num_pairs = 500
    c.val_skip_pairs = 0
    c.checkpoint_every_steps = 50
    return c
