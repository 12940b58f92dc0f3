"""The registration evaluation loop of the paper (Table 2, Fig. 4) and descriptor matching (Table 1).

Registration protocol (REFERENCE.md "Registration and evaluation protocol"), per test pair and
trial:

1. each cloud is randomly rotated about z and randomly downsampled to 16,384 points (seeded by
   ``(seed, pair number, trial)``; the same two clouds serve every method);
2. keypoints + descriptors by each method (:mod:`featnet_jax.evaluation.baselines`);
3. nearest-descriptor matching and RANSAC through :func:`featnet_jax.registration.register_features`
   for every method, so that iteration counts are comparable. By default in the original's
   direction (``EvalSettings.match_direction = "1to2"``, ``computeAndVisualizeMatches.m``): each
   keypoint of cloud 1 (``idx1``) is matched to its nearest descriptor in cloud 2 and the fit is
   ``x1 = R x2 + t``, which is the ground truth's direction (it maps ``idx2`` into ``idx1``'s
   frame); ``"2to1"`` matches cloud 2's keypoints into cloud 1 (this project's earlier default);
4. RTE, RRE, success (RTE < 2 m and RRE < 5 deg), and the Fig. 4 precision counts.

Memory stays bounded: clouds are loaded per pair and dropped; per-pair records are a few numbers.
"""
from __future__ import annotations

import csv
import dataclasses
import os
import time
from pathlib import Path
from typing import Any, Callable, Iterator, Sequence

import jax
import numpy as np
from tqdm import tqdm

from featnet_jax.acceptance import RULE_NMS_RADIUS, trust_evidence, trust_failure
from featnet_jax.config import MIN_KEYPOINTS, FeatNetConfig, RansacConfig
from featnet_jax.errors import DatasetError
from featnet_jax.evaluation import metrics
from featnet_jax.evaluation.baselines import (METHODS, BaselineConfig, compute_features,
                                              estimate_normals, fpfh_descriptors)
from featnet_jax.evaluation.cluster_validation import TABLE1_RADIUS, ClusterValidation
from featnet_jax.evaluation.fpr import fpr95
from featnet_jax.features import Features, to_numpy, valid_rows
from featnet_jax.geometry import random_yaw_transform, rre_deg, rte
from featnet_jax.preparation import local_viewpoint
from featnet_jax.registration import register_features, registration_null
from featnet_jax.verification import verify

#: Order used to derive per-method seeds (stable when methods are added or a subset is chosen).
METHOD_ORDER = list(METHODS)
#: The methods whose keypoints the detector's NMS picks: their ``trusted`` uses the trust rule
#: of the run's keypoint budget (the others': the rule of acceptance.RULE_NMS_RADIUS).
DETECTOR_METHODS = ("ours",)

#: Matching directions of the registration protocol: ``"1to2"`` (the original's: each keypoint
#: of cloud 1 to its nearest descriptor in cloud 2) and ``"2to1"`` (cloud 2's keypoints into
#: cloud 1). The first is the default.
MATCH_DIRECTIONS = ("1to2", "2to1")

#: Columns of pairs.csv.
PAIR_FIELDS = ["method", "pair", "idx1", "idx2", "trial", "success", "trusted", "rte", "rre",
               "iterations",
               "num_inliers", "num_matches", "keypoints1", "keypoints2", "n_overlap",
               "correct_1m", "precision_1m", "time_per_cloud_s", "ransac_s"]


@dataclasses.dataclass(frozen=True)
class EvalSettings:
    """Settings of the registration protocol.

    Attributes:
      num_points: clouds are randomly downsampled to this many points (paper: 16,384).
      rotate: rotate each cloud by a random yaw (paper: yes).
      trials: random rotation/downsampling trials per pair (1 for a test set, 30 for one pair).
      seed: base seed of everything random (clouds, sampling baselines, RANSAC).
      thresholds: distance thresholds of the precision curve, metres.
      match_direction: ``"1to2"`` (the original's, default): each keypoint of cloud 1 matched to
        its nearest descriptor in cloud 2; ``"2to1"``: cloud 2's keypoints matched into cloud 1.
        Either way the reported transform maps cloud 2 into cloud 1 (see :func:`evaluate_pair`).
    """

    num_points: int = 16384
    rotate: bool = True
    trials: int = 1
    seed: int = 0
    thresholds: tuple[float, ...] = tuple(float(x) for x in metrics.DEFAULT_THRESHOLDS)
    match_direction: str = MATCH_DIRECTIONS[0]

    def __post_init__(self):
        if self.match_direction not in MATCH_DIRECTIONS:
            raise ValueError(f"match_direction {self.match_direction!r}: choose one of "
                             f"{', '.join(MATCH_DIRECTIONS)}")


