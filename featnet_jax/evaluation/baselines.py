"""Keypoint detectors and descriptors compared in the paper's Table 2 / Fig. 4.

Detectors return indices into the cloud (keypoints are input points); descriptors are computed at
given keypoints. Methods (keys of :data:`METHODS`):

- ``ours``: 3DFeat-Net keypoints and descriptors (:func:`featnet_jax.inference.detect_and_describe`).
- ``rs_ours``: random sampling (RS) + our descriptor.
- ``rscs_ours``: Random Sphere Cover Set (RSCS, Elbaz et al. CVPR 2017) + our descriptor.
- ``iss_ours``: Open3D ISS keypoints + our descriptor.
- ``iss_fpfh``: Open3D ISS keypoints + Open3D FPFH (normals r = 1 m, FPFH r = 2 m).

Every method returns a NumPy :class:`featnet_jax.features.Features` with at most
``config.max_keypoints`` rows (so that all go through the same matching and RANSAC code).
"""
from __future__ import annotations

import functools
from typing import Any, Callable, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
from scipy.spatial import cKDTree

from featnet_jax.config import FeatNetConfig
from featnet_jax.features import Features, to_numpy
from featnet_jax.grouping import ball_query, group_points
from featnet_jax.inference import detect_and_describe
from featnet_jax.model import FeatNet


class BaselineConfig(NamedTuple):
    """Settings of the handcrafted baselines.

    The ISS and normal / FPFH parameters below were tuned on the real Oxford example pair
    (``data/3dfeatnet_example``), the pair of README's first table, and not re-tuned on
    synthetic validation data: ISS + FPFH figures on that pair are not held-out (README says
    so where the baselines are reported).

    Attributes:
      normal_radius: normal estimation radius, metres (issue: 1 m).
      normal_max_nn: neighbours used for normals at most.
      fpfh_radius: FPFH support radius, metres (issue / paper Table 1: 2 m).
      fpfh_max_nn: neighbours used by FPFH at most.
      iss_salient_radius: ISS saliency radius, metres.
      iss_non_max_radius: ISS non-maximum suppression radius, metres.
      iss_gamma_21, iss_gamma_32: ISS eigenvalue ratio bounds.
      iss_min_neighbors: fewest neighbours of an ISS keypoint.
      rscs_radius: sphere radius of the random sphere cover set, metres.
    """

    normal_radius: float = 1.0
    normal_max_nn: int = 100
    fpfh_radius: float = 2.0
    fpfh_max_nn: int = 400
    iss_salient_radius: float = 0.8
    iss_non_max_radius: float = 0.5
    iss_gamma_21: float = 0.975
    iss_gamma_32: float = 0.975
    iss_min_neighbors: int = 5
    rscs_radius: float = 1.0


# ------------------------------------------------------------------ detectors (indices)

def random_sampling(points: np.ndarray, num: int, rng: np.random.Generator) -> np.ndarray:
    """``min(num, N)`` distinct random indices into ``points (N, 3)``; (K,) int64."""
    n = len(points)
    return np.sort(rng.choice(n, size=min(num, n), replace=False)).astype(np.int64)


def random_sphere_cover_set(points: np.ndarray, radius: float, rng: np.random.Generator,
                            max_points: int | None = None) -> np.ndarray:
    """Random Sphere Cover Set (Elbaz et al., CVPR 2017), greedy.

    Repeat: pick a random remaining point, keep it, remove every point within ``radius`` of it;
    until no point remains (or ``max_points`` are kept).

    Args:
      points: (N, 3) metres; radius: metres; rng: NumPy generator.
    Returns:
      (K,) int64 indices in the order chosen; every input point lies within ``radius`` of a kept
      one (when ``max_points`` does not stop it early), and kept points are > ``radius`` apart.
    """
    points = np.asarray(points, np.float64)
    n = len(points)
    tree = cKDTree(points)
    removed = np.zeros(n, bool)
    order = rng.permutation(n)
    kept: list[int] = []
    for i in order:
        if removed[i]:
            continue
        kept.append(int(i))
        removed[tree.query_ball_point(points[i], radius)] = True
        if max_points is not None and len(kept) >= max_points:
            break
    return np.asarray(kept, np.int64)


def _o3d_cloud(points: np.ndarray):
    import open3d as o3d
    pcd = o3d.geometry.PointCloud()
    pcd.points = o3d.utility.Vector3dVector(np.asarray(points, np.float64))
    return pcd


