"""Training losses.

- :func:`alignment_triplet_loss`: the weakly supervised feature-alignment triplet loss of
  3DFeat-Net (Yew & Lee, ECCV 2018, Eq. 2-4) as the original code computes it (REFERENCE.md
  "Loss"): squared descriptor distances, attention-weighted mean over the anchor's clusters,
  hinge with margin 0.2.
- :func:`pose_contrastive_loss`: an optional pose-supervised term for synthetic data, where the
  exact relative pose gives one-to-one cluster correspondences (not in the paper): a
  hardest-negative contrastive loss in the style of FCGF (Choy et al., ICCV 2019).
"""
from __future__ import annotations

import jax
import jax.numpy as jnp

_BIG = 1e6


def _sq_dists(a: jax.Array, b: jax.Array) -> jax.Array:
    """(..., K, d), (..., L, d) -> (..., K, L) squared Euclidean distances, >= 0."""
    aa = jnp.sum(a * a, axis=-1)[..., :, None]
    bb = jnp.sum(b * b, axis=-1)[..., None, :]
    ab = jnp.einsum("...kd,...ld->...kl", a, b)
    return jnp.maximum(aa + bb - 2.0 * ab, 0.0)


def alignment_weighted_distance(fa: jax.Array, fb: jax.Array, weights: jax.Array | None,
                                mask_b: jax.Array | None = None) -> jax.Array:
    """D(a, b) = sum_i w'_i min_j ||f_i^a - f_j^b||^2.

    Args:
      fa: (B, K, d) anchor descriptors; fb: (B, L, d) descriptors of the other cloud.
      weights: (B, K) non-negative attention (normalised here to sum 1 per cloud), or None for a
        plain mean.
      mask_b: optional (B, L) bool, clusters of b that may be matched (others are ignored).

    Returns:
      (B,) distances.
    """
    d2 = _sq_dists(fa, fb)
    if mask_b is not None:
        # a cloud with no matchable cluster falls back to all of them (never the _BIG sentinel)
        mask_b = mask_b | ~jnp.any(mask_b, axis=-1, keepdims=True)
        d2 = jnp.where(mask_b[:, None, :], d2, _BIG)
    best = jnp.min(d2, axis=-1)                             # (B, K)
    if weights is None:
        return jnp.mean(best, axis=-1)
    w = weights / jnp.maximum(jnp.sum(weights, axis=-1, keepdims=True), 1e-12)
    return jnp.sum(w * best, axis=-1)


def alignment_triplet_loss(anchor: jax.Array, positive: jax.Array, negative: jax.Array,
                           attention: jax.Array | None, margin: float = 0.2,
                           positive_mask: jax.Array | None = None):
    """Feature-alignment triplet loss L = mean_b max(0, D(anc, pos) - D(anc, neg) + margin).

    Args:
      anchor, positive, negative: (B, K, d) cluster descriptors of each cloud of the triplets.
      attention: (B, K) anchor attention (>= 0) or None (pretraining: plain mean).
      margin: gamma (paper 0.2).
      positive_mask: optional (B, K) bool, clusters of the positive that may be matched
        (e.g. False for empty balls); None = all.

    Returns:
      (loss scalar, aux) with aux = {'d_pos': mean D(anc, pos), 'd_neg': mean D(anc, neg),
      'satisfied': fraction of triplets whose hinge is zero}.
    """
    d_pos = alignment_weighted_distance(anchor, positive, attention, positive_mask)
    d_neg = alignment_weighted_distance(anchor, negative, attention)
    hinge = jnp.maximum(d_pos - d_neg + margin, 0.0)
    aux = {"d_pos": jnp.mean(d_pos), "d_neg": jnp.mean(d_neg),
           "satisfied": jnp.mean((hinge <= 0.0).astype(jnp.float32))}
    return jnp.mean(hinge), aux


