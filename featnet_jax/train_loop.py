"""The training loop of 3DFeat-Net: two phases, validation, checkpoints, resume, logging.

``train_and_evaluate(config, workdir)`` runs the original's schedule (paper Sec. 4;
REFERENCE.md "Training protocol"):

1. ``pretrain``: no detector outputs (uniform attention, no rotation of the clusters) and no
   Rotate1D augmentation, about 2 epochs;
2. ``full``: the detector freshly initialised, the descriptor (parameters and BatchNorm
   statistics) taken from the end of phase 1, all augmentations.

State that a restart needs is all in the checkpoints (``featnet_jax.checkpointing``): the train
state (step, parameters, optimiser state, BatchNorm statistics) and the base RNG key. The batch
of step ``s`` is ``pipeline.batch_at(s)`` and its key ``fold_in(base_key, s)``, both functions
of the step only, so a run killed at any point and restarted continues exactly from its last
checkpoint: the final parameters equal those of an uninterrupted run.

The batch is sharded over all ``jax.devices()`` on a ``'data'`` axis and the state replicated
(``featnet_jax.sharding``); the same jitted step runs on one device or many.

Each phase is a thin loop (as Flax's ``examples/ogbg_molpcba/train.py``): the train step, then
one call each for evaluate, log and checkpoint when due (``_PeriodicActions``). What the loop
uses lives beside it: the config read in ``train_config``, the optimiser in ``optim``, the
warm start of phase 2 in ``warm_start``, the validation evaluator in
``evaluation.cluster_validation`` and the metric logger in ``metric_writer``.

Outputs in ``workdir``: ``config.json`` (the resolved config), ``checkpoints/{pretrain,full}/``,
``metrics.jsonl`` (one JSON object per logged step: ``phase``, ``step``, ``global_step`` and the
scalars) and TensorBoard event files in ``tensorboard/`` (``tensorboard --logdir WORKDIR``).
"""
from __future__ import annotations

import functools
import json
import logging
import math
import os
import time
import warnings
from pathlib import Path
from typing import Any

import jax
import jax.numpy as jnp
import ml_collections
import numpy as np
import optax
from tqdm import tqdm

from featnet_jax import sharding as shd
from featnet_jax.checkpointing import PhaseCheckpointer, phase_dir
from featnet_jax.config import PHASES, FeatNetConfig
from featnet_jax.datasets import get_dataset
from featnet_jax.datasets.pipeline import PipelineConfig, TripletPipeline
from featnet_jax.datasets.validation_source import config_validation_source
from featnet_jax.errors import CheckpointError, UserError
from featnet_jax.sim.completion import unfinished_message
from featnet_jax.evaluation.cluster_validation import ClusterValidation
from featnet_jax.metric_writer import MetricLogger
from featnet_jax.optim import make_optimizer
from featnet_jax.packing import dense_fraction, plan_tiers
from featnet_jax.train_config import model_config, phase_loss, phase_steps
from featnet_jax.training import (TrainState, batch_cluster_counts, create_train_state,
                                  make_train_step)
from featnet_jax.warm_start import warm_start_full

log = logging.getLogger(__name__)


class TrainingDivergedError(UserError, FloatingPointError):
    """The loss (or gradient) became NaN/Inf; the last good checkpoint is kept."""


def make_pipeline(config: ml_collections.ConfigDict, dataset, phase: str, process_rows=True):
    """The phase's ``TripletPipeline``: Rotate1D only in the full phase (paper Sec. 4); the data
    seed is the run's seed plus the phase index, so the two phases see different orders."""
    pc = PipelineConfig(
        batch_size=int(config.batch_size), num_points=int(config.num_points),
        crop_radius=float(config.crop_radius), rotate_1d=(phase == "full"),
        seed=int(config.seed) + PHASES.index(phase), prefetch=int(config.prefetch),
        num_threads=int(config.num_workers), augment_order=str(config.augment_order),
        anchor_as_positive=bool(config.anchor_as_positive),
        balance=str(config.get("balance", "none")))
    return TripletPipeline(dataset, pc)


# ---- the loop ---------------------------------------------------------------------------------

def _scalars(metrics: dict) -> dict[str, float]:
    out = {}
    for k, v in jax.device_get(metrics).items():
        a = np.asarray(v)
        if a.size == 1:
            out[k] = float(a)
    return out


def _finite(scalars: dict[str, float]) -> bool:
    return all(math.isfinite(v) for v in scalars.values())