# ------------------------------------------------------------------------------ one pair

def prepare_cloud(points: np.ndarray, rng: np.random.Generator, num_points: int = 16384,
                  rotate: bool = True) -> tuple[np.ndarray, np.ndarray]:
    """Random yaw + random downsampling of the protocol.

    Args:
      points: (N, 3) metres. rng: generator. num_points: kept points (all, shuffled, when N is
        smaller). rotate: apply a uniform random rotation about z.
    Returns:
      ``(points (min(N, num_points), 3) float32 in random order, T_rot (4, 4))`` with
      ``out = T_rot applied to the kept input points``.
    """
    points = np.asarray(points, np.float32)[:, :3]
    T = random_yaw_transform(rng) if rotate else np.eye(4)
    idx = rng.permutation(len(points))[:num_points]
    out = (points[idx].astype(np.float64) @ T[:3, :3].T + T[:3, 3]).astype(np.float32)
    return out, T


def augmented_ground_truth(T_2to1: np.ndarray, T_rot1: np.ndarray, T_rot2: np.ndarray) -> np.ndarray:
    """Ground truth between the augmented clouds: ``T_rot1 @ T_2to1 @ T_rot2^-1`` (4, 4)."""
    return np.asarray(T_rot1) @ np.asarray(T_2to1) @ np.linalg.inv(np.asarray(T_rot2))


def _block(f: Features) -> Features:
    return jax.block_until_ready(f)


def evaluate_pair(points1: np.ndarray, points2: np.ndarray, T_2to1: np.ndarray,
                  methods: Sequence[str], variables: Any, config: FeatNetConfig,
                  ransac_config: RansacConfig, rng_seed: Sequence[int],
                  thresholds: np.ndarray = metrics.DEFAULT_THRESHOLDS,
                  baseline_config: BaselineConfig = BaselineConfig(),
                  warm: set | None = None,
                  match_direction: str = MATCH_DIRECTIONS[0]) -> list[dict[str, Any]]:
    """Register one (already augmented) pair with every method.

    Args:
      points1, points2: (N1, 3), (N2, 3) metres, each in its own frame.
      T_2to1: (4, 4) ground truth mapping cloud 2 into cloud 1.
      methods: method keys; variables/config: the network (unused by ``iss_fpfh``).
      ransac_config: RANSAC settings shared by all methods.
      rng_seed: integers seeding this pair's randomness (per method: ``rng_seed + [method id]``).
      warm: set of method keys already compiled; a method not in it is run once untimed first so
        that compile time does not count in ``time_per_cloud_s`` (the set is updated).
      match_direction: ``"1to2"`` (the original's): cloud 1's keypoints are matched into cloud 2
        and RANSAC runs on (cloud 1 keypoint, matched cloud 2 keypoint); its transform maps
        cloud 1 into cloud 2 and is inverted. Rigid least squares is symmetric (the same
        residual norms, so the same inliers, samples and iteration counts as fitting
        ``x1 = R x2 + t`` on those correspondences, the original's ``ransacfitRt``), so the
        inverse is that fit. ``"2to1"``: cloud 2's keypoints are matched into cloud 1 and the
        transform is used as it is.
    Returns:
      One record per method (see ``PAIR_FIELDS`` and :func:`metrics.aggregate_registration`);
      ``rte``/``rre`` compare the estimate of cloud 2 -> cloud 1 with ``T_2to1`` in both
      directions; ``num_matches`` counts the matched keypoints of the matching direction's
      first cloud.
    """
    records = []
    for method in methods:
        rng, k_ransac = method_streams(rng_seed, method)
        if warm is not None and method not in warm:
            _block(compute_features(method, points1, variables, config,
                                    np.random.default_rng(0), None, baseline_config))
            warm.add(method)
        t0 = time.perf_counter()
        f1 = _block(compute_features(method, points1, variables, config, rng, None,
                                     baseline_config))
        f2 = _block(compute_features(method, points2, variables, config, rng, None,
                                     baseline_config))
        t1 = time.perf_counter()
        rec = register_and_score(f1, f2, points2, T_2to1, k_ransac, ransac_config, thresholds,
                                 match_direction, points1=points1,
                                 nms_radius=(config.nms_radius if method in DETECTOR_METHODS
                                             and config is not None else RULE_NMS_RADIUS))
        records.append({"method": method, **rec, "time_per_cloud_s": (t1 - t0) / 2})
    return records


