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

from featnet_jax.config import LOSSES, PHASES, TRAINABLE, FeatNetConfig
from featnet_jax.grouping import ball_query, group_points
from featnet_jax.loss import alignment_triplet_loss, matchability_loss, pose_contrastive_loss
from featnet_jax.model import FeatNet
from featnet_jax.packing import TierSizes, Tiers, pack_clusters, unpack
from featnet_jax.sampling import farthest_point_sample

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


def _forward(module: FeatNet, grouped, counts, use_detector: bool):
    """grouped (C, K, ns, 3), counts (C, K) -> attention (C, K) or None (pretraining), angle
    (C, K) radians (zeros in pretraining), descriptors (C, K, d): the detector, then each
    cluster rotated into its canonical frame and described (``FeatNet.orient_and_describe``)."""
    att, learned = module.detect(grouped, True) if use_detector else (None, None)
    ang, desc = module.orient_and_describe(grouped, counts, learned, True, rotate=use_detector)
    return att, ang, desc


def _forward_tiers(module: FeatNet, tiers: Tiers, order, grouped, counts, use_detector: bool):
    """:func:`_forward` on the clusters packed by occupancy (``packing.pack_clusters`` of the
    flattened ``grouped``, ``counts``): the same outputs, in cluster order."""
    att = learned = None
    if use_detector:
        att, learned = (unpack(a, order).reshape(counts.shape)
                        for a in module.detect(tiers, True))
    ang, desc = module.orient_and_describe(grouped, counts, learned, True, rotate=use_detector,
                                           tiers=tiers, order=order)
    return att, ang, desc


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


def _loss_terms(where: str, config: FeatNetConfig, mode: str, loss: str
                ) -> tuple[bool, bool, bool]:
    """``(use_weak, use_pose, use_match)`` of a step in ``mode`` (:data:`PHASES`) with ``loss``
    (:data:`LOSSES`); ValueError (prefixed by ``where``) for a bad combination."""
    if mode not in PHASES:
        raise ValueError(f"{where}: mode must be one of {PHASES}, got {mode!r}")
    if loss not in LOSSES:
        raise ValueError(f"{where}: loss must be one of {LOSSES}, got {loss!r}")
    use_pose = loss in ("pose", "weak+pose")
    use_match = mode == "full" and config.detector_loss == "match"
    if use_match and not use_pose:
        raise ValueError(f"{where}: detector_loss='match' needs a pose loss "
                         "('pose' or 'weak+pose'): it is supervised by the poses")
    return loss in ("weak", "weak+pose"), use_pose, use_match


def _pose_valid(batch: dict[str, jax.Array], counts: jax.Array, b: int,
                config: FeatNetConfig) -> jax.Array:
    """(B, K) bool: the anchor/positive cluster pairs the pose terms use: the triplet has an
    exact pose and the positive's ball holds at least ``config.pose_min_points`` points."""
    has_pose = jnp.asarray(batch["has_pose"], bool)
    return (counts[b:2 * b] >= config.pose_min_points) & has_pose[:, None]


def weak_term(fa, fp, fn, attention, positive_mask, config: FeatNetConfig):
    """The paper's alignment triplet loss (Eq. 4) of the anchors' clusters: ``(loss, metrics)``
    with ``weak_loss`` and the loss's statistics (``d_pos``, ``d_neg``, ``satisfied``).

    fa, fp, fn: (B, K, d) descriptors of anchors, positives, negatives; attention: (B, K) or
    None (uniform); positive_mask: (B, K) bool, positive clusters that may be matched."""
    lw, aux = alignment_triplet_loss(fa, fp, fn, attention, config.margin,
                                     positive_mask=positive_mask)
    return lw, dict(weak_loss=lw, **aux)


def pose_term(fa, fp, centres, valid, attention, config: FeatNetConfig):
    """The pose-supervised contrastive loss on corresponding clusters (cluster k of anchor and
    positive sit at the same place): ``(loss, metrics pose_*)``, unweighted.

    fa, fp: (B, K, d); centres: (B, K, 3) anchor cluster centres, metres; valid: (B, K) bool;
    attention: (B, K) anchor attention or None. With ``pose_weighting="attention"`` the
    clusters are weighted by ``1 - exp(-attention)`` (no gradient into the detector)."""
    weights = None
    if config.pose_weighting == "attention" and attention is not None:
        weights = jax.lax.stop_gradient(-jnp.expm1(-attention))
    lp, aux = pose_contrastive_loss(fa, fp, centres, valid, config.pose_pos_margin,
                                    config.pose_neg_margin, config.pose_neg_radius,
                                    weights=weights)
    return lp, dict(pose_loss=lp, **{f"pose_{n}": v for n, v in aux.items()})


