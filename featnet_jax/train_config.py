"""A training config (``configs/*.py``, an ``ml_collections.ConfigDict``) read into what a phase
of training needs: the model's :class:`FeatNetConfig`, the phase's loss and its length.

Phases and losses: :data:`featnet_jax.config.PHASES`, :data:`featnet_jax.config.LOSSES`.
"""
from __future__ import annotations

import math

import ml_collections

from featnet_jax.config import LOSSES, FeatNetConfig
from featnet_jax.errors import UserError


def model_config(config: ml_collections.ConfigDict) -> FeatNetConfig:
    """``FeatNetConfig`` from ``config.model`` (any FeatNetConfig field may be set there).

    Raises:
      UserError: an unknown field or a value out of range, naming it.
    """
    try:
        return FeatNetConfig.from_dict(dict(config.model.to_dict()))
    except (ValueError, TypeError) as e:
        raise UserError(f"config.model: {e}") from None


def phase_loss(config: ml_collections.ConfigDict, phase: str) -> str:
    """The loss of ``phase`` (one of :data:`LOSSES`): ``config.loss``, or in ``pretrain``
    ``config.pretrain_loss`` when set.

    Raises:
      UserError: an unknown loss, or ``model.detector_loss="match"`` (supervised by poses) in the
        full phase without a pose loss.
    """
    loss = config.loss
    if phase == "pretrain" and config.get("pretrain_loss"):
        loss = config.pretrain_loss
    if loss not in LOSSES:
        raise UserError(f"unknown loss {loss!r}; choose one of {LOSSES}")
    if phase == "full" and config.model.get("detector_loss") == "match" and "pose" not in loss:
        raise UserError(f"model.detector_loss='match' is supervised by poses and needs loss "
                        f"'pose' or 'weak+pose' (got {loss!r}); for the weak loss alone use "
                        f"--set model.detector_loss=weak")
    return loss


def phase_steps(config: ml_collections.ConfigDict, phase: str, steps_per_epoch: int) -> int:
    """Steps of ``phase``: ``config.<phase>_steps`` when > 0, else ``ceil(epochs * steps/epoch)``
    with ``config.<phase>_epochs`` (paper: about 2 epochs of pretraining, Sec. 4)."""
    steps = int(config.get(f"{phase}_steps", -1))
    if steps > 0:
        return steps
    epochs = float(config.get(f"{phase}_epochs", 0.0))
    return max(0, math.ceil(epochs * steps_per_epoch))
