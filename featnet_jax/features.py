"""The output of keypoint detection + description (:func:`featnet_jax.inference.detect_and_describe`).

``Features`` is a ``NamedTuple`` and hence a JAX pytree: it can be returned from ``jax.jit``,
stacked under ``jax.vmap`` (every field gains a leading batch axis) and passed to
:func:`featnet_jax.registration.register_features`.
"""
from __future__ import annotations

from typing import NamedTuple

import jax
import numpy as np


class Features(NamedTuple):
    """Keypoints and descriptors of one point cloud, with static shapes.

    Rows ``i >= num_valid`` (equivalently ``~mask``) are padding and must be ignored.

    Attributes:
      keypoints: (M, 3) float32, metres; keypoints are input points (after NMS).
      descriptors: (M, d) float32; unit norm for valid rows, zeros otherwise.
      scores: (M,) float32, detector attention, in descending order over valid rows.
      orientations: (M,) float32, radians, detector orientation about z.
      mask: (M,) bool, True for valid rows (the first ``num_valid`` rows).
      num_valid: () int32, number of valid keypoints.
    """

    keypoints: jax.Array
    descriptors: jax.Array
    scores: jax.Array
    orientations: jax.Array
    mask: jax.Array
    num_valid: jax.Array


def to_numpy(features: Features) -> Features:
    """A :class:`Features` with NumPy fields (from JAX arrays; blocks until they are computed)."""
    return Features(*(np.asarray(f) for f in features))


def valid_rows(features: Features) -> tuple[np.ndarray, np.ndarray]:
    """The valid rows of ``features``: ``(keypoints (K, 3), descriptors (K, d))`` NumPy arrays,
    ``K = num_valid`` (padding rows, ``~mask``, dropped)."""
    m = np.asarray(features.mask, bool)
    return np.asarray(features.keypoints)[m], np.asarray(features.descriptors)[m]