def method_streams(rng_seed: Sequence[int], method: str) -> tuple[np.random.Generator, jax.Array]:
    """The random streams of ``method`` on one pair: ``(rng`` of the sampling baselines, RANSAC
    key``)``, from ``rng_seed + [the method's index in METHOD_ORDER]``."""
    ss = np.random.SeedSequence(list(rng_seed) + [METHOD_ORDER.index(method)])
    s_rng, s_key = ss.spawn(2)
    return (np.random.default_rng(s_rng),
            jax.random.PRNGKey(int(s_key.generate_state(1)[0])))


def register_and_score(f1: Features, f2: Features, points2: np.ndarray, T_2to1: np.ndarray,
                       key: jax.Array, ransac_config: RansacConfig,
                       thresholds: np.ndarray = metrics.DEFAULT_THRESHOLDS,
                       match_direction: str = MATCH_DIRECTIONS[0],
                       points1: np.ndarray | None = None,
                       nms_radius: float = RULE_NMS_RADIUS) -> dict[str, Any]:
    """Steps 3-4 of the protocol for one pair's features (see :func:`evaluate_pair`): matching
    and RANSAC in ``match_direction`` with ``key``, RTE / RRE against ``T_2to1``, success and
    the Fig. 4 precision counts (``points2 (N2, 3)``: all of cloud 2, for the overlap test).
    With ``points1 (N1, 3)`` also ``trusted``: whether ``register``'s trust rule accepts the
    result (:func:`trusted`), judged as ``register`` judges it (the rule of the keypoint
    budget ``nms_radius``, metres).

    Returns the record fields of :func:`evaluate_pair` but ``method`` and ``time_per_cloud_s``.
    """
    t1 = time.perf_counter()
    if match_direction == "1to2":
        pair = (f1, f2, points1, points2)
        res = jax.block_until_ready(register_features(f1, f2, key, ransac_config))
        T_est = np.linalg.inv(np.asarray(res.transform, np.float64))
    elif match_direction == "2to1":
        pair = (f2, f1, points2, points1)
        res = jax.block_until_ready(register_features(f2, f1, key, ransac_config))
        T_est = np.asarray(res.transform, np.float64)
    else:
        raise ValueError(f"match_direction {match_direction!r}: choose one of "
                         f"{', '.join(MATCH_DIRECTIONS)}")
    t2 = time.perf_counter()
    trust = None if points1 is None else trusted(*pair, res, key, ransac_config, nms_radius)
    e_t, e_r = rte(T_est, T_2to1), rre_deg(T_est, T_2to1)
    kp1, d1 = valid_rows(f1)
    kp2, d2 = valid_rows(f2)
    n_ov, correct = metrics.keypoint_precision(kp1, d1, kp2, d2, points2, T_2to1, thresholds)
    i1 = metrics.threshold_index(thresholds, 1.0)
    return {
        "success": bool(res.success) and metrics.is_success(e_t, e_r),
        "trusted": trust,
        "model_found": bool(res.success),
        "rte": e_t, "rre": e_r,
        "iterations": int(res.iterations),
        "num_inliers": int(res.num_inliers),
        "num_matches": int(res.num_matches),
        "keypoints1": int(len(kp1)), "keypoints2": int(len(kp2)),
        "n_overlap": n_ov, "correct": correct,
        "correct_1m": int(correct[i1]),
        "precision_1m": float(correct[i1] / n_ov) if n_ov else float("nan"),
        "ransac_s": t2 - t1,
    }


