"""The optimiser and learning-rate schedule of a training phase, from ``config.optimizer``.

The paper trains with Adam at a constant learning rate of 1e-5 (Sec. 4; REFERENCE.md "Training
protocol"); the configs may choose AdamW or SGD, a cosine or step decay, a warmup, global-norm
clipping, and which network is trained.
"""
from __future__ import annotations

import jax
import ml_collections
import optax

from featnet_jax.config import TRAINABLE
from featnet_jax.errors import UserError

#: SGD's momentum (``optimizer.name = "sgd"``).
SGD_MOMENTUM = 0.9


def make_schedule(opt: ml_collections.ConfigDict, num_steps: int) -> optax.Schedule:
    """Learning rate against the optimiser's step count within a phase.

    ``constant`` (paper: 1e-5), ``cosine`` (decay to ``final_lr_fraction * lr`` at the phase's
    end) or ``step`` (times ``decay_rate`` every ``decay_every`` steps); an optional linear warmup
    of ``warmup_steps`` from ``lr / warmup_steps``.

    Args:
      opt: ``config.optimizer``.
      num_steps: steps of the phase.
    Raises:
      UserError: an unknown ``opt.schedule``.
    """
    lr, warmup = float(opt.lr), int(opt.get("warmup_steps", 0))
    kind = opt.get("schedule", "constant")
    if kind == "constant":
        main = optax.constant_schedule(lr)
    elif kind == "cosine":
        main = optax.cosine_decay_schedule(lr, max(1, num_steps - warmup),
                                           alpha=float(opt.get("final_lr_fraction", 0.0)))
    elif kind == "step":
        main = optax.exponential_decay(lr, transition_steps=max(1, int(opt.decay_every)),
                                       decay_rate=float(opt.decay_rate), staircase=True)
    else:
        raise UserError(f"unknown optimizer.schedule {kind!r}; choose constant, cosine or step")
    if warmup <= 0:
        return main
    return optax.join_schedules(
        [optax.linear_schedule(lr / warmup, lr, warmup), main], [warmup])


def make_optimizer(opt: ml_collections.ConfigDict, num_steps: int
                   ) -> tuple[optax.GradientTransformation, optax.Schedule]:
    """``(tx, schedule)``: Adam (paper), AdamW or SGD, optional global-norm clipping;
    ``opt.trainable`` ("all", "detector" or "descriptor") freezes the other network.

    Args:
      opt: ``config.optimizer``.
      num_steps: steps of the phase (the schedule's length).
    Raises:
      UserError: an unknown ``opt.name``, ``opt.schedule`` or ``opt.trainable``.
    """
    schedule = make_schedule(opt, num_steps)
    name = opt.get("name", "adam")
    if name == "adam":
        tx = optax.adam(schedule)
    elif name == "adamw":
        tx = optax.adamw(schedule, weight_decay=float(opt.get("weight_decay", 0.0)))
    elif name == "sgd":
        tx = optax.sgd(schedule, momentum=SGD_MOMENTUM)
    else:
        raise UserError(f"unknown optimizer.name {name!r}; choose adam, adamw or sgd")
    if float(opt.get("grad_clip_norm", 0.0)) > 0:
        tx = optax.chain(optax.clip_by_global_norm(float(opt.grad_clip_norm)), tx)
    trainable = opt.get("trainable", "all")
    if trainable not in TRAINABLE:
        raise UserError(f"unknown optimizer.trainable {trainable!r}; choose one of {TRAINABLE}")
    if trainable != "all":
        # the other network is frozen: zero updates here, its BatchNorm statistics kept by the
        # step (make_train_step(trainable=...))
        tx = optax.multi_transform(
            {"train": tx, "freeze": optax.set_to_zero()},
            lambda params: {name: jax.tree_util.tree_map(
                lambda _, n=name: "train" if n == trainable else "freeze", sub)
                for name, sub in params.items()})
    return tx, schedule