def iss_keypoints(points: np.ndarray, rng: np.random.Generator, max_keypoints: int | None = None,
                  cfg: BaselineConfig = BaselineConfig()) -> np.ndarray:
    """Open3D ISS keypoints (Zhong 2009) as indices into ``points (N, 3)``.

    When more than ``max_keypoints`` are found, a seeded random subset is kept (ISS has no score
    that Open3D returns). Returns (K,) int64, sorted.
    """
    import open3d as o3d
    pcd = _o3d_cloud(points)
    kp = o3d.geometry.keypoint.compute_iss_keypoints(
        pcd, salient_radius=cfg.iss_salient_radius, non_max_radius=cfg.iss_non_max_radius,
        gamma_21=cfg.iss_gamma_21, gamma_32=cfg.iss_gamma_32,
        min_neighbors=cfg.iss_min_neighbors)
    kp = np.asarray(kp.points)
    if len(kp) == 0:
        return np.zeros(0, np.int64)
    _, idx = cKDTree(np.asarray(points, np.float64)).query(kp, k=1)
    idx = np.unique(idx.astype(np.int64))
    if max_keypoints is not None and len(idx) > max_keypoints:
        idx = np.sort(rng.choice(idx, size=max_keypoints, replace=False))
    return idx


# ------------------------------------------------------------------ descriptors

def estimate_normals(points: np.ndarray, cfg: BaselineConfig = BaselineConfig()) -> np.ndarray:
    """Open3D normals (radius ``cfg.normal_radius``), oriented towards the cloud's origin.

    The origin is the cloud's own position (clouds are centred on it, REFERENCE.md), so the
    orientation is unchanged by a rotation about z. Returns (N, 3) float64, unit.
    """
    import open3d as o3d
    pcd = _o3d_cloud(points)
    pcd.estimate_normals(o3d.geometry.KDTreeSearchParamHybrid(
        radius=cfg.normal_radius, max_nn=cfg.normal_max_nn))
    pcd.orient_normals_towards_camera_location(np.zeros(3))
    return np.asarray(pcd.normals)


def fpfh_descriptors(points: np.ndarray, indices: np.ndarray, normals: np.ndarray | None = None,
                     cfg: BaselineConfig = BaselineConfig()) -> np.ndarray:
    """Open3D FPFH (Rusu 2009, 33 bins) at ``points[indices]``, support radius ``cfg.fpfh_radius``.

    Args:
      points: (N, 3) metres; indices: (K,) int; normals: optional (N, 3), else estimated.
    Returns:
      (K, 33) float32 histograms (Open3D's scale; compared with Euclidean distance).
    """
    import open3d as o3d
    indices = np.asarray(indices, np.int64)
    if len(indices) == 0:
        return np.zeros((0, 33), np.float32)
    pcd = _o3d_cloud(points)
    pcd.normals = o3d.utility.Vector3dVector(
        estimate_normals(points, cfg) if normals is None else np.asarray(normals, np.float64))
    feat = o3d.pipelines.registration.compute_fpfh_feature(
        pcd, o3d.geometry.KDTreeSearchParamHybrid(radius=cfg.fpfh_radius, max_nn=cfg.fpfh_max_nn),
        indices.tolist())
    return np.asarray(feat.data, np.float32).T.copy()


@functools.partial(jax.jit, static_argnames=("config",))
def _describe_at_jit(variables, points, keypoints, key, config: FeatNetConfig):
    """(descriptors (K, d), attention (K,), orientation (K,) radians) at ``keypoints (K, 3)``."""
    model = FeatNet(config)
    k_ball = None if key is None else jax.random.split(key)[0]
    idx, counts = ball_query(points, keypoints, config.radius, config.nsample, key=k_ball,
                             chunk_size=config.chunk_size)
    grouped = group_points(points, keypoints, idx, config.radius)
    attention, learned = model.apply(variables, grouped, False, method=FeatNet.detect)
    orientation, desc = model.apply(variables, grouped, counts, learned, False,
                                    config.use_rotation, method=FeatNet.orient_and_describe)
    return desc, attention, orientation


