"""One jitted, pure training step of 3DFeat-Net (Yew & Lee, ECCV 2018, Sec. 4).

``train_step(state, batch, key)``: FPS cluster centres on every cloud of the triplets, a keyed
random ball query, grouping, the detector (attention + orientation), rotation of the clusters into
the canonical frame, the descriptor, the loss, gradients, the optax update and the BatchNorm
running statistics, all in one ``jax.jit``. Batch format: docs/ARCHITECTURE.md "Training batch".

Modes: ``"pretrain"`` (phase 1: no detector, no rotation, uniform attention) and ``"full"``.
Losses: ``"weak"`` (the paper's alignment triplet loss), ``"pose"`` (pose-supervised contrastive
loss on corresponding clusters, synthetic data only), ``"weak+pose"`` (sum, the pose term weighted
by ``config.pose_weight``). ``config.detector_loss="match"`` (with a pose loss, full mode) adds
``loss.matchability_loss`` in both directions of each anchor/positive pair, weighted by
``config.match_weight``, and stops the alignment loss's gradient into the attention;
``config.pose_weighting="attention"`` weights the pose term's clusters by
``1 - exp(-attention)``. With a pose loss, the positive's clusters of a triplet with ``has_pose``
are centred at the anchor's FPS centres mapped into the positive frame, so that
cluster k of both corresponds; a cluster whose ball in the positive holds fewer than
``config.pose_min_points`` points is not used by the pose term, and an empty one is not matched
by the weak loss.
"""
from __future__ import annotations

import functools
from typing import Any

import flax.linen as nn
import jax
import jax.numpy as jnp
import optax
from flax.training import train_state

from featnet_jax.config import TRAINABLE, FeatNetConfig
from featnet_jax.grouping import ball_query, group_points, rotate_z
from featnet_jax.loss import alignment_triplet_loss, matchability_loss, pose_contrastive_loss
from featnet_jax.model import FeatNet
from featnet_jax.orientation import cluster_angles
from featnet_jax.packing import TierSizes, Tiers, pack_clusters, rotate_tiers, unpack
from featnet_jax.sampling import farthest_point_sample

MODES = ("pretrain", "full")
LOSSES = ("weak", "pose", "weak+pose")


class TrainState(train_state.TrainState):
    """flax TrainState plus the BatchNorm running statistics."""

    batch_stats: Any = None


def create_train_state(key: jax.Array, config: FeatNetConfig, tx: optax.GradientTransformation,
                       num_points: int = 4096) -> TrainState:
    """Initialise FeatNet variables and the optimiser state.

    Args:
      key: PRNG key for the parameters.
      config: model settings.
      tx: optax optimiser (paper: Adam, learning rate 1e-5).
      num_points: points per training cloud (the parameters do not depend on it; kept for the
        contract).
    """
    del num_points
    net = FeatNet(config)
    dummy = jnp.zeros((1, config.nsample, 3), jnp.float32)
    variables = jax.jit(lambda k: net.init(k, dummy, False))(key)
    return TrainState.create(apply_fn=net.apply, params=variables["params"], tx=tx,
                             batch_stats=variables["batch_stats"])


def _clusters(points, centres, key, config):
    """(N,3), (K,3) -> grouped (K, ns, 3), counts (K,)."""
    idx, cnt = ball_query(points, centres, config.radius, config.nsample, key=key,
                          chunk_size=max(config.num_clusters, 1))
    return group_points(points, centres, idx, config.radius), cnt


def _forward(module: FeatNet, grouped, counts, use_detector: bool, orientation: str):
    """grouped (C, K, ns, 3), counts (C, K) -> attention (C, K) or None, angle (C, K) or None,
    descriptors (C, K, d)."""
    if not use_detector:
        return None, None, module.describe(grouped, True)
    att, learned = module.detect(grouped, True)
    ang = cluster_angles(learned, grouped, counts, orientation)
    # rotate each cluster by R(-angle) into its canonical frame (REFERENCE.md Descriptor)
    return att, ang, module.describe(rotate_z(grouped, -ang[..., None]), True)


def _forward_tiers(module: FeatNet, tiers: Tiers, order, grouped, counts, use_detector: bool,
                   orientation: str):
    """:func:`_forward` on the clusters packed by occupancy (``packing.pack_clusters`` of the
    flattened ``grouped``, ``counts``): the same outputs, in cluster order."""
    shape = counts.shape
    if not use_detector:
        desc = unpack(module.describe(tiers, True), order)
        return None, None, desc.reshape(shape + desc.shape[-1:])
    att, learned = module.detect(tiers, True)
    att = unpack(att, order).reshape(shape)
    ang = cluster_angles(unpack(learned, order).reshape(shape), grouped, counts, orientation)
    desc = module.describe(rotate_tiers(tiers, ang.reshape(-1)[order]), True)
    desc = unpack(desc, order)
    return att, ang, desc.reshape(shape + desc.shape[-1:])