def trusted(f_src: Features, f_tgt: Features, points_src: np.ndarray, points_tgt: np.ndarray,
            result, key: jax.Array, ransac_config: RansacConfig,
            nms_radius: float = RULE_NMS_RADIUS) -> bool:
    """Whether ``register``'s rule trusts ``result`` (:func:`register_features` of ``f_src``
    into ``f_tgt``, local clouds ``points_src (N1, 3)``, ``points_tgt (N2, 3)``): enough
    keypoints and a model (:data:`featnet_jax.config.MIN_KEYPOINTS`), then
    :func:`featnet_jax.acceptance.trust_failure` of its evidence (chance consensus and
    :func:`featnet_jax.verification.verify`), RANSAC's answer, under the rule calibrated for
    the keypoint budget ``nms_radius`` (metres)."""
    if (min(int(f_src.num_valid), int(f_tgt.num_valid)) < MIN_KEYPOINTS
            or not bool(result.success)):
        return False
    f_src, f_tgt = to_numpy(f_src), to_numpy(f_tgt)
    null = int(registration_null(f_src, f_tgt, result, key, ransac_config))
    # the viewpoints as register's default finds them: each frame's origin when the cloud
    # looks like one scan from there
    viewpoints = tuple(local_viewpoint(p, np.zeros(3), None, "auto")
                       for p in (points_src, points_tgt))
    v = verify(f_src, f_tgt, np.asarray(result.tgt_idx), np.asarray(result.transform, np.float64),
               np.asarray(points_src, np.float32), np.asarray(points_tgt, np.float32), key,
               ransac_config, viewpoints=viewpoints)
    return trust_failure(trust_evidence(int(result.num_inliers), int(result.num_matches), null,
                                        v), nms_radius=nms_radius) is None


# ------------------------------------------------------------------------------ the loop

def iter_trials(dataset, trials: int, max_pairs: int | None = None
                ) -> Iterator[tuple[int, int, int, int, np.ndarray]]:
    """Yields ``(pair number, idx1, idx2, trial, T_2to1)``; pairs in file order."""
    for p, (i1, i2, T) in enumerate(dataset.test_pairs()):
        if max_pairs is not None and p >= max_pairs:
            return
        for trial in range(trials):
            yield p, i1, i2, trial, T


def count_trials(dataset, trials: int, max_pairs: int | None = None) -> int:
    n = sum(1 for _ in dataset.test_pairs())
    return (n if max_pairs is None else min(n, max_pairs)) * trials


def evaluate_registration(dataset, methods: Sequence[str], variables: Any,
                          config: FeatNetConfig = FeatNetConfig(),
                          ransac_config: RansacConfig = RansacConfig(),
                          settings: EvalSettings = EvalSettings(), max_pairs: int | None = None,
                          baseline_config: BaselineConfig = BaselineConfig(),
                          pairs_csv: str | os.PathLike | None = None, progress: bool = True,
                          on_record: Callable[[dict], None] | None = None) -> dict[str, dict]:
    """The paper's registration evaluation over a dataset's test pairs.

    Args:
      dataset: a reader with ``test_pairs()`` and ``load_test_cloud(idx)``.
      methods: keys of :data:`baselines.METHODS`.
      variables, config: network variables and config (for the methods using our network).
      ransac_config: shared RANSAC settings. settings: protocol settings (trials, seed, ...).
      max_pairs: evaluate only the first pairs. pairs_csv: write one row per pair and method.
      progress: tqdm bar over pairs x trials.
    Returns:
      ``{method: aggregate}`` (see :func:`metrics.aggregate_registration`).
    """
    unknown = [m for m in methods if m not in METHODS]
    if unknown:
        raise ValueError(f"unknown methods {unknown}; choose from {METHOD_ORDER}")
    thresholds = np.asarray(settings.thresholds)
    per_method: dict[str, list[dict]] = {m: [] for m in methods}
    total = count_trials(dataset, settings.trials, max_pairs)
    fh = writer = None
    if pairs_csv is not None:
        Path(pairs_csv).parent.mkdir(parents=True, exist_ok=True)
        fh = open(pairs_csv, "w", newline="")
        writer = csv.DictWriter(fh, fieldnames=PAIR_FIELDS, extrasaction="ignore")
        writer.writeheader()
    warm: set = set()
    try:
        bar = tqdm(iter_trials(dataset, settings.trials, max_pairs), total=total,
                   desc="pairs", unit="pair", disable=not progress, dynamic_ncols=True)
        for p, i1, i2, trial, T in bar:
            rng = np.random.default_rng([settings.seed, p, trial])
            c1 = dataset.load_test_cloud(i1)[:, :3]
            c2 = dataset.load_test_cloud(i2)[:, :3]
            c1, R1 = prepare_cloud(c1, rng, settings.num_points, settings.rotate)
            c2, R2 = prepare_cloud(c2, rng, settings.num_points, settings.rotate)
            T_aug = augmented_ground_truth(T, R1, R2)
            recs = evaluate_pair(c1, c2, T_aug, methods, variables, config, ransac_config,
                                 [settings.seed, p, trial], thresholds, baseline_config, warm,
                                 settings.match_direction)
            del c1, c2
            for r in recs:
                r.update(pair=p, idx1=i1, idx2=i2, trial=trial)
                per_method[r["method"]].append(
                    {k: r[k] for k in ("rte", "rre", "success", "trusted", "iterations",
                                       "time_per_cloud_s", "n_overlap", "correct")})
                if writer is not None:
                    writer.writerow({k: (f"{v:.6g}" if isinstance(v, float) else v)
                                     for k, v in r.items() if k in PAIR_FIELDS})
                if on_record is not None:
                    on_record(r)
            if fh is not None:
                fh.flush()
            if progress:
                bar.set_postfix({m: f"{np.mean([x['success'] for x in per_method[m]]):.0%}"
                                 for m in methods})
    finally:
        if fh is not None:
            fh.close()
    return {m: metrics.aggregate_registration(per_method[m], thresholds) for m in methods}