_INITIAL_VARIABLES: dict = {}


def _initial_state(cfg: FeatNetConfig, key, tx, num_points: int):
    """``training.create_train_state(key, cfg, tx, num_points)``, its variables memoised per
    process (host copies): the initialisation is compiled anew on every call, which dominates
    short runs and tests that restart in-process. The optimiser state is made fresh by ``tx``."""
    k = (cfg, tuple(np.asarray(jax.random.key_data(key)).ravel().tolist()), num_points)
    if k not in _INITIAL_VARIABLES:
        while len(_INITIAL_VARIABLES) >= 4:
            _INITIAL_VARIABLES.pop(next(iter(_INITIAL_VARIABLES)))
        _INITIAL_VARIABLES[k] = jax.device_get(create_train_state(key, cfg, tx, num_points))
    host = _INITIAL_VARIABLES[k]
    params = jax.tree_util.tree_map(jnp.asarray, host.params)
    return host.replace(step=0, params=params, tx=tx, opt_state=tx.init(params),
                        batch_stats=jax.tree_util.tree_map(jnp.asarray, host.batch_stats))


#: the least fraction of the dense rows the tiers must save to be used (compile time ~2-3x)
MIN_PACKED_SAVING = 0.1


@functools.lru_cache(maxsize=8)
def _train_step_fn(cfg: FeatNetConfig, mode: str, loss: str, trainable: str = "all",
                   tiers: tuple | None = None):
    """``training.make_train_step``, compiled once per process for each (config, mode, loss,
    trainable, tiers)."""
    return make_train_step(cfg, mode=mode, loss=loss, trainable=trainable, tiers=tiers)


def plan_packing(config: ml_collections.ConfigDict, pipeline, cfg: FeatNetConfig, loss: str,
                 base_rng: jax.Array, mesh) -> tuple | None:
    """Tier sizes for the clusters packed by occupancy (``featnet_jax.packing``), planned from
    the cluster counts of the phase's first ``packing.calibration_batches`` batches (the same
    batches and keys on every resume, so the same compiled step); None when packing is off
    (``packing.enabled``), the mesh has several devices (the packing sorts all clusters of the
    batch, a cross-device gather), or the tiers would save less than ``MIN_PACKED_SAVING`` of
    the rows (not worth the longer compile).
    """
    pk = config.get("packing")
    if pk is None or not pk.get("enabled", False):
        return None
    if mesh.size > 1:
        log.info("packing: off on a mesh of %d devices (dense layout)", mesh.size)
        return None
    use_pose = "pose" in loss
    counts = np.stack([
        np.asarray(batch_cluster_counts(pipeline.batch_at(i), jax.random.fold_in(base_rng, i),
                                        cfg, use_pose)).ravel()
        for i in range(max(1, int(pk.calibration_batches)))])
    try:
        tiers = plan_tiers(counts, cfg.nsample, step=int(pk.step), margin=float(pk.margin))
    except ValueError as e:
        raise UserError(f"config.packing: {e}") from None
    frac = dense_fraction(tiers, cfg.nsample)
    log.info("packing: %d clusters of %d slots, mean %.1f points: tiers %s, %.3f of the dense "
             "rows", counts.shape[1], cfg.nsample, counts.mean(), tiers, frac)
    return tiers if frac <= 1.0 - MIN_PACKED_SAVING else None


def _phase_start(config: ml_collections.ConfigDict, workdir: Path, phase: str, num_steps: int,
                 ckpt: PhaseCheckpointer):
    """The state a phase starts from: its latest checkpoint (a resumed run), else a fresh state
    (the full phase warm-started, ``warm_start.warm_start_full``).

    Returns:
      ``(state, base_rng, start, schedule, meta)``: the host train state, the base key of the
      step keys, the step to continue from, the learning-rate schedule and the checkpoints' meta.
    Raises:
      CheckpointError: the checkpoints were written with another model config.
    """
    cfg = model_config(config)
    tx, schedule = make_optimizer(config.optimizer, num_steps)
    init_key, base_rng = jax.random.split(
        jax.random.fold_in(jax.random.key(int(config.seed)), PHASES.index(phase)))
    state = _initial_state(cfg, init_key, tx, int(config.num_points))
    meta = {"phase": phase, "num_steps": int(num_steps),
            "model_config": json.loads(json.dumps(cfg.to_dict())),
            "loss": phase_loss(config, phase)}
    start = ckpt.latest_step()
    if start is None:
        if phase == "full":
            state = warm_start_full(config, workdir, state)
        return state, base_rng, 0, schedule, meta
    state, base_rng, old = ckpt.restore(start, state)
    log.info("%s: resuming from step %d of %d (%s)", phase, start, num_steps, ckpt.directory)
    if old.get("model_config") != meta["model_config"]:
        raise CheckpointError(f"{ckpt.directory}: checkpoints were written with another model "
                              f"config; use a fresh --workdir")
    return state, base_rng, start, schedule, meta