def batch_clusters(batch: dict[str, jax.Array], key: jax.Array, config: FeatNetConfig,
                   use_pose: bool = False) -> dict[str, jax.Array]:
    """FPS centres and keyed ball-query clusters of all 3B clouds of a batch of B triplets
    (anchors, positives, negatives), as the train step makes them.

    Returns a dict: ``grouped`` (3B, K, ns, 3) normalised cluster coordinates, ``counts``
    (3B, K) int32 in-radius points per cluster (<= ns), ``centres`` (3B, K, 3) metres; with
    ``use_pose``, the positives' centres are the anchors' mapped by ``T_pos_to_anchor`` where
    ``has_pose``.
    """
    anc = jnp.asarray(batch["anchor"], jnp.float32)
    pos = jnp.asarray(batch["positive"], jnp.float32)
    neg = jnp.asarray(batch["negative"], jnp.float32)
    b = anc.shape[0]
    k = config.num_clusters
    clouds = jnp.concatenate([anc, pos, neg], axis=0)        # (3B, N, 3)
    fps = jax.vmap(lambda p: farthest_point_sample(p, k))(clouds)
    centres = jnp.take_along_axis(clouds, fps[..., None], axis=1)  # (3B, K, 3)
    if use_pose:
        T = jnp.asarray(batch["T_pos_to_anchor"], jnp.float32)
        has_pose = jnp.asarray(batch["has_pose"], bool)
        R, t = T[:, :3, :3], T[:, :3, 3]
        # anchor-frame centre c -> positive frame: R^T (c - t)
        mapped = jnp.einsum("bji,bkj->bki", R, centres[:b] - t[:, None, :])
        pos_centres = jnp.where(has_pose[:, None, None], mapped, centres[b:2 * b])
        centres = centres.at[b:2 * b].set(pos_centres)
    keys = jax.random.split(key, 3 * b)
    grouped, counts = jax.vmap(lambda p, c, kk: _clusters(p, c, kk, config))(clouds, centres,
                                                                             keys)
    return {"grouped": grouped, "counts": counts, "centres": centres}


@functools.partial(jax.jit, static_argnames=("config", "use_pose"))
def batch_cluster_counts(batch: dict[str, jax.Array], key: jax.Array, config: FeatNetConfig,
                         use_pose: bool = False) -> jax.Array:
    """(3B, K) int32 in-radius points of every cluster the train step makes of ``batch``
    (what :func:`featnet_jax.packing.plan_tiers` needs)."""
    return batch_clusters(batch, key, config, use_pose)["counts"]


