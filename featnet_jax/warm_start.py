"""Warm start of the full phase: the descriptor (or the whole network) of an earlier run.

The paper's phase 2 starts from the descriptor trained in phase 1 with a freshly initialised
detector (Sec. 4; REFERENCE.md "Training protocol"). ``config.init_from`` names another run,
a weights file or the name of shipped weights (``default``, ...) to start from instead, and
``config.init_parts = "all"`` takes its whole network (to continue a run under a changed
setting such as ``model.orientation``, or to fine-tune shipped weights: ``experiments.train
--init_from=NAME``).
"""
from __future__ import annotations

import logging
from pathlib import Path

import jax
import jax.numpy as jnp
import ml_collections
import numpy as np

from featnet_jax.checkpointing import phase_dir, restore_variables
from featnet_jax.errors import CheckpointError

log = logging.getLogger(__name__)

#: what ``init_parts`` may take from the earlier run.
INIT_PARTS = ("descriptor", "all")
#: ``FeatNetConfig`` fields that say what a network's parameters mean (its layers and how its
#: clusters are normalised and rotated): fine-tuning named weights (``experiments.train
#: --init_from``) takes these from the weights' config (:func:`init_model_fields`).
ARCHITECTURE_FIELDS = ("radius", "descriptor_dim", "detector_mlp", "detector_head",
                       "descriptor_mlp", "descriptor_mid", "bn_decay", "bn_epsilon",
                       "use_attention", "use_rotation", "orientation")


def resolve_init_source(init_from: str) -> Path:
    """``config.init_from`` as a path: an existing file or folder (a weights file or folder, a
    training run) as it is, else the shipped weights of that name
    (``featnet_jax/weights/NAME.msgpack``, ``pretrained.available_weights``).

    Raises:
      CheckpointError: neither a path nor a shipped name (the message lists the names).
    """
    from featnet_jax import pretrained   # the shipped weights' reader

    path = Path(init_from)
    if path.exists():
        return path
    if init_from in pretrained.available_weights():
        return pretrained.DEFAULT_WEIGHTS_DIR / (init_from + pretrained.WEIGHTS_SUFFIX)
    raise CheckpointError(
        f"init_from {init_from!r}: no such file or folder, and not the name of shipped weights "
        f"(shipped: {', '.join(pretrained.available_weights()) or 'none'})")


def init_model_fields(source: Path) -> dict:
    """The :data:`ARCHITECTURE_FIELDS` of the config of the weights at ``source`` (a ``.msgpack``
    file or a weights folder, as :func:`resolve_init_source` gives); ``{}`` for a training run,
    whose config this run is expected to share (its shapes are still checked)."""
    from featnet_jax import pretrained

    source = Path(source)
    if not (source.is_file() or (source / pretrained.WEIGHTS_FILE).is_file()):
        return {}
    _, cfg = pretrained.load_variables(source, check=False)
    values = cfg.to_dict()
    return {k: values[k] for k in ARCHITECTURE_FIELDS if k in values}


def _variables_of(path: Path) -> dict:
    """Variables of a weights file or weights folder (``pretrained.load_variables``), else the
    latest checkpoint of a training run."""
    from featnet_jax import pretrained   # the shipped weights' reader

    if path.is_file() or (path / pretrained.WEIGHTS_FILE).is_file():
        variables, _ = pretrained.load_variables(path)
        return variables
    variables, _ = restore_variables(path, which="latest")
    return variables


def init_from_run(path: Path, state, parts: str = "descriptor"):
    """``state`` with the parameters and BN statistics of the run at ``path``: the descriptor's
    (``parts="descriptor"``, the paper's phase 2), or the whole network's (``parts="all"``).

    Args:
      path: a workdir, its ``checkpoints/``, a phase folder or a weights file
        (``checkpointing.restore_variables``); its latest checkpoint is read.
      state: the fresh ``training.TrainState`` of this run.
      parts: one of :data:`INIT_PARTS`.
    Raises:
      CheckpointError: a bad ``parts``, or weights whose shapes do not fit this config.
    """
    if parts not in INIT_PARTS:
        raise CheckpointError(f"init_parts must be 'descriptor' or 'all', got {parts!r}")
    variables = _variables_of(Path(path))
    params = dict(state.params)
    stats = dict(state.batch_stats)
    for name in (("descriptor",) if parts == "descriptor" else tuple(params)):
        params[name] = variables["params"][name]
        if name in variables["batch_stats"]:
            stats[name] = variables["batch_stats"][name]
    fresh = jax.tree_util.tree_map(np.shape, state.params)
    loaded = jax.tree_util.tree_map(np.shape, params)
    if fresh != loaded:
        raise CheckpointError(f"{path}: the {parts} of that run does not fit this config "
                              f"(different descriptor_dim or layer widths)")
    params = jax.tree_util.tree_map(jnp.asarray, params)
    stats = jax.tree_util.tree_map(jnp.asarray, stats)
    return state.replace(params=params, batch_stats=stats)


def warm_start_full(config: ml_collections.ConfigDict, workdir: Path, state):
    """The fresh state of a full phase, initialised from ``config.init_from`` (a path or the
    name of shipped weights, :func:`resolve_init_source`; default: this run's pretrain
    checkpoints) as ``config.init_parts`` says; unchanged, with a warning, when this run has no
    pretrain checkpoint to start from."""
    src = config.get("init_from") or ""
    src = resolve_init_source(src) if src else phase_dir(workdir, "pretrain")
    if src.exists() and (not src.is_dir() or any(src.iterdir())):
        parts = config.get("init_parts") or "descriptor"
        state = init_from_run(src, state, parts)
        log.info("full: %s initialised from %s%s", parts, src,
                 ", detector fresh" if parts == "descriptor" else "")
        return state
    log.warning("full: no pretrain checkpoint in %s; the descriptor starts from random weights",
                src)
    return state