def describe_at(variables: Any, points: np.ndarray, keypoints: np.ndarray,
                key: jax.Array | None = None, config: FeatNetConfig = FeatNetConfig()) -> Features:
    """Our descriptor at given keypoints (each cluster rotated by the detector's orientation there).

    Keypoints are padded to ``config.max_keypoints`` rows so that one compiled function serves
    every cloud; more than that raises ValueError.

    Args:
      variables: FeatNet variables; points: (N, 3) metres; keypoints: (K, 3) metres, K <= M.
    Returns:
      NumPy :class:`Features` with M rows; ``scores`` are the detector attention at the keypoints
      (in the given order, not sorted).
    """
    keypoints = np.asarray(keypoints, np.float32).reshape(-1, 3)
    m, k = config.max_keypoints, len(keypoints)
    if k > m:
        raise ValueError(f"describe_at: {k} keypoints > max_keypoints {m}")
    padded = np.zeros((m, 3), np.float32)
    padded[:k] = keypoints
    if k < m and k > 0:
        padded[k:] = keypoints[0]
    desc, att, ori = _describe_at_jit(variables, jnp.asarray(points, jnp.float32),
                                      jnp.asarray(padded), key, config)
    mask = np.arange(m) < k
    desc = np.where(mask[:, None], np.asarray(desc), 0.0).astype(np.float32)
    return Features(padded * mask[:, None], desc,
                    np.where(mask, np.asarray(att), 0.0).astype(np.float32),
                    np.where(mask, np.asarray(ori), 0.0).astype(np.float32),
                    mask, np.int32(k))


def _from_indices(points: np.ndarray, idx: np.ndarray, desc: np.ndarray, m: int) -> Features:
    """NumPy Features with M rows from keypoint indices and their descriptors."""
    k = min(len(idx), m)
    d = desc.shape[1]
    kp = np.zeros((m, 3), np.float32)
    kp[:k] = points[idx[:k]]
    de = np.zeros((m, d), np.float32)
    de[:k] = desc[:k]
    mask = np.arange(m) < k
    return Features(kp, de, np.zeros(m, np.float32), np.zeros(m, np.float32), mask, np.int32(k))


# ------------------------------------------------------------------ methods

MethodFn = Callable[..., Features]


def method_ours(points, variables, config, rng, key, cfg):
    return to_numpy(detect_and_describe(variables, jnp.asarray(points, jnp.float32), key=key,
                                        config=config))


def method_rs_ours(points, variables, config, rng, key, cfg):
    idx = random_sampling(points, config.max_keypoints, rng)
    return describe_at(variables, points, points[idx], key, config)


def method_rscs_ours(points, variables, config, rng, key, cfg):
    idx = random_sphere_cover_set(points, cfg.rscs_radius, rng, max_points=config.max_keypoints)
    return describe_at(variables, points, points[idx], key, config)


def method_iss_ours(points, variables, config, rng, key, cfg):
    idx = iss_keypoints(points, rng, config.max_keypoints, cfg)
    return describe_at(variables, points, points[idx], key, config)


def method_iss_fpfh(points, variables, config, rng, key, cfg):
    idx = iss_keypoints(points, rng, config.max_keypoints, cfg)
    desc = fpfh_descriptors(points, idx, cfg=cfg)
    return _from_indices(points, idx, desc, config.max_keypoints)


#: Method key -> function ``(points (N,3), variables, config, rng, key, cfg) -> Features``.
METHODS: dict[str, MethodFn] = {
    "ours": method_ours,
    "rs_ours": method_rs_ours,
    "rscs_ours": method_rscs_ours,
    "iss_ours": method_iss_ours,
    "iss_fpfh": method_iss_fpfh,
}

#: Display names (paper Table 2 wording).
METHOD_NAMES = {
    "ours": "3DFeat-Net (ours)",
    "rs_ours": "RS + our desc",
    "rscs_ours": "RSCS + our desc",
    "iss_ours": "ISS + our desc",
    "iss_fpfh": "ISS + FPFH",
}

#: Methods that need network weights.
NEEDS_MODEL = {"ours", "rs_ours", "rscs_ours", "iss_ours"}


def compute_features(method: str, points: np.ndarray, variables: Any = None,
                     config: FeatNetConfig = FeatNetConfig(),
                     rng: np.random.Generator | None = None, key: jax.Array | None = None,
                     cfg: BaselineConfig = BaselineConfig()) -> Features:
    """Keypoints + descriptors of ``points (N, 3)`` by ``method`` (a key of :data:`METHODS`).

    Returns NumPy :class:`Features` with ``config.max_keypoints`` rows.
    """
    if method not in METHODS:
        raise ValueError(f"unknown method {method!r}; choose from {sorted(METHODS)}")
    rng = np.random.default_rng(0) if rng is None else rng
    return METHODS[method](np.asarray(points, np.float32), variables, config, rng, key, cfg)