def _train_step(step_fn, state: TrainState, batch: dict[str, np.ndarray], key: jax.Array,
                rows: slice, mesh) -> tuple[TrainState, dict[str, float]]:
    """One step on this process's rows of ``batch`` (sharded over ``mesh``): the new state and
    the step's scalar metrics on the host."""
    local = {k: v[rows] for k, v in batch.items()}
    new_state, metrics = step_fn(state, shd.shard_batch(local, mesh), key)
    return new_state, _scalars(metrics)


def _check_finite(scalars: dict[str, float], phase: str, step: int,
                  ckpt: PhaseCheckpointer) -> None:
    """Raise :class:`TrainingDivergedError` when a metric of ``step`` (1-based) is NaN/Inf."""
    if _finite(scalars):
        return
    bad = {k: v for k, v in scalars.items() if not math.isfinite(v)}
    ckpt.wait()
    last = ckpt.latest_step()
    raise TrainingDivergedError(
        f"{phase} step {step}: non-finite training metrics {bad}; stopped without "
        f"saving this state. The last good checkpoint is "
        f"{'step ' + str(last) if last is not None else 'none'} in {ckpt.directory}; "
        f"lower the learning rate (--set optimizer.lr=...) or clip the gradients "
        f"(--set optimizer.grad_clip_norm=...)")


class _PeriodicActions:
    """What follows each train step of a phase, each action when it is due (as the periodic
    actions of Flax's ``examples/ogbg_molpcba/train.py``): :meth:`evaluate` (validation FPR@95,
    every ``eval_every_steps`` and at the phase's end), :meth:`log` (the means of the step
    scalars since the last line, every ``log_every_steps``, at the stop and with each
    validation) and :meth:`checkpoint` (every ``checkpoint_every_steps``, at the phase's end,
    with each validation and at the stop when ``save_at_stop``).

    Args:
      end: the step the phase stops after this time (``num_steps``, or earlier at the run's
        ``stop_at_step``).
      summary: the phase's summary, given ``last_fpr95`` and ``fpr95_curve``.
    """

    def __init__(self, config: ml_collections.ConfigDict, phase: str, num_steps: int,
                 offset: int, start: int, end: int, save_at_stop: bool, progress: bool,
                 validation: ClusterValidation | None, logger: MetricLogger,
                 ckpt: PhaseCheckpointer, schedule: optax.Schedule, pipeline: TripletPipeline,
                 base_rng: jax.Array, meta: dict[str, Any], summary: dict[str, Any]):
        self.phase, self.num_steps, self.offset, self.end = phase, num_steps, offset, end
        self.save_at_stop = save_at_stop
        self.validation = (None if validation is None
                           else validation.with_rotation(phase == "full"))
        self.logger, self.ckpt, self.schedule, self.pipeline = logger, ckpt, schedule, pipeline
        self.base_rng, self.meta, self.summary = base_rng, meta, summary
        self.every_log = max(1, int(config.log_every_steps))
        self.every_ckpt = max(1, int(config.checkpoint_every_steps))
        self.every_eval = int(config.eval_every_steps)
        self.bar = tqdm(total=num_steps, initial=start, desc=phase, unit="step",
                        dynamic_ncols=True, disable=not (progress and jax.process_index() == 0),
                        smoothing=0.1)
        self.acc: dict[str, list[float]] = {}
        self.t_last = time.perf_counter()

    def record(self, scalars: dict[str, float]) -> None:
        """Keep a step's scalars for the next log line; advance the progress bar."""
        for k, v in scalars.items():
            self.acc.setdefault(k, []).append(v)
        self.bar.update(1)
        self.bar.set_postfix(loss=f"{scalars.get('loss', float('nan')):.4f}", refresh=False)

    def evaluate(self, step: int, state: TrainState) -> dict[str, float] | None:
        """Validation metrics after ``step`` when due, else None."""
        if self.validation is None or not (
                (self.every_eval > 0 and step % self.every_eval == 0) or step == self.num_steps):
            return None
        val = self.validation.run({"params": state.params, "batch_stats": state.batch_stats})
        self.summary["last_fpr95"] = val["fpr95"]
        self.summary.setdefault("fpr95_curve", []).append((self.offset + step, val["fpr95"]))
        self.bar.write(f"{self.phase} step {step}: validation FPR@95 = {val['fpr95']:.4f} "
                       f"({self.validation.num_pairs} pairs)")
        return val

    def log(self, step: int, state: TrainState, val: dict[str, float] | None) -> None:
        """A line of ``metrics.jsonl`` (and TensorBoard) after ``step`` when due."""
        if not (step % self.every_log == 0 or step == self.end or val is not None):
            return
        now = time.perf_counter()
        out = {k: float(np.mean(v)) for k, v in self.acc.items()}
        out["learning_rate"] = float(self.schedule(int(state.step) - 1))
        out["steps_per_s"] = (len(next(iter(self.acc.values()), [0]))
                              / max(now - self.t_last, 1e-9))
        out["data_wait_s"] = float(self.pipeline.wait_time)
        if val is not None:
            out.update(val)
        self.logger.write(self.phase, step, self.offset + step, out)
        self.acc, self.t_last = {}, now

    def checkpoint(self, step: int, state: TrainState, val: dict[str, float] | None) -> None:
        """A checkpoint after ``step`` when due (with its validation FPR@95, if measured)."""
        if (step % self.every_ckpt == 0 or step == self.num_steps or val is not None
                or (step == self.end and self.save_at_stop)):
            self.ckpt.save(step, state, self.base_rng, self.meta,
                           fpr95=None if val is None else val["fpr95"])

    def close(self) -> None:
        self.bar.close()
        self.logger.close()