def train_step(state: TrainState, batch: dict[str, jax.Array], key: jax.Array, *,
               config: FeatNetConfig, mode: str = "full", loss: str = "weak",
               trainable: str = "all", tiers: TierSizes | None = None):
    """One optimisation step on a batch of B triplets.

    Args:
      state: TrainState.
      batch: {'anchor', 'positive', 'negative': (B, N, 3) float32 metres,
        'T_pos_to_anchor': (B, 4, 4), 'has_pose': (B,) bool}; the last two only for pose losses.
      key: PRNG key (ball-query subsets).
      config: static settings (radius, nsample, num_clusters = K, margin, pose_*,
        detector_loss, match_*, pose_weighting).
      mode: "pretrain" or "full".
      loss: "weak", "pose" or "weak+pose".
      trainable: "all", or the one network ("detector" / "descriptor") whose BatchNorm
        statistics are updated (the optimiser freezes the other's parameters).
      tiers: optional static tier sizes ((capacity, clusters), ...) over the batch's 3B*K
        clusters (``packing.plan_tiers``): the networks run on the clusters packed by
        occupancy (``packing``; the same step on fewer rows) whenever the batch fits them, and
        on the dense layout otherwise. None: always dense.

    Returns:
      (new state, metrics dict of scalars: loss, d_pos, d_neg, satisfied, attention_mean/std/max,
      grad_norm, pose_loss / pose_valid / pose_pos_dist / pose_neg_dist for pose losses,
      match_loss / match_correct / match_prob with detector_loss "match", and ``packed`` (1 when
      the tiers held the batch, 0 when it ran dense) with ``tiers``).
    """
    if mode not in MODES:
        raise ValueError(f"train_step: mode must be one of {MODES}, got {mode!r}")
    if loss not in LOSSES:
        raise ValueError(f"train_step: loss must be one of {LOSSES}, got {loss!r}")
    use_weak = loss in ("weak", "weak+pose")
    use_pose = loss in ("pose", "weak+pose")
    use_match = mode == "full" and config.detector_loss == "match"
    if use_match and not use_pose:
        raise ValueError("train_step: detector_loss='match' needs a pose loss "
                         "('pose' or 'weak+pose'): it is supervised by the poses")
    b = jnp.shape(batch["anchor"])[0]
    clusters = batch_clusters(batch, key, config, use_pose)
    grouped, counts, centres = clusters["grouped"], clusters["counts"], clusters["centres"]
    valid = None
    if use_pose:
        has_pose = jnp.asarray(batch["has_pose"], bool)
        pos_ok = counts[b:2 * b] >= config.pose_min_points
        valid = pos_ok & has_pose[:, None]
    pos_match_mask = counts[b:2 * b] > 0   # empty balls (possible at mapped centres) unmatched
    use_detector = mode == "full"

    fits = None
    if tiers:
        ns = grouped.shape[-2]
        packed, order, fits = pack_clusters(grouped.reshape(-1, ns, 3), counts.reshape(-1),
                                            tiers)

    def networks(params, packed_layout: bool):
        variables = {"params": params, "batch_stats": state.batch_stats}
        if packed_layout:
            return state.apply_fn(
                variables, packed, use_detector,
                method=lambda m, t, u: _forward_tiers(m, t, order, grouped, counts, u,
                                                      config.orientation),
                mutable=["batch_stats"])
        return state.apply_fn(
            variables, grouped, use_detector,
            method=lambda m, g, u: _forward(m, g, counts, u, config.orientation),
            mutable=["batch_stats"])

    def loss_fn(params, packed_layout):
        (att, _, desc), upd = networks(params, packed_layout)
        fa, fp, fn = desc[:b], desc[b:2 * b], desc[2 * b:]
        total = jnp.float32(0.0)
        metrics = {}
        attention = att[:b] if att is not None else None
        if use_match:   # the detector learns from the matchability term only
            attention = jax.lax.stop_gradient(attention)
        if use_weak:
            lw, aux = alignment_triplet_loss(fa, fp, fn, attention, config.margin,
                                             positive_mask=pos_match_mask)
            total = total + lw
            metrics.update(weak_loss=lw, **aux)
        if use_pose:
            pose_w = None
            if config.pose_weighting == "attention" and att is not None:
                pose_w = jax.lax.stop_gradient(-jnp.expm1(-att[:b]))
            lp, aux = pose_contrastive_loss(fa, fp, centres[:b], valid, config.pose_pos_margin,
                                            config.pose_neg_margin, config.pose_neg_radius,
                                            weights=pose_w)
            total = total + config.pose_weight * lp
            metrics.update(pose_loss=lp, **{f"pose_{n}": v for n, v in aux.items()})
        if use_match:
            # both directions; the positive's cluster j sits at the anchor's centre j
            lm_a, aux_a = matchability_loss(att[:b], fa, fp, centres[:b], valid,
                                            config.match_radius)
            lm_p, aux_p = matchability_loss(att[b:2 * b], fp, fa, centres[:b], valid,
                                            config.match_radius)
            lm = 0.5 * (lm_a + lm_p)
            total = total + config.match_weight * lm
            metrics.update(match_loss=lm, match_correct=0.5 * (aux_a["correct"] + aux_p["correct"]),
                           match_prob=0.5 * (aux_a["prob"] + aux_p["prob"]))
        if att is not None:
            metrics.update(attention_mean=jnp.mean(att), attention_std=jnp.std(att),
                           attention_max=jnp.max(att))
        return total, (metrics, upd["batch_stats"])

    def value_and_grad(packed_layout: bool):
        return jax.value_and_grad(loss_fn, has_aux=True)(state.params, packed_layout)

    if fits is None:
        (total, (metrics, new_bs)), grads = value_and_grad(False)
    else:   # the whole forward + backward in one branch: no residuals cross the cond
        (total, (metrics, new_bs)), grads = jax.lax.cond(
            fits, lambda: value_and_grad(True), lambda: value_and_grad(False))
    # keep the batch_stats of submodules that did not run (pretrain: the detector) or are frozen
    new_bs = {**state.batch_stats, **new_bs}
    if trainable != "all":
        new_bs = {name: (v if name == trainable else state.batch_stats[name])
                  for name, v in new_bs.items()}
    metrics["loss"] = total
    if fits is not None:
        metrics["packed"] = fits.astype(jnp.float32)
    metrics["grad_norm"] = optax.tree.norm(grads)
    new_state = state.apply_gradients(grads=grads, batch_stats=new_bs)
    return new_state, metrics


def make_train_step(config: FeatNetConfig, mode: str = "full", loss: str = "weak",
                    trainable: str = "all", tiers: TierSizes | None = None):
    """The jitted step ``(state, batch, key) -> (state, metrics)``; the state is donated.

    ``trainable`` ("all", "detector" or "descriptor") keeps the other network's BatchNorm
    statistics; pair it with ``train_loop.make_optimizer``'s ``trainable``, which zeroes that
    network's parameter updates. ``tiers``: static tier sizes for the clusters packed by
    occupancy (:func:`train_step`; ``packing.plan_tiers``), None for the dense layout only.
    """
    if mode not in MODES:
        raise ValueError(f"make_train_step: mode must be one of {MODES}, got {mode!r}")
    if loss not in LOSSES:
        raise ValueError(f"make_train_step: loss must be one of {LOSSES}, got {loss!r}")
    if trainable not in TRAINABLE:
        raise ValueError(f"make_train_step: trainable must be one of {TRAINABLE}, "
                         f"got {trainable!r}")
    fn = functools.partial(train_step, config=config, mode=mode, loss=loss, trainable=trainable,
                           tiers=tuple(tiers) if tiers else None)
    return jax.jit(fn, donate_argnums=0)