# ------------------------------------------------------------------------------ Table 1

def fpfh_cluster_descriptor(cluster: np.ndarray,
                            baseline_config: BaselineConfig = BaselineConfig()) -> np.ndarray:
    """FPFH (r = 2 m, normals r = 1 m) at the cluster point nearest the origin; (33,) float32."""
    pts = np.asarray(cluster, np.float64)[:, :3]
    centre = int(np.argmin(np.sum(pts ** 2, axis=1)))
    cfg = baseline_config._replace(fpfh_radius=TABLE1_RADIUS)
    return fpfh_descriptors(pts, np.array([centre]), estimate_normals(pts, cfg), cfg)[0]


def evaluate_descriptors(dataset, variables: Any, config: FeatNetConfig = FeatNetConfig(),
                         methods: Sequence[str] = ("ours", "fpfh"), max_pairs: int | None = None,
                         progress: bool = True,
                         baseline_config: BaselineConfig = BaselineConfig()
                         ) -> dict[str, dict[str, Any]]:
    """Descriptor matching on ``clusters/`` (paper Table 1): FPR at 95 % recall and the ROC.

    Every method describes the cluster centre with r = ``TABLE1_RADIUS`` (2 m). Ours goes the
    route of the validation during training (:class:`ClusterValidation`: the ball's first
    ``nsample`` points in file order, rotated into the detector's orientation when
    ``config.use_rotation``); pairs with an empty ball are left out there.

    Returns ``{method: {"fpr95", "num_pairs", "num_matching", "distances" (P,) float64,
    "labels" (P,) bool}}`` with Euclidean descriptor distances.
    """
    unknown = [m for m in methods if m not in ("ours", "fpfh")]
    if unknown:
        raise ValueError(f"unknown descriptor {unknown[0]!r}; choose from ours, fpfh")
    pairs = dataset.cluster_pairs()
    if max_pairs is not None:
        pairs = pairs[:max_pairs]
    labels = np.array([lab for _, _, lab in pairs], bool)
    if labels.all() or not labels.any():
        raise DatasetError(f"{dataset.root}: clusters/ needs both matching and non-matching pairs")
    dist, lab = {}, {}
    if "ours" in methods:
        ours = ClusterValidation(dataset, config.replace(radius=TABLE1_RADIUS),
                                 max_pairs=max_pairs)
        dist["ours"], lab["ours"] = ours.distances(variables).astype(np.float64), ours.labels
    if "fpfh" in methods:
        d = np.zeros(len(pairs))
        for i, (f0, f1, _) in enumerate(tqdm(pairs, desc="cluster pairs (FPFH)",
                                             disable=not progress, dynamic_ncols=True)):
            a = fpfh_cluster_descriptor(dataset.load_cluster(f0), baseline_config)
            b = fpfh_cluster_descriptor(dataset.load_cluster(f1), baseline_config)
            d[i] = float(np.linalg.norm(a.astype(np.float64) - b))
        dist["fpfh"], lab["fpfh"] = d, labels
    return {m: {"fpr95": fpr95(dist[m][lab[m]], dist[m][~lab[m]]), "num_pairs": len(lab[m]),
                "num_matching": int(lab[m].sum()), "distances": dist[m], "labels": lab[m]}
            for m in methods}

