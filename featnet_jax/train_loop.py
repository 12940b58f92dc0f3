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
from pathlib import Path
from typing import Any

import jax
import jax.numpy as jnp
import ml_collections
import numpy as np
import optax

from featnet_jax import sharding as shd
from featnet_jax.checkpointing import PhaseCheckpointer, phase_dir, restore_variables
from featnet_jax.config import TRAINABLE, FeatNetConfig
from featnet_jax.errors import CheckpointError, UserError

log = logging.getLogger(__name__)

PHASES = ("pretrain", "full")
LOSSES = ("weak", "pose", "weak+pose")


class TrainingDivergedError(UserError, FloatingPointError):
    """The loss (or gradient) became NaN/Inf; the last good checkpoint is kept."""


# ---- config -------------------------------------------------------------------------------

def model_config(config: ml_collections.ConfigDict) -> FeatNetConfig:
    """``FeatNetConfig`` from ``config.model`` (any FeatNetConfig field may be set there)."""
    try:
        return FeatNetConfig.from_dict(dict(config.model.to_dict()))
    except (ValueError, TypeError) as e:
        raise UserError(f"config.model: {e}") from None


def phase_loss(config: ml_collections.ConfigDict, phase: str) -> str:
    loss = config.loss
    if phase == "pretrain" and config.get("pretrain_loss"):
        loss = config.pretrain_loss
    if loss not in LOSSES:
        raise UserError(f"unknown loss {loss!r}; choose one of {LOSSES}")
    if phase == "full" and config.model.get("detector_loss") == "match" and "pose" not in loss:
        raise UserError(f"model.detector_loss='match' is supervised by poses and needs loss "
                        f"'pose' or 'weak+pose' (got {loss!r}); use model.detector_loss=weak "
                        f"for the weak loss alone")
    return loss


def phase_steps(config: ml_collections.ConfigDict, phase: str, steps_per_epoch: int) -> int:
    """Steps of ``phase``: ``config.<phase>_steps`` when > 0, else ``ceil(epochs * steps/epoch)``."""
    steps = int(config.get(f"{phase}_steps", -1))
    if steps > 0:
        return steps
    epochs = float(config.get(f"{phase}_epochs", 0.0))
    return max(0, math.ceil(epochs * steps_per_epoch))


def make_schedule(opt: ml_collections.ConfigDict, num_steps: int) -> optax.Schedule:
    """Learning rate against the optimiser's step count within a phase.

    ``constant`` (paper: 1e-5), ``cosine`` (decay to ``final_lr_fraction * lr`` at the phase's
    end) or ``step`` (times ``decay_rate`` every ``decay_every`` steps); an optional linear warmup
    of ``warmup_steps`` from ``lr / warmup_steps``.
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
    ``opt.trainable`` ("all", "detector" or "descriptor") freezes the other network."""
    schedule = make_schedule(opt, num_steps)
    name = opt.get("name", "adam")
    if name == "adam":
        tx = optax.adam(schedule)
    elif name == "adamw":
        tx = optax.adamw(schedule, weight_decay=float(opt.get("weight_decay", 0.0)))
    elif name == "sgd":
        tx = optax.sgd(schedule, momentum=0.9)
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


def make_pipeline(config: ml_collections.ConfigDict, dataset, phase: str, process_rows=True):
    """The phase's ``TripletPipeline``: Rotate1D only in the full phase (paper Sec. 4); the data
    seed is the run's seed plus the phase index, so the two phases see different orders."""
    from featnet_jax.datasets.pipeline import PipelineConfig, TripletPipeline
    pc = PipelineConfig(
        batch_size=int(config.batch_size), num_points=int(config.num_points),
        crop_radius=float(config.crop_radius), rotate_1d=(phase == "full"),
        seed=int(config.seed) + PHASES.index(phase), prefetch=int(config.prefetch),
        num_threads=int(config.num_workers))
    return TripletPipeline(dataset, pc)


