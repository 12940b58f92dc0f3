"""The two kinds of independent work of a loop-closure run, as picklable tasks that any worker
(this process, or a Dask worker: :mod:`featnet_jax.loop_closure.engine`) can run alone:

- :class:`ScanTask` / :func:`describe_scan`: read one scan, prepare it and extract its features
  into the run's cache (:mod:`featnet_jax.loop_closure.scan_cache`);
- :class:`PairTask` / :func:`register_pair`: register one candidate from the two cached scans
  with the trust rule (:func:`featnet_jax.pipeline.register_described`), checked against the
  trajectory's prior, and return the edge's record (JSON-able, with its evidence).

A worker loads the network once (:func:`model`, cached per process by its :class:`ModelSpec`).
"""
from __future__ import annotations

import dataclasses
import functools
import math
from typing import Any

import numpy as np

from featnet_jax.config import FeatNetConfig, RansacConfig
from featnet_jax.geometry import rre_deg, rte
from featnet_jax.io import load_cloud
from featnet_jax.loop_closure import scan_cache
from featnet_jax.pipeline import describe, register_described
from featnet_jax.preparation import Preparation
from featnet_jax.pretrained import load_model

#: Range at which a yaw error of the prior is converted into a match radius, metres (the
#: clouds' extent after preparation: the original's 30 m crop about the sensor).
PRIOR_RANGE_M = 30.0


@dataclasses.dataclass(frozen=True)
class ModelSpec:
    """Which network a worker loads: ``checkpoint`` (a path) or shipped ``weights`` by name
    (both None: the default), with ``config`` (the inference settings to use, None: the
    weights' own)."""

    checkpoint: str | None = None
    weights: str | None = None
    config: FeatNetConfig | None = None


@functools.lru_cache(maxsize=2)
def model(spec: ModelSpec) -> tuple[Any, FeatNetConfig]:
    """``(variables, config)`` of ``spec``, loaded once per process."""
    variables, config, _ = load_model(spec.checkpoint, spec.weights)
    return variables, spec.config or config


@dataclasses.dataclass(frozen=True)
class ScanTask:
    """Describe scan ``index`` (file ``path``) into ``cache_dir``; ``seed`` and ``index`` seed
    its random subset; ``cols``: a ``.bin`` file's column count (None: inferred)."""

    index: int
    path: str
    cache_dir: str
    spec: ModelSpec
    preparation: Preparation
    seed: int = 0
    cols: int | None = None


def describe_scan(task: ScanTask) -> int:
    """Run a :class:`ScanTask` (skipped when its cache file exists); returns the scan's valid
    keypoints."""
    out = scan_cache.scan_file(task.cache_dir, task.index)
    if out.exists():
        return int(scan_cache.load(out).features.num_valid)
    variables, config = model(task.spec)
    points = load_cloud(task.path, task.cols, config.min_points)
    rng = np.random.default_rng([task.seed, task.index])
    described = describe(points, variables, config, task.preparation, rng, task.path)
    scan_cache.save(out, described)
    return int(described.features.num_valid)


@dataclasses.dataclass(frozen=True)
class PriorGate:
    """How far a loop edge may lie from the trajectory's relative pose (the prior) and still
    be kept, and how the prior restricts RANSAC's matches.

    The defaults allow for a hand-held Lidar-inertial odometry's yaw drift (up to ~5 deg per
    100 m); a vehicle's Lidar odometry drifts less (~1 deg per 100 m), and a smaller
    ``yaw_drift_deg_per_m`` then refuses more wrong answers.

    Attributes:
      floor_m: the translation allowance at zero distance travelled, metres.
      drift_per_m: the translation allowance added per metre travelled between the scans.
      floor_deg: the rotation allowance at zero distance travelled, degrees.
      yaw_drift_deg_per_m: the rotation allowance added per metre travelled, degrees.
    """

    floor_m: float = 3.0
    drift_per_m: float = 0.02
    floor_deg: float = 5.0
    yaw_drift_deg_per_m: float = 0.05

    def bounds(self, travelled_m: float) -> tuple[float, float]:
        """``(metres, degrees)`` a loop edge may lie from the prior after ``travelled_m``."""
        return (self.floor_m + self.drift_per_m * travelled_m,
                self.floor_deg + self.yaw_drift_deg_per_m * travelled_m)

    def match_radius(self, travelled_m: float) -> float:
        """The radius within which a putative match must agree with the prior, metres: the
        translation allowance plus the rotation allowance at :data:`PRIOR_RANGE_M`."""
        m, deg = self.bounds(travelled_m)
        return m + PRIOR_RANGE_M * math.radians(deg)