def _run_phase(config, workdir: Path, phase: str, num_steps: int, offset: int, dataset,
               mesh, validation, logger_factory, stop_at_step, save_at_stop, progress
               ) -> dict[str, Any]:
    """Run ``phase`` from its latest checkpoint (or its start) to step ``num_steps``, or to
    the run's global ``stop_at_step``; ``offset`` is the global step of its step 0. Returns the
    phase's summary (steps, final loss, FPR@95 curve, packing tiers, final state)."""
    ckpt = PhaseCheckpointer(phase_dir(workdir, phase), keep=int(config.keep_checkpoints))
    summary = {"phase": phase, "num_steps": num_steps}
    start = ckpt.latest_step()
    if start is not None and start >= num_steps:
        log.info("%s: already complete (%d steps)", phase, num_steps)
        ckpt.close()
        summary.update(start_step=int(start), final_step=int(start))
        return summary
    actions = None
    try:
        state, base_rng, start, schedule, meta = _phase_start(config, workdir, phase, num_steps,
                                                              ckpt)
        summary["start_step"] = int(start)
        cfg = model_config(config)
        state = shd.replicate(state, mesh)
        pipeline = make_pipeline(config, dataset, phase)
        tiers = plan_packing(config, pipeline, cfg, meta["loss"], base_rng, mesh)
        summary["tiers"] = tiers
        step_fn = _train_step_fn(cfg, phase, meta["loss"],
                                 config.optimizer.get("trainable", "all"), tiers)
        rows = shd.process_batch_slice(int(config.batch_size))
        end = num_steps
        if stop_at_step is not None:
            end = min(end, max(start, stop_at_step - offset))
        actions = _PeriodicActions(config, phase, num_steps, offset, start, end, save_at_stop,
                                   progress, validation, logger_factory(offset + start), ckpt,
                                   schedule, pipeline, base_rng, meta, summary)
        step, loss = start, None
        for batch in pipeline.iterate(start_step=start, num_steps=end - start):
            new_state, scalars = _train_step(step_fn, state, batch,
                                             jax.random.fold_in(base_rng, step), rows, mesh)
            _check_finite(scalars, phase, step + 1, ckpt)
            state, step, loss = new_state, step + 1, scalars.get("loss", float("nan"))
            actions.record(scalars)
            val = actions.evaluate(step, state)
            actions.log(step, state, val)
            actions.checkpoint(step, state, val)
        summary["final_loss"] = None if loss is None else float(loss)
    finally:
        if actions is not None:
            actions.close()
        ckpt.close()
    summary["final_step"] = int(step)
    summary["state"] = state
    return summary