# ---- validation: FPR@95 on cluster pairs --------------------------------------------------

def group_cluster(points: np.ndarray, radius: float, nsample: int) -> tuple[np.ndarray, bool]:
    """The cluster at the origin of a cluster file, as the network sees it.

    Args:
      points: (N, 3) float32, metres, centred at the keypoint (the origin).
      radius: r, metres (2.0).
      nsample: points per cluster.

    Returns:
      ``(grouped (nsample, 3) float32 = p / r, valid)``: the first ``nsample`` points within r of
      the origin in file order, padded by repeating the first (the ball-query semantics of
      ``grouping.ball_query`` without a key); zeros and ``valid=False`` for an empty ball.
    """
    d2 = np.einsum("ij,ij->i", points, points)
    inside = np.flatnonzero(d2 <= radius * radius)[:nsample]
    if inside.size == 0:
        return np.zeros((nsample, 3), np.float32), False
    idx = np.concatenate([inside, np.full(nsample - inside.size, inside[0])])
    return (points[idx] / radius).astype(np.float32), True


@functools.lru_cache(maxsize=8)
def _describe_fn(config: FeatNetConfig, rotate: bool):
    """Jitted ``(variables, grouped (M, ns, 3)) -> (M, d)`` descriptors at the cluster centres;
    with ``rotate`` the clusters are first turned into the detector's orientation (R(-theta),
    as ``grouping.group_points``)."""
    from featnet_jax.grouping import rotate_z
    from featnet_jax.model import FeatNet
    from featnet_jax.orientation import cluster_angles
    model = FeatNet(config)

    def describe(variables, grouped):
        if rotate:
            _, learned = model.apply(variables, grouped, False, method=FeatNet.detect)
            theta = cluster_angles(learned, grouped, None, config.orientation)
            grouped = rotate_z(grouped, -theta[..., None])
        return model.apply(variables, grouped, False, method=FeatNet.describe)

    return jax.jit(describe)


