"""Orbax checkpoints of a training run, and the variables of its best/latest checkpoint.

Layout of a run's workdir::

    workdir/checkpoints/pretrain/<step>/{state,meta}   phase 1
    workdir/checkpoints/full/<step>/{state,meta}       phase 2

``state`` holds the train state as a state dict (step, params, opt_state, batch_stats) and the
base RNG key; ``meta`` (JSON) the phase, step, FeatNetConfig, validation FPR@95 (if measured at
that step) and the number of steps of the phase. Each phase keeps its last ``keep`` checkpoints
plus the one with the lowest validation FPR@95 (an Orbax ``AnyPreservationPolicy`` of
``LatestN`` and ``BestN``). Saves are atomic: a process killed while saving leaves only a
temporary folder that Orbax ignores, so the latest complete checkpoint stays the one restored.

Validation never uses a test set (:mod:`featnet_jax.datasets.validation_source`): a run without
a validation set records no FPR@95, and ``which="best"`` then restores its latest checkpoint,
with a warning.
"""
from __future__ import annotations

import logging
import os
import warnings
from pathlib import Path
from typing import Any, NamedTuple

import jax
import numpy as np
import orbax.checkpoint as ocp
from flax import serialization
from orbax.checkpoint.checkpoint_managers import preservation_policy as pp

from featnet_jax.config import PHASES, FeatNetConfig
from featnet_jax.errors import CheckpointError

#: meta key holding the validation FPR@95 of a checkpoint (absent when not validated there).
METRIC = "fpr95"
#: Checkpoint choices of :func:`restore_selected` (``export_weights --which``).
WHICH = ("best", "latest")
#: ``Selection.selected_by`` when ``"best"`` fell back to the latest checkpoint.
NO_VALIDATION = "latest, no validated checkpoint"


def phase_dir(workdir: str | os.PathLike, phase: str) -> Path:
    """``workdir/checkpoints/<phase>``."""
    return Path(workdir).absolute() / "checkpoints" / phase


class PhaseCheckpointer:
    """An Orbax ``CheckpointManager`` for one phase of a run.

    Args:
      directory: the phase's folder (``phase_dir(workdir, phase)``).
      keep: the last ``keep`` checkpoints are kept, plus the best by validation FPR@95.
      async_save: write in a background thread (``wait()`` before reading or exiting).
    """

    def __init__(self, directory: str | os.PathLike, keep: int = 3, async_save: bool = True):
        self.directory = Path(directory).absolute()
        policy = pp.AnyPreservationPolicy([
            pp.LatestN(n=max(1, int(keep))),
            pp.BestN(get_metric_fn=lambda m: m[METRIC], reverse=True, n=1,
                     keep_checkpoints_without_metrics=False),
        ])
        options = ocp.CheckpointManagerOptions(
            preservation_policy=policy, enable_async_checkpointing=async_save, create=True,
            cleanup_tmp_directories=True)
        self.manager = ocp.CheckpointManager(self.directory, options=options)

    # ---- queries --------------------------------------------------------------------------
    def all_steps(self) -> list[int]:
        return sorted(self.manager.all_steps())

    def latest_step(self) -> int | None:
        return self.manager.latest_step()

    def read_meta(self, step: int) -> dict[str, Any]:
        return dict(self.manager.restore(step, args=ocp.args.Composite(
            meta=ocp.args.JsonRestore()))["meta"])

    def best_step(self) -> int | None:
        """The step with the lowest recorded FPR@95 (None when no checkpoint was validated)."""
        best, best_v = None, np.inf
        for s in self.all_steps():
            v = self.read_meta(s).get(METRIC)
            if v is not None and np.isfinite(v) and v < best_v:
                best, best_v = s, v
        return best

    # ---- save / restore -------------------------------------------------------------------
    def save(self, step: int, train_state: Any, rng: jax.Array, meta: dict[str, Any],
             fpr95: float | None = None) -> None:
        """Save ``train_state`` (a flax TrainState), the base key ``rng`` and ``meta`` at ``step``.

        A step that is already saved is skipped (Orbax requires increasing steps).
        """
        if step in self.manager.all_steps():
            return
        meta = dict(meta, step=int(step))
        metrics = None
        if fpr95 is not None and np.isfinite(fpr95):
            meta[METRIC] = float(fpr95)
            metrics = {METRIC: float(fpr95)}
        # the key as a host NumPy array: a process-local jax.Array cannot be saved multi-host
        state = {"train_state": serialization.to_state_dict(train_state),
                 "rng": np.asarray(jax.random.key_data(rng))}
        self.manager.save(int(step), args=ocp.args.Composite(
            state=ocp.args.StandardSave(state), meta=ocp.args.JsonSave(meta)),
            metrics=metrics, force=True)

    def restore(self, step: int, train_state: Any) -> tuple[Any, jax.Array, dict[str, Any]]:
        """Restore ``step`` into the structure (and shardings) of ``train_state``.

        Returns:
          (train_state, rng key, meta).
        """
        target = {"train_state": serialization.to_state_dict(train_state),
                  "rng": np.asarray(jax.random.key_data(jax.random.key(0)))}
        abstract = jax.tree_util.tree_map(ocp.utils.to_shape_dtype_struct, target)
        try:
            out = self.manager.restore(step, args=ocp.args.Composite(
                state=ocp.args.StandardRestore(abstract), meta=ocp.args.JsonRestore()))
        except (ValueError, KeyError, TypeError) as e:
            raise CheckpointError(
                f"{self.directory / str(step)}: checkpoint does not fit this configuration "
                f"({type(e).__name__}: {e}); use a fresh --workdir or the config it was "
                f"trained with") from None
        state = serialization.from_state_dict(train_state, out["state"]["train_state"])
        rng = jax.random.wrap_key_data(np.asarray(out["state"]["rng"]))
        return state, rng, dict(out["meta"])

    def restore_raw(self, step: int) -> tuple[dict[str, Any], dict[str, Any]]:
        """``(state dict of arrays, meta)`` of ``step`` without a target structure.

        The arrays are placed on this process's first device whatever devices wrote them, so a
        checkpoint of a multi-device or multi-host run restores on a single CPU.
        """
        with ocp.StandardCheckpointer() as reader:
            md = reader.metadata(self.directory / str(step) / "state")
        tree = getattr(md, "item_metadata", md)
        dev = jax.sharding.SingleDeviceSharding(jax.local_devices()[0])
        abstract = jax.tree_util.tree_map(
            lambda m: jax.ShapeDtypeStruct(tuple(m.shape), m.dtype, sharding=dev), tree)
        out = self.manager.restore(step, args=ocp.args.Composite(
            state=ocp.args.StandardRestore(abstract), meta=ocp.args.JsonRestore()))
        return out["state"], dict(out["meta"])

    def wait(self) -> None:
        self.manager.wait_until_finished()

    def close(self) -> None:
        self.manager.wait_until_finished()
        self.manager.close()