def match_term(att_a, att_p, fa, fp, centres, valid, config: FeatNetConfig):
    """The detector's matchability loss, the mean of both directions of each anchor/positive
    pair (the positive's cluster j sits at the anchor's centre j): ``(loss, metrics match_*)``,
    unweighted. att_a, att_p: (B, K) attention; fa, fp: (B, K, d); centres: (B, K, 3), metres;
    valid: (B, K) bool."""
    lm_a, aux_a = matchability_loss(att_a, fa, fp, centres, valid, config.match_radius)
    lm_p, aux_p = matchability_loss(att_p, fp, fa, centres, valid, config.match_radius)
    lm = 0.5 * (lm_a + lm_p)
    return lm, dict(match_loss=lm, match_correct=0.5 * (aux_a["correct"] + aux_p["correct"]),
                    match_prob=0.5 * (aux_a["prob"] + aux_p["prob"]))


def attention_statistics(att) -> dict[str, jax.Array]:
    """Mean, standard deviation and maximum of the detector's attention (all clusters)."""
    return dict(attention_mean=jnp.mean(att), attention_std=jnp.std(att),
                attention_max=jnp.max(att))


def combined_loss(att, desc, centres, valid, positive_mask, config: FeatNetConfig,
                  terms: tuple[bool, bool, bool]) -> tuple[jax.Array, dict[str, jax.Array]]:
    """The step's loss: the weak term, plus ``pose_weight`` times the pose term, plus
    ``match_weight`` times the matchability term, as ``terms`` (``_loss_terms``) says.

    Args:
      att: (3B, K) attention of anchors, positives, negatives, or None (pretraining).
      desc: (3B, K, d) descriptors, in the same order.
      centres: (B, K, 3) anchor cluster centres, metres.
      valid: (B, K) bool pairs for the pose terms (None without a pose loss).
      positive_mask: (B, K) bool, positive clusters the weak loss may match.
    Returns:
      ``(total, metrics)``: a float32 scalar and the terms' scalars.
    """
    use_weak, use_pose, use_match = terms
    b = desc.shape[0] // 3
    fa, fp, fn = desc[:b], desc[b:2 * b], desc[2 * b:]
    total = jnp.float32(0.0)
    metrics = {}
    if use_weak:
        attention = att[:b] if att is not None else None
        if use_match:   # the detector learns from the matchability term only
            attention = jax.lax.stop_gradient(attention)
        lw, m = weak_term(fa, fp, fn, attention, positive_mask, config)
        total = total + lw
        metrics.update(m)
    if use_pose:
        lp, m = pose_term(fa, fp, centres, valid, att[:b] if att is not None else None, config)
        total = total + config.pose_weight * lp
        metrics.update(m)
    if use_match:
        lm, m = match_term(att[:b], att[b:2 * b], fa, fp, centres, valid, config)
        total = total + config.match_weight * lm
        metrics.update(m)
    if att is not None:
        metrics.update(attention_statistics(att))
    return total, metrics


def _kept_batch_stats(old: dict, new: dict, trainable: str) -> dict:
    """The step's BatchNorm statistics: ``new`` where a network ran and is trained, ``old`` for
    the submodules that did not run (pretraining: the detector) or are frozen."""
    merged = {**old, **new}
    if trainable != "all":
        merged = {name: (v if name == trainable else old[name]) for name, v in merged.items()}
    return merged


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
    terms = _loss_terms("train_step", config, mode, loss)
    _, use_pose, _ = terms
    b = jnp.shape(batch["anchor"])[0]
    clusters = batch_clusters(batch, key, config, use_pose)
    grouped, counts, centres = clusters["grouped"], clusters["counts"], clusters["centres"]
    valid = _pose_valid(batch, counts, b, config) if use_pose else None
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
                method=lambda m, t, u: _forward_tiers(m, t, order, grouped, counts, u),
                mutable=["batch_stats"])
        return state.apply_fn(
            variables, grouped, use_detector,
            method=lambda m, g, u: _forward(m, g, counts, u),
            mutable=["batch_stats"])

    def loss_fn(params, packed_layout):
        (att, _, desc), upd = networks(params, packed_layout)
        total, metrics = combined_loss(att, desc, centres[:b], valid, pos_match_mask, config,
                                       terms)
        return total, (metrics, upd["batch_stats"])

    def value_and_grad(packed_layout: bool):
        return jax.value_and_grad(loss_fn, has_aux=True)(state.params, packed_layout)

    if fits is None:
        (total, (metrics, new_bs)), grads = value_and_grad(False)
    else:   # the whole forward + backward in one branch: no residuals cross the cond
        (total, (metrics, new_bs)), grads = jax.lax.cond(
            fits, lambda: value_and_grad(True), lambda: value_and_grad(False))
    new_bs = _kept_batch_stats(state.batch_stats, new_bs, trainable)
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
    statistics; pair it with ``optim.make_optimizer``'s ``trainable``, which zeroes that
    network's parameter updates. ``tiers``: static tier sizes for the clusters packed by
    occupancy (:func:`train_step`; ``packing.plan_tiers``), None for the dense layout only.
    """
    _loss_terms("make_train_step", config, mode, loss)
    if trainable not in TRAINABLE:
        raise ValueError(f"make_train_step: trainable must be one of {TRAINABLE}, "
                         f"got {trainable!r}")
    fn = functools.partial(train_step, config=config, mode=mode, loss=loss, trainable=trainable,
                           tiers=tuple(tiers) if tiers else None)
    return jax.jit(fn, donate_argnums=0)