def pose_contrastive_loss(f_anchor: jax.Array, f_pos: jax.Array, centres: jax.Array,
                          valid: jax.Array, pos_margin: float = 0.1, neg_margin: float = 1.4,
                          neg_radius: float = 4.0, weights: jax.Array | None = None):
    """Hardest-negative contrastive loss over corresponding clusters (pose supervision).

    Cluster k of the anchor and cluster k of the positive are centred at the same world point.
    Positive term ``relu(||f_a,k - f_p,k|| - pos_margin)^2``; negative term, in both directions,
    ``relu(neg_margin - min_{j: ||c_k - c_j|| > neg_radius, valid_j} ||f_a,k - f_p,j||)^2``.
    Defaults: FCGF's margins for unit descriptors (0.1, 1.4); ``neg_radius = 2 r = 4 m``, so that a
    negative's ball does not overlap the cluster's.

    Args:
      f_anchor, f_pos: (B, K, d) descriptors.
      centres: (B, K, 3) cluster centres in the anchor frame, metres.
      valid: (B, K) bool, clusters with a usable correspondence.
      pos_margin, neg_margin: in descriptor distance units.
      neg_radius: metres.
      weights: optional (B, K) non-negative per-cluster weights of the loss (e.g. the detector's
        probability that the cluster is a keypoint); the loss is then their weighted mean over
        valid clusters. None: plain mean.

    Returns:
      (loss scalar, aux) with aux = {'pos_dist', 'neg_dist': mean over valid clusters,
      'valid': fraction of valid clusters}. Zero loss (and gradient) when nothing is valid.
    """
    d = jnp.sqrt(_sq_dists(f_anchor, f_pos) + 1e-12)         # (B, K, K)
    cd2 = _sq_dists(centres, centres)
    far = (cd2 > neg_radius ** 2) & valid[:, None, :] & valid[:, :, None]
    vf = valid.astype(jnp.float32)
    n_valid = jnp.maximum(jnp.sum(vf), 1.0)
    d_pos = jnp.diagonal(d, axis1=-2, axis2=-1)              # (B, K)
    pos_term = jnp.square(jnp.maximum(d_pos - pos_margin, 0.0))
    dm = jnp.where(far, d, _BIG)
    neg_row = jnp.min(dm, axis=-1)                          # anchor k vs positive j
    neg_col = jnp.min(dm, axis=-2)                          # positive k vs anchor j
    has_row = jnp.any(far, axis=-1)
    has_col = jnp.any(far, axis=-2)
    neg_term = 0.5 * (jnp.where(has_row, jnp.square(jnp.maximum(neg_margin - neg_row, 0.0)), 0.0)
                      + jnp.where(has_col, jnp.square(jnp.maximum(neg_margin - neg_col, 0.0)),
                                  0.0))
    wv = vf if weights is None else vf * weights
    loss = jnp.sum(wv * (pos_term + neg_term)) / jnp.maximum(jnp.sum(wv), 1e-6)
    aux = {"pos_dist": jnp.sum(vf * d_pos) / n_valid,
           "neg_dist": jnp.sum(vf * jnp.where(has_row, neg_row, 0.0)) / n_valid,
           "valid": jnp.mean(vf)}
    return loss, aux


def matchability_loss(attention: jax.Array, f_query: jax.Array, f_cand: jax.Array,
                      centres: jax.Array, valid: jax.Array, radius: float = 1.0):
    """Binary cross-entropy that teaches the detector where descriptor matching succeeds.

    Pose supervision for the detector (synthetic data only; not in the paper, whose detector
    learns only through the attention weights of the alignment loss). Cluster k of the query
    cloud and cluster k of the candidate cloud are centred at the same world point. Cluster k is
    *correctly matched* when its nearest candidate descriptor (over valid candidates) belongs to
    a cluster whose centre lies within ``radius`` of its own: the paper's precision criterion
    (Fig. 4, 1 m). The attention ``a = softplus(z)`` is read as the probability of a correct
    match, ``p = 1 - exp(-a) = sigmoid(z)``, so the loss is ``-y log p - (1 - y) log(1 - p)``,
    averaged over valid clusters. Descriptors are not trained by this term (stop-gradient).

    Args:
      attention: (B, K) detector attention of the query clusters, >= 0.
      f_query, f_cand: (B, K, d) descriptors of the query and candidate clusters.
      centres: (B, K, 3) the shared cluster centres in one frame, metres.
      valid: (B, K) bool, clusters with a usable correspondence (query and candidate).
      radius: metres.

    Returns:
      (loss scalar, aux) with aux = {'correct': share of valid clusters correctly matched,
      'prob': mean predicted probability over them}. Zero when nothing is valid.
    """
    fq = jax.lax.stop_gradient(f_query)
    fc = jax.lax.stop_gradient(f_cand)
    d2 = jnp.where(valid[:, None, :], _sq_dists(fq, fc), _BIG)   # (B, K, K)
    nn = jnp.argmin(d2, axis=-1)                                 # (B, K)
    c_nn = jnp.take_along_axis(centres, nn[..., None], axis=1)  # (B, K, 3)
    y = (jnp.sum(jnp.square(c_nn - centres), axis=-1) < radius ** 2).astype(jnp.float32)
    a = jnp.maximum(attention, 1e-6)
    log_p = jnp.log(-jnp.expm1(-a))                              # log(1 - exp(-a))
    bce = -y * log_p + (1.0 - y) * a                             # -log(1 - p) = a
    vf = valid.astype(jnp.float32)
    n_valid = jnp.maximum(jnp.sum(vf), 1.0)
    aux = {"correct": jnp.sum(vf * y) / n_valid,
           "prob": jnp.sum(vf * -jnp.expm1(-a)) / n_valid}
    return jnp.sum(vf * bce) / n_valid, aux