def _find_phase_dirs(path: Path) -> list[Path]:
    """Phase checkpoint folders under ``path`` (a workdir, its checkpoints/ or a phase folder),
    the full phase first."""
    for base in (path / "checkpoints", path):
        found = [base / p for p in reversed(PHASES) if (base / p).is_dir()]
        if found:
            return found
    if any(c.name.isdigit() for c in path.iterdir()):
        return [path]
    return []


class Selection(NamedTuple):
    """The checkpoint :func:`restore_selected` restored.

    Attributes:
      directory: the phase folder (``.../checkpoints/full``).
      step: the step within the phase.
      selected_by: ``"step"`` (a step folder was given), ``"fpr95"`` (lowest validation
        FPR@95), ``"latest"`` (asked for), or ``"latest, no validated checkpoint"`` (``"best"``
        asked for, but the run had no validation, e.g. real Oxford data without ``val_dir``).
      fpr95: the checkpoint's validation FPR@95, or None.
    """

    directory: Path
    step: int
    selected_by: str
    fpr95: float | None


def _select_step(ckpt: PhaseCheckpointer, which: str) -> tuple[int | None, str]:
    """``(step, selected_by)`` of one phase (step None when the phase has no checkpoint)."""
    latest = ckpt.latest_step()
    if which == "latest" or latest is None:
        return latest, "latest"
    best = ckpt.best_step()
    if best is not None:
        return best, "fpr95"
    warnings.warn(f"{ckpt.directory}: which='best' but no checkpoint has a validation FPR@95 "
                  "(the run had no validation set; see the training config's val_dir); using "
                  f"the latest, step {latest}", stacklevel=3)
    return latest, NO_VALIDATION


def restore_selected(workdir: str | os.PathLike, which: str = "best"
                     ) -> tuple[dict[str, Any], FeatNetConfig, Selection]:
    """Variables and config of a training run's checkpoint, and which one it was.

    Args:
      workdir: a training workdir, its ``checkpoints/`` folder, a phase folder, or one step
        folder (``.../full/1200``).
      which: ``"best"``: the lowest validation FPR@95 of the last phase; when no checkpoint of
        it was validated (the run had no validation set: selection never uses a test set), the
        latest, with a warning. ``"latest"``: the latest of the last phase. Ignored for a step
        folder.

    Returns:
      ``({'params': ..., 'batch_stats': ...}`` of NumPy arrays, ``FeatNetConfig``,
      :class:`Selection`).
    """
    if which not in WHICH:
        raise CheckpointError(f"which={which!r}: choose one of {', '.join(WHICH)}")
    path = Path(workdir).absolute()
    if not path.is_dir():
        raise CheckpointError(f"{path}: checkpoint folder not found")
    step = None
    if (path / "state").is_dir() and (path / "meta").exists() and path.name.isdigit():
        dirs, step = [path.parent], int(path.name)
    else:
        dirs = _find_phase_dirs(path)
    for d in dirs:
        ckpt = PhaseCheckpointer(d, async_save=False)
        try:
            s, by = (step, "step") if step is not None else _select_step(ckpt, which)
            if s is None:
                continue
            state, meta = ckpt.restore_raw(s)
        finally:
            ckpt.close()
        ts = state["train_state"]
        variables = {"params": ts["params"], "batch_stats": ts.get("batch_stats", {})}
        variables = jax.tree_util.tree_map(np.asarray, variables)
        config = FeatNetConfig.from_dict(meta["model_config"])
        logging.info("restored %s step %d (phase %s, by %s)", d, s, meta.get("phase"), by)
        return variables, config, Selection(d, int(s), by, meta.get(METRIC))
    raise CheckpointError(f"{path}: no training checkpoint found (expected "
                          f"checkpoints/full/<step> or checkpoints/pretrain/<step>)")


def restore_variables(workdir: str | os.PathLike, which: str = "best"
                      ) -> tuple[dict[str, Any], FeatNetConfig]:
    """Variables and config of a training run: :func:`restore_selected` without the selection.

    ``which="best"`` is the lowest validation FPR@95 of the last phase, else (no validation
    set) the latest with a warning; ``"latest"`` the latest.
    """
    variables, config, _ = restore_selected(workdir, which)
    return variables, config