class ClusterValidation:
    """FPR@95 of descriptor distances on (a fixed subset of) ``clusters/`` (paper Table 1).

    The descriptor is computed at each cluster's centre (the origin) with r = ``config.radius``;
    in the full phase the clusters are first rotated into the detector's orientation at the
    centre. Batched: ``batch_size`` clusters per jitted call (the last batch padded).
    """

    def __init__(self, dataset, config: FeatNetConfig, num_pairs: int = 0, batch_size: int = 512,
                 seed: int = 0):
        pairs = dataset.cluster_pairs()
        if num_pairs and num_pairs < len(pairs):
            # the same number of matching and non-matching pairs where possible
            rng = np.random.default_rng(seed)
            lab = np.array([p[2] for p in pairs])
            pos, neg = np.flatnonzero(lab == 1), np.flatnonzero(lab == 0)
            n_pos = min(len(pos), max(num_pairs // 2, num_pairs - len(neg)))
            keep = np.concatenate([rng.choice(pos, n_pos, replace=False),
                                   rng.choice(neg, min(len(neg), num_pairs - n_pos),
                                              replace=False)])
            pairs = [pairs[i] for i in np.sort(keep)]
        grouped, labels = [], []
        for f0, f1, label in pairs:
            g0, v0 = group_cluster(dataset.load_cluster(f0)[:, :3], config.radius, config.nsample)
            g1, v1 = group_cluster(dataset.load_cluster(f1)[:, :3], config.radius, config.nsample)
            if v0 and v1:
                grouped += [g0, g1]
                labels.append(label)
        self.labels = np.asarray(labels, dtype=bool)
        if self.labels.all() or not self.labels.any():
            raise UserError(f"{dataset.root}/clusters: validation needs both matching and "
                            f"non-matching pairs with points within {config.radius} m")
        self.grouped = np.stack(grouped)                  # (2P, nsample, 3): pair i = rows 2i, 2i+1
        self.batch_size = int(batch_size)
        self.config = config

    @property
    def num_pairs(self) -> int:
        return int(self.labels.size)

    def _fn(self, rotate: bool):
        return _describe_fn(self.config, rotate)

    def descriptors(self, variables: dict, rotate: bool) -> np.ndarray:
        """``(2P, d)`` descriptors of all clusters (rows 2i and 2i+1 form pair i)."""
        fn = self._fn(rotate)
        variables = {"params": variables["params"], "batch_stats": variables["batch_stats"]}
        n, bs = len(self.grouped), self.batch_size
        out = []
        for i in range(0, n, bs):
            chunk = self.grouped[i:i + bs]
            pad = bs - len(chunk)
            if pad:
                chunk = np.concatenate([chunk, np.zeros((pad,) + chunk.shape[1:], chunk.dtype)])
            out.append(np.asarray(fn(variables, jnp.asarray(chunk)))[:bs - pad])
        return np.concatenate(out)

    def __call__(self, variables: dict, rotate: bool) -> dict[str, float]:
        from featnet_jax.evaluation.fpr import fpr95
        f = self.descriptors(variables, rotate)
        dist = np.linalg.norm(f[0::2] - f[1::2], axis=1)
        return {"fpr95": fpr95(dist[self.labels], dist[~self.labels]),
                "val_dist_match": float(dist[self.labels].mean()),
                "val_dist_nonmatch": float(dist[~self.labels].mean())}


# ---- logging --------------------------------------------------------------------------------

class MetricLogger:
    """Scalars to TensorBoard (``workdir/tensorboard``) and ``workdir/metrics.jsonl``.

    On resume, lines and events after the resumed step are dropped (they will be re-logged).
    Only process 0 writes.
    """

    def __init__(self, workdir: Path, resume_global_step: int, enabled: bool = True):
        self.enabled = enabled
        self.path = workdir / "metrics.jsonl"
        self.writer = None
        if not enabled:
            return
        if self.path.exists():
            keep = []
            for line in self.path.read_text().splitlines():
                try:
                    rec = json.loads(line)
                except json.JSONDecodeError:
                    continue   # a line cut by a kill
                if rec.get("global_step", 0) <= resume_global_step:
                    keep.append(line)
            self.path.write_text("".join(k + "\n" for k in keep))
        from tensorboardX import SummaryWriter
        self.writer = SummaryWriter(str(workdir / "tensorboard"),
                                    purge_step=resume_global_step + 1 if resume_global_step else None)

    def write(self, phase: str, step: int, global_step: int, scalars: dict[str, float]) -> None:
        if not self.enabled:
            return
        rec = {"phase": phase, "step": int(step), "global_step": int(global_step),
               "time": time.time()}
        rec.update({k: float(v) for k, v in scalars.items()})
        with open(self.path, "a") as f:
            f.write(json.dumps(rec) + "\n")
        for k, v in scalars.items():
            self.writer.add_scalar(f"{phase}/{k}", float(v), global_step)
        self.writer.flush()

    def close(self) -> None:
        if self.writer is not None:
            self.writer.close()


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


def _descriptor_from(path: Path, state, parts: str = "descriptor"):
    """``state`` with the parameters and BN statistics of the run at ``path``: the descriptor's
    (``parts="descriptor"``, the paper's phase 2), or the whole network's (``parts="all"``, to
    continue a run under a changed setting such as ``model.orientation``)."""
    if parts not in ("descriptor", "all"):
        raise CheckpointError(f"init_parts must be 'descriptor' or 'all', got {parts!r}")
    variables, _ = restore_variables(path, which="latest")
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


_INITIAL_VARIABLES: dict = {}


def _initial_state(cfg: FeatNetConfig, key, tx, num_points: int):
    """``training.create_train_state(key, cfg, tx, num_points)``, its variables memoised per
    process (host copies): the initialisation is compiled anew on every call, which dominates
    short runs and tests that restart in-process. The optimiser state is made fresh by ``tx``."""
    from featnet_jax.training import create_train_state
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
    from featnet_jax.training import make_train_step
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
    from featnet_jax.packing import dense_fraction, plan_tiers
    from featnet_jax.training import batch_cluster_counts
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


def _run_phase(config, workdir: Path, phase: str, num_steps: int, offset: int, dataset,
               mesh, validation, logger_factory, stop_at_step, save_at_stop, progress
               ) -> dict[str, Any]:
    cfg = model_config(config)
    loss_name = phase_loss(config, phase)
    is_main = jax.process_index() == 0
    ckpt = PhaseCheckpointer(phase_dir(workdir, phase), keep=int(config.keep_checkpoints))
    summary = {"phase": phase, "num_steps": num_steps}
    start = ckpt.latest_step()
    if start is not None and start >= num_steps:
        log.info("%s: already complete (%d steps)", phase, num_steps)
        ckpt.close()
        summary.update(start_step=int(start), final_step=int(start))
        return summary

    tx, schedule = make_optimizer(config.optimizer, num_steps)
    init_key, base_rng = jax.random.split(
        jax.random.fold_in(jax.random.key(int(config.seed)), PHASES.index(phase)))
    state = _initial_state(cfg, init_key, tx, int(config.num_points))
    meta = {"phase": phase, "num_steps": int(num_steps),
            "model_config": json.loads(json.dumps(cfg.to_dict())), "loss": loss_name}

    if start is not None:
        state, base_rng, old = ckpt.restore(start, state)
        log.info("%s: resuming from step %d of %d (%s)", phase, start, num_steps, ckpt.directory)
        if old.get("model_config") != meta["model_config"]:
            ckpt.close()
            raise CheckpointError(f"{ckpt.directory}: checkpoints were written with another model "
                                  f"config; use a fresh --workdir")
    else:
        start = 0
        if phase == "full":
            src = config.get("init_from") or ""
            src = Path(src) if src else phase_dir(workdir, "pretrain")
            if src.exists() and (not src.is_dir() or any(src.iterdir())):
                parts = config.get("init_parts") or "descriptor"
                state = _descriptor_from(src, state, parts)
                log.info("full: %s initialised from %s%s", parts, src,
                         ", detector fresh" if parts == "descriptor" else "")
            else:
                log.warning("full: no pretrain checkpoint in %s; the descriptor starts from "
                            "random weights", src)
    summary["start_step"] = int(start)

    state = shd.replicate(state, mesh)
    pipeline = make_pipeline(config, dataset, phase)
    tiers = plan_packing(config, pipeline, cfg, loss_name, base_rng, mesh)
    summary["tiers"] = tiers
    step_fn = _train_step_fn(cfg, phase, loss_name, config.optimizer.get("trainable", "all"),
                             tiers)
    rows = shd.process_batch_slice(int(config.batch_size))
    logger = logger_factory(offset + start)

    end = num_steps
    if stop_at_step is not None:
        end = min(end, max(start, stop_at_step - offset))
    from tqdm import tqdm
    bar = tqdm(total=num_steps, initial=start, desc=phase, unit="step", dynamic_ncols=True,
               disable=not (progress and is_main), smoothing=0.1)
    acc: dict[str, list[float]] = {}
    every_log = max(1, int(config.log_every_steps))
    every_ckpt = max(1, int(config.checkpoint_every_steps))
    every_eval = int(config.eval_every_steps)
    step = start
    t_last = time.perf_counter()
    try:
        for batch in pipeline.iterate(start_step=start, num_steps=end - start):
            local = {k: v[rows] for k, v in batch.items()}
            batch = shd.shard_batch(local, mesh)
            key = jax.random.fold_in(base_rng, step)
            new_state, metrics = step_fn(state, batch, key)
            scalars = _scalars(metrics)
            if not _finite(scalars):
                bad = {k: v for k, v in scalars.items() if not math.isfinite(v)}
                ckpt.wait()
                last = ckpt.latest_step()
                raise TrainingDivergedError(
                    f"{phase} step {step + 1}: non-finite training metrics {bad}; stopped without "
                    f"saving this state. The last good checkpoint is "
                    f"{'step ' + str(last) if last is not None else 'none'} in {ckpt.directory}; "
                    f"lower --config.optimizer.lr or set --config.optimizer.grad_clip_norm")
            state = new_state
            step += 1
            for k, v in scalars.items():
                acc.setdefault(k, []).append(v)
            bar.update(1)
            bar.set_postfix(loss=f"{scalars.get('loss', float('nan')):.4f}", refresh=False)

            val = None
            if validation is not None and (
                    (every_eval > 0 and step % every_eval == 0) or step == num_steps):
                val = validation({"params": state.params, "batch_stats": state.batch_stats},
                                 rotate=(phase == "full"))
                summary["last_fpr95"] = val["fpr95"]
                summary.setdefault("fpr95_curve", []).append((offset + step, val["fpr95"]))
                bar.write(f"{phase} step {step}: validation FPR@95 = {val['fpr95']:.4f} "
                          f"({validation.num_pairs} pairs)")
            if step % every_log == 0 or step == end or val is not None:
                now = time.perf_counter()
                out = {k: float(np.mean(v)) for k, v in acc.items()}
                out["learning_rate"] = float(schedule(int(state.step) - 1))
                out["steps_per_s"] = len(next(iter(acc.values()), [0])) / max(now - t_last, 1e-9)
                out["data_wait_s"] = float(pipeline.wait_time)
                if val is not None:
                    out.update(val)
                logger.write(phase, step, offset + step, out)
                acc, t_last = {}, now
            if step % every_ckpt == 0 or step == num_steps or val is not None or (
                    step == end and save_at_stop):
                ckpt.save(step, state, base_rng, meta, fpr95=None if val is None else val["fpr95"])
        summary["final_loss"] = float(scalars.get("loss", float("nan"))) if step > start else None
    finally:
        bar.close()
        logger.close()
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
    from featnet_jax.datasets import get_dataset

    if phase not in ("pretrain", "full", "both"):
        raise UserError(f"--phase must be pretrain, full or both, got {phase!r}")
    if not config.data_dir:
        raise UserError("no dataset folder: pass --data_dir (or --config.data_dir)")
    workdir = Path(workdir).absolute()
    workdir.mkdir(parents=True, exist_ok=True)
    is_main = jax.process_index() == 0
    cfg = model_config(config)
    phase_loss(config, "pretrain"), phase_loss(config, "full")
    if is_main:
        _save_config(config, workdir)

    dataset = get_dataset(config.dataset, config.data_dir)
    if "pose" in config.loss and not getattr(dataset, "has_poses", False):
        raise UserError(f"{config.data_dir}: loss {config.loss!r} needs exact poses "
                        f"(train/poses.txt, written by the simulator); use --config.loss=weak")
    mesh = shd.make_mesh()
    shd.check_batch_size(int(config.batch_size), mesh)
    steps_per_epoch = max(1, len(dataset.valid_anchors()) // int(config.batch_size))
    lengths = {p: phase_steps(config, p, steps_per_epoch) for p in PHASES}
    phases = PHASES if phase == "both" else (phase,)

    validation = None
    try:
        has_clusters = (Path(config.data_dir) / "clusters" / "filenames.txt").is_file()
        if has_clusters and int(config.get("eval_num_pairs", 0)) >= 0:
            validation = ClusterValidation(dataset, cfg, int(config.eval_num_pairs),
                                           int(config.eval_batch_size), int(config.seed))
        else:
            log.warning("%s has no clusters/filenames.txt: no validation (FPR@95)",
                        config.data_dir)
    except UserError as e:
        log.warning("validation disabled: %s", e)
        validation = None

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