@dataclasses.dataclass(frozen=True)
class PairTask:
    """Register candidate scan ``j`` (source) into scan ``i``'s frame (target) from the cache.

    Attributes:
      i, j: scan indices (``j < i``); cache_dir: the features cache.
      spec: the network's :class:`ModelSpec` (its config is recorded; no inference runs).
      prior: (4, 4) the trajectory's ``inv(P_i) @ P_j``, or None (positions only: no usable
        relative rotation): then RANSAC sees every match and no gate applies.
      travelled_m: distance travelled between the scans by the trajectory, metres.
      gate: the :class:`PriorGate`; ransac: RANSAC settings; icp: answer with ICP when it
        fits better (:func:`featnet_jax.pipeline.decide`); seed: RANSAC's seed.
    """

    i: int
    j: int
    cache_dir: str
    spec: ModelSpec
    prior: tuple | None
    travelled_m: float
    gate: PriorGate = PriorGate()
    ransac: RansacConfig = RansacConfig()
    icp: bool = True
    seed: int = 0


def _matrix(T: np.ndarray) -> list[list[float]]:
    return [[round(float(v), 8) for v in row] for row in np.asarray(T)]


def register_pair(task: PairTask) -> dict[str, Any]:
    """Run a :class:`PairTask`. Returns the edge's record: ``i``, ``j``, ``trusted`` (the trust
    rule passed and the answer lies within the gate's bounds of the prior), ``failure`` (why
    not, or None), ``transform`` (4x4: scan j's points into scan i's frame), the RANSAC and ICP
    transforms, the prior and the answer's offset from it (m, deg), the counts and the trust
    statistics."""
    _, config = model(task.spec)
    src = scan_cache.load(scan_cache.scan_file(task.cache_dir, task.j))
    tgt = scan_cache.load(scan_cache.scan_file(task.cache_dir, task.i))
    prior = None if task.prior is None else np.asarray(task.prior, np.float64)
    kwargs = {}
    if prior is not None:
        kwargs = {"init": prior, "init_radius": task.gate.match_radius(task.travelled_m)}
    reg = register_described(src, tgt, config, task.ransac, seed=task.seed, icp=task.icp,
                             **kwargs)
    record = {"i": task.i, "j": task.j, "travelled_m": round(task.travelled_m, 3),
              **{k: v for k, v in reg.to_dict().items()
                 if k in ("num_inliers", "null_inliers", "inlier_excess", "putative_matches",
                          "ransac_iterations", "trust", "timing_s")},
              "transform": _matrix(reg.transform),
              "transform_ransac": _matrix(reg.transform_ransac)}
    failure = reg.failure
    if prior is not None:
        off_m, off_deg = rte(reg.transform, prior), rre_deg(reg.transform, prior)
        lim_m, lim_deg = task.gate.bounds(task.travelled_m)
        record.update(prior=_matrix(prior), prior_offset_m=round(off_m, 4),
                      prior_offset_deg=round(off_deg, 4), gate_m=round(lim_m, 3),
                      gate_deg=round(lim_deg, 3))
        if failure is None and (off_m > lim_m or off_deg > lim_deg):
            failure = (f"{off_m:.2f} m, {off_deg:.1f} deg from the trajectory's prior (allowed "
                       f"{lim_m:.2f} m, {lim_deg:.1f} deg after {task.travelled_m:.0f} m)")
    record.update(trusted=failure is None, failure=failure)
    return record