def _save_config(config, workdir: Path) -> None:
    path = workdir / "config.json"
    text = config.to_json_best_effort(indent=2, sort_keys=True)
    if path.exists() and path.read_text() != text:
        log.warning("%s differs from this run's config; the old one is kept as config.prev.json",
                    path)
        os.replace(path, workdir / "config.prev.json")
    path.write_text(text)


def train_and_evaluate(config: ml_collections.ConfigDict, workdir: str | os.PathLike,
                       phase: str = "both", stop_at_step: int | None = None,
                       save_at_stop: bool = True, progress: bool = True) -> dict[str, Any]:
    """Train 3DFeat-Net as ``config`` says, in ``workdir`` (resuming from its checkpoints).

    Args:
      config: a training config (``configs/<dataset>.py``), with ``config.data_dir`` set.
      workdir: output folder; a restarted call with the same folder resumes from its latest
        checkpoint.
      phase: ``"pretrain"``, ``"full"`` or ``"both"`` (phase 1 then phase 2).
      stop_at_step: stop after this *global* step (phase-1 steps count first), e.g. to split a
        long run into several commands; a checkpoint is saved there when ``save_at_stop``.
      save_at_stop: False simulates a kill at ``stop_at_step`` (tests of resuming).
      progress: show the tqdm progress bar.

    Returns:
      A summary: per phase its steps, final loss, FPR@95 curve and final train state.

    Raises:
      TrainingDivergedError: the loss became NaN/Inf (the last good checkpoint is kept).
      UserError: bad config or data (DatasetError, CheckpointError are UserErrors).
    """
    if phase not in (*PHASES, "both"):
        raise UserError(f"--phase must be pretrain, full or both, got {phase!r}")
    if not config.data_dir:
        raise UserError("no dataset folder: pass --data_dir=FOLDER")
    workdir = Path(workdir).absolute()
    workdir.mkdir(parents=True, exist_ok=True)
    is_main = jax.process_index() == 0
    cfg = model_config(config)
    phase_loss(config, "pretrain"), phase_loss(config, "full")
    if is_main:
        _save_config(config, workdir)

    if unfinished_message(config.data_dir):   # an interrupted make_synthetic run
        raise UserError(unfinished_message(config.data_dir))
    dataset = get_dataset(config.dataset, config.data_dir)
    if "pose" in config.loss and not getattr(dataset, "has_poses", False):
        raise UserError(f"{config.data_dir}: loss {config.loss!r} needs exact poses "
                        f"(train/poses.txt, written by the simulator); for the weak loss alone "
                        f"use --set loss=weak --set model.detector_loss=weak")
    mesh = shd.make_mesh()
    shd.check_batch_size(int(config.batch_size), mesh)
    steps_per_epoch = max(1, len(dataset.valid_anchors()) // int(config.batch_size))
    lengths = {p: phase_steps(config, p, steps_per_epoch) for p in PHASES}
    phases = PHASES if phase == "both" else (phase,)

    validation = None
    # never a test set (datasets/validation_source.py); a bad val_dir is an error, not a warning
    source = config_validation_source(config)
    no_validation = "no validation FPR@95 (which='best' exports the latest checkpoint)"
    if source.pairs is None:
        warnings.warn(f"{no_validation}: {source.description}")
    elif int(config.get("eval_num_pairs", 0)) >= 0:
        try:
            validation = ClusterValidation(source.pairs, cfg, int(config.eval_num_pairs),
                                           int(config.eval_batch_size), int(config.seed))
            log.info("validation: %d pairs from %s", validation.num_pairs, source.description)
        except UserError as e:
            warnings.warn(f"{no_validation}: validation disabled: {e}")

    log.info("devices: %d x %s; phases %s; steps %s", mesh.devices.size,
             jax.devices()[0].platform, phases, {p: lengths[p] for p in phases})
    summary: dict[str, Any] = {"workdir": str(workdir), "phases": {}}
    for p in phases:
        offset = lengths["pretrain"] if p == "full" else 0
        if stop_at_step is not None and stop_at_step <= offset and p == "full":
            break
        res = _run_phase(config, workdir, p, lengths[p], offset, dataset, mesh, validation,
                         lambda g: MetricLogger(workdir, g, enabled=is_main),
                         stop_at_step, save_at_stop, progress)
        summary["phases"][p] = res
        if res["final_step"] < lengths[p]:
            break   # stopped early
    return summary
