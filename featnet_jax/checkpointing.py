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
"""
from __future__ import annotations

import logging
import os
from pathlib import Path
from typing import Any

import jax
import numpy as np
import orbax.checkpoint as ocp
from flax import serialization
from orbax.checkpoint.checkpoint_managers import preservation_policy as pp

from featnet_jax.config import FeatNetConfig
from featnet_jax.errors import CheckpointError

PHASES = ("pretrain", "full")
#: meta key holding the validation FPR@95 of a checkpoint (absent when not validated there).
METRIC = "fpr95"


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
        found = [base / p for p in ("full", "pretrain") if (base / p).is_dir()]
        if found:
            return found
    if any(c.name.isdigit() for c in path.iterdir()):
        return [path]
    return []


def restore_variables(workdir: str | os.PathLike, which: str = "best"
                      ) -> tuple[dict[str, Any], FeatNetConfig]:
    """Variables and config of a training run: the best checkpoint (lowest validation FPR@95)
    of its last phase, else its latest.

    Args:
      workdir: a training workdir, its ``checkpoints/`` folder, a phase folder, or one step
        folder (``.../full/1200``).
      which: ``"best"`` (falls back to latest when no checkpoint was validated) or ``"latest"``.

    Returns:
      ``({'params': ..., 'batch_stats': ...}`` of NumPy arrays, ``FeatNetConfig``).
    """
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
            s = step
            if s is None:
                s = ckpt.best_step() if which == "best" else None
                s = ckpt.latest_step() if s is None else s
            if s is None:
                continue
            state, meta = ckpt.restore_raw(s)
        finally:
            ckpt.close()
        ts = state["train_state"]
        variables = {"params": ts["params"], "batch_stats": ts.get("batch_stats", {})}
        variables = jax.tree_util.tree_map(np.asarray, variables)
        config = FeatNetConfig.from_dict(meta["model_config"])
        logging.info("restored %s step %d (phase %s)", d, s, meta.get("phase"))
        return variables, config
    raise CheckpointError(f"{path}: no training checkpoint found (expected "
                          f"checkpoints/full/<step> or checkpoints/pretrain/<step>)")
