"""The registration evaluation loop of the paper (Table 2, Fig. 4) and descriptor matching (Table 1).

Registration protocol (REFERENCE.md "Registration and evaluation protocol"), per test pair and
trial:

1. each cloud is randomly rotated about z and randomly downsampled to 16,384 points (seeded by
   ``(seed, pair number, trial)``; the same two clouds serve every method);
2. keypoints + descriptors by each method (:mod:`featnet_jax.evaluation.baselines`);
3. nearest-descriptor matching and RANSAC through :func:`featnet_jax.registration.register_features`
   for every method, so that iteration counts are comparable; cloud 2 (``idx2``) is the source and
   cloud 1 the target, so the estimate is directly comparable to the ground truth, which maps
   ``idx2`` into ``idx1``'s frame;
4. RTE, RRE, success (RTE < 2 m and RRE < 5 deg), and the Fig. 4 precision counts.

Memory stays bounded: clouds are loaded per pair and dropped; per-pair records are a few numbers.
"""
from __future__ import annotations

import csv
import dataclasses
import os
import time
import warnings
from pathlib import Path
from typing import Any, Callable, Iterator, Sequence

import jax
import numpy as np

from featnet_jax.config import FeatNetConfig, RansacConfig
from featnet_jax.errors import DatasetError
from featnet_jax.evaluation import metrics
from featnet_jax.evaluation.baselines import (METHODS, BaselineConfig, compute_features,
                                              describe_at, estimate_normals, fpfh_descriptors)
from featnet_jax.features import Features
from featnet_jax.geometry import make_transform, quat_to_matrix, random_yaw_transform, rre_deg, rte

#: Order used to derive per-method seeds (stable when methods are added or a subset is chosen).
METHOD_ORDER = list(METHODS)

#: Columns of pairs.csv.
PAIR_FIELDS = ["method", "pair", "idx1", "idx2", "trial", "success", "rte", "rre", "iterations",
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
    """

    num_points: int = 16384
    rotate: bool = True
    trials: int = 1
    seed: int = 0
    thresholds: tuple[float, ...] = tuple(float(x) for x in metrics.DEFAULT_THRESHOLDS)


# ------------------------------------------------------------------------------ datasets

#: Ground truth of the real Oxford example pair (REFERENCE.md, test case 26 of the Oxford test
#: set): maps oxford_456 into oxford_270's frame.
EXAMPLE_T = (11.2205663032545, 4.91111082490333, 0.113109519604)
EXAMPLE_Q = (0.949471387446567, -0.00459102089212152, -0.000201595593149864, -0.313819958426285)


class ExampleDataset:
    """The real Oxford example pair of ``data/3dfeatnet_example`` (``oxford_{270,456}.bin``)."""

    name = "example"

    def __init__(self, root: str | os.PathLike):
        self.root = Path(root)
        for i in (270, 456):
            if not (self.root / f"oxford_{i}.bin").is_file():
                raise DatasetError(f"{self.root / f'oxford_{i}.bin'}: missing file (the Oxford "
                                   "example pair; expected ../shared/data/3dfeatnet_example)")

    def test_pairs(self) -> Iterator[tuple[int, int, np.ndarray]]:
        yield 270, 456, make_transform(quat_to_matrix(np.array(EXAMPLE_Q)), np.array(EXAMPLE_T))

    def load_test_cloud(self, idx: int) -> np.ndarray:
        from featnet_jax.datasets.base import read_layout_bin
        return read_layout_bin(self.root / f"oxford_{idx}.bin")


def get_eval_dataset(name: str, root: str | os.PathLike):
    """A dataset reader for ``name`` (``example`` or any of ``featnet_jax.datasets.DATASETS``)."""
    if name == "example":
        return ExampleDataset(root)
    from featnet_jax.datasets import get_dataset
    return get_dataset(name, root)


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


def _valid(f: Features) -> tuple[np.ndarray, np.ndarray]:
    m = np.asarray(f.mask, bool)
    return np.asarray(f.keypoints)[m], np.asarray(f.descriptors)[m]


def _block(f: Features) -> Features:
    return jax.block_until_ready(f)


def evaluate_pair(points1: np.ndarray, points2: np.ndarray, T_2to1: np.ndarray,
                  methods: Sequence[str], variables: Any, config: FeatNetConfig,
                  ransac_config: RansacConfig, rng_seed: Sequence[int],
                  thresholds: np.ndarray = metrics.DEFAULT_THRESHOLDS,
                  baseline_config: BaselineConfig = BaselineConfig(),
                  warm: set | None = None) -> list[dict[str, Any]]:
    """Register one (already augmented) pair with every method.

    Args:
      points1, points2: (N1, 3), (N2, 3) metres, each in its own frame.
      T_2to1: (4, 4) ground truth mapping cloud 2 into cloud 1.
      methods: method keys; variables/config: the network (unused by ``iss_fpfh``).
      ransac_config: RANSAC settings shared by all methods.
      rng_seed: integers seeding this pair's randomness (per method: ``rng_seed + [method id]``).
      warm: set of method keys already compiled; a method not in it is run once untimed first so
        that compile time does not count in ``time_per_cloud_s`` (the set is updated).
    Returns:
      One record per method (see ``PAIR_FIELDS`` and :func:`metrics.aggregate_registration`).
    """
    from featnet_jax.registration import register_features

    records = []
    i1 = metrics.threshold_index(thresholds, 1.0)
    for method in methods:
        mid = METHOD_ORDER.index(method)
        ss = np.random.SeedSequence(list(rng_seed) + [mid])
        s_rng, s_key = ss.spawn(2)
        rng = np.random.default_rng(s_rng)
        k_ransac = jax.random.PRNGKey(int(s_key.generate_state(1)[0]))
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
        res = jax.block_until_ready(register_features(f2, f1, k_ransac, ransac_config))
        t2 = time.perf_counter()
        T_est = np.asarray(res.transform, np.float64)
        e_t, e_r = rte(T_est, T_2to1), rre_deg(T_est, T_2to1)
        kp1, d1 = _valid(f1)
        kp2, d2 = _valid(f2)
        n_ov, correct = metrics.keypoint_precision(kp1, d1, kp2, d2, points2, T_2to1, thresholds)
        records.append({
            "method": method,
            "success": bool(res.success) and metrics.is_success(e_t, e_r),
            "model_found": bool(res.success),
            "rte": e_t, "rre": e_r,
            "iterations": int(res.iterations),
            "num_inliers": int(res.num_inliers),
            "num_matches": int(res.num_matches),
            "keypoints1": int(len(kp1)), "keypoints2": int(len(kp2)),
            "n_overlap": n_ov, "correct": correct,
            "correct_1m": int(correct[i1]),
            "precision_1m": float(correct[i1] / n_ov) if n_ov else float("nan"),
            "time_per_cloud_s": (t1 - t0) / 2, "ransac_s": t2 - t1,
        })
    return records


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
    from tqdm import tqdm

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
                                 [settings.seed, p, trial], thresholds, baseline_config, warm)
            del c1, c2
            for r in recs:
                r.update(pair=p, idx1=i1, idx2=i2, trial=trial)
                per_method[r["method"]].append(
                    {k: r[k] for k in ("rte", "rre", "success", "iterations",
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

def _bucket(n: int) -> int:
    """Padded size of a cluster (next power of two >= 256) to bound recompilation."""
    return max(256, 1 << int(np.ceil(np.log2(max(n, 1)))))


def our_cluster_descriptor(variables: Any, cluster: np.ndarray, config: FeatNetConfig) -> np.ndarray:
    """Our descriptor of a cluster centred at the origin (paper Table 1 protocol, r = 2 m).

    Points are padded (far away, outside every ball) to a power-of-two count so that few shapes
    are compiled. Returns (d,) float32.
    """
    pts = np.asarray(cluster, np.float32)[:, :3]
    n = _bucket(len(pts))
    padded = np.full((n, 3), 1e4, np.float32)
    padded[:len(pts)] = pts
    cfg1 = config.replace(max_keypoints=1, radius=2.0)
    f = describe_at(variables, padded, np.zeros((1, 3), np.float32), None, cfg1)
    return np.asarray(f.descriptors[0])


def fpfh_cluster_descriptor(cluster: np.ndarray,
                            baseline_config: BaselineConfig = BaselineConfig()) -> np.ndarray:
    """FPFH (r = 2 m, normals r = 1 m) at the cluster point nearest the origin; (33,) float32."""
    pts = np.asarray(cluster, np.float64)[:, :3]
    centre = int(np.argmin(np.sum(pts ** 2, axis=1)))
    cfg = baseline_config._replace(fpfh_radius=2.0)
    return fpfh_descriptors(pts, np.array([centre]), estimate_normals(pts, cfg), cfg)[0]


def evaluate_descriptors(dataset, variables: Any, config: FeatNetConfig = FeatNetConfig(),
                         methods: Sequence[str] = ("ours", "fpfh"), max_pairs: int | None = None,
                         progress: bool = True,
                         baseline_config: BaselineConfig = BaselineConfig()
                         ) -> dict[str, dict[str, Any]]:
    """Descriptor matching on ``clusters/`` (paper Table 1): FPR at 95 % recall and the ROC.

    Returns ``{method: {"fpr95", "num_pairs", "num_matching", "distances" (P,), "labels" (P,)}}``
    with Euclidean descriptor distances.
    """
    from tqdm import tqdm

    from featnet_jax.evaluation.fpr import fpr95

    pairs = dataset.cluster_pairs()
    if max_pairs is not None:
        pairs = pairs[:max_pairs]
    dist = {m: np.zeros(len(pairs)) for m in methods}
    labels = np.array([lab for _, _, lab in pairs], bool)
    if labels.all() or not labels.any():
        raise DatasetError(f"{dataset.root}: clusters/ needs both matching and non-matching pairs")
    for i, (f0, f1, _) in enumerate(tqdm(pairs, desc="cluster pairs", disable=not progress,
                                         dynamic_ncols=True)):
        c0, c1 = dataset.load_cluster(f0), dataset.load_cluster(f1)
        for m in methods:
            if m == "ours":
                a = our_cluster_descriptor(variables, c0, config)
                b = our_cluster_descriptor(variables, c1, config)
            elif m == "fpfh":
                a = fpfh_cluster_descriptor(c0, baseline_config)
                b = fpfh_cluster_descriptor(c1, baseline_config)
            else:
                raise ValueError(f"unknown descriptor {m!r}; choose from ours, fpfh")
            dist[m][i] = float(np.linalg.norm(a.astype(np.float64) - b))
    return {m: {"fpr95": fpr95(dist[m][labels], dist[m][~labels]), "num_pairs": len(pairs),
                "num_matching": int(labels.sum()), "distances": dist[m], "labels": labels}
            for m in methods}


# ------------------------------------------------------------------------------ CLI support

def load_model(checkpoint: str | os.PathLike | None = None) -> tuple[Any, FeatNetConfig, str]:
    """Network variables and config: the shipped weights, or ``checkpoint`` (a ``.msgpack`` file,
    a weights folder or a training workdir of Orbax checkpoints).

    Returns ``(variables, config, description)``; raises :class:`CheckpointError` when missing.
    """
    from featnet_jax import pretrained
    from featnet_jax.errors import CheckpointError

    if checkpoint is None:
        variables, config = pretrained.load_default()
        return variables, config, "shipped default (featnet_jax/weights)"
    if not os.path.exists(checkpoint):
        raise CheckpointError(f"{checkpoint}: no such checkpoint file or folder (pass a .msgpack "
                              "file, a weights folder or a training workdir)")
    variables, config = pretrained.load_variables(checkpoint)
    return variables, config, os.fspath(checkpoint)


def inference_config(config: FeatNetConfig, nms_radius: float | None = None,
                     beta: float | None = None, max_keypoints: int | None = None,
                     matmul_dtype: str | None = None) -> FeatNetConfig:
    """``config`` with the given inference settings replaced (None keeps the config's value)."""
    from featnet_jax.errors import UserError

    kw = {k: v for k, v in dict(nms_radius=nms_radius, beta=beta, max_keypoints=max_keypoints,
                                 matmul_dtype=matmul_dtype).items() if v is not None}
    if kw.get("nms_radius", 1.0) <= 0 or kw.get("beta", 0.0) < 0 or kw.get("max_keypoints", 3) < 3:
        raise UserError(f"invalid inference settings {kw}: need nms_radius > 0, beta >= 0, "
                        "max_keypoints >= 3")
    try:
        return config.replace(**kw)
    except ValueError as e:   # FeatNetConfig's own checks (e.g. an unknown matmul_dtype)
        raise UserError(f"invalid inference settings: {e}") from None


def ransac_config(threshold: float = 1.0, max_iterations: int = 10_000) -> RansacConfig:
    """:class:`RansacConfig` with the given threshold (m) and iteration cap."""
    from featnet_jax.errors import UserError

    if threshold <= 0 or max_iterations < 1:
        raise UserError(f"invalid RANSAC settings: threshold {threshold} m (> 0 needed), "
                        f"max_iterations {max_iterations} (>= 1 needed)")
    base = RansacConfig()
    return base.replace(threshold=float(threshold), max_iterations=int(max_iterations),
                        min_iterations=min(base.min_iterations, int(max_iterations)))


def load_cloud(path: str | os.PathLike, cols: int | None = None, min_points: int = 64) -> np.ndarray:
    """Read a point cloud file (any format of :mod:`featnet_jax.io`), drop NaN/Inf rows (with a
    warning), check ``min_points``; returns ``(N, 3)`` float32. Raises ``PointCloudError``."""
    from featnet_jax.io import clean_points, read_point_cloud

    pc = read_point_cloud(path, cols=cols)
    points, _ = clean_points(pc.points, pc.extra, pc.path, min_points=min_points)
    return np.ascontiguousarray(points, np.float32)


def _fallback_demo_pair(seed: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """A small procedural street (ground, kerbs, facades with recesses, poles, cars, trees) seen
    from two positions 6 m apart, sampled independently with 2 cm noise and 0.2 m voxels."""
    rng = np.random.default_rng(seed)
    surf: list[np.ndarray] = []

    def rect(o, u, v, density=12.0):
        o, u, v = (np.asarray(a, float) for a in (o, u, v))
        n = int(density * np.linalg.norm(u) * np.linalg.norm(v)) + 1
        a, b = rng.uniform(size=(2, n, 1))
        surf.append(o + a * u + b * v)

    def box(c, s):
        c, s = np.asarray(c, float), np.asarray(s, float)
        lo = c - s / 2
        for ax in range(3):
            for side in (0, 1):
                o = lo.copy()
                o[ax] += side * s[ax]
                u, v = np.zeros(3), np.zeros(3)
                u[(ax + 1) % 3], v[(ax + 2) % 3] = s[(ax + 1) % 3], s[(ax + 2) % 3]
                rect(o, u, v)

    rect([-45, -7, 0], [90, 0, 0], [0, 14, 0], 6)                     # road
    for side in (-1, 1):
        rect([-45, side * 7, 0.15], [90, 0, 0], [0, side * 3, 0], 6)  # sidewalk
        rect([-45, side * 7, 0], [90, 0, 0], [0, 0, 0.15])            # kerb
        x = -45.0
        while x < 45:
            w, h, d = rng.uniform(6, 16), rng.uniform(5, 14), rng.uniform(8, 12)
            y0 = side * (10 + rng.uniform(0, 2.5))
            box([x + w / 2, y0 + side * d / 2, h / 2], [w, d, h])
            for k in range(int(w // 3)):                              # window recesses
                box([x + 1.5 + 3 * k, y0 + side * 0.1, rng.uniform(1.5, h - 1)], [1.2, 0.3, 1.4])
            x += w + rng.uniform(0, 4)
        for x in np.arange(-40, 45, rng.uniform(9, 13)):
            box([x, side * 8.5, 2.5], [0.2, 0.2, 5.0])                # poles
            if rng.uniform() < 0.5:
                box([x + 3, side * 5.5, 0.75], [4.2, 1.8, 1.5])       # parked cars
            if rng.uniform() < 0.4:
                c = np.array([x + 5, side * 8.8, 4.0])
                surf.append(c + rng.normal(size=(400, 3)) * [1.3, 1.3, 1.0])  # canopies
    world = np.concatenate(surf)

    def view(centre, yaw):
        pts = world[rng.uniform(size=len(world)) < 0.7]
        pts = pts[np.linalg.norm(pts - centre, axis=1) < 30.0] + rng.normal(0, 0.02, (1, 3))
        pts = pts + rng.normal(0, 0.02, pts.shape)
        _, keep = np.unique(np.floor(pts / 0.2).astype(np.int64), axis=0, return_index=True)
        pts = pts[keep]
        T = make_transform(quat_to_matrix(np.array([np.cos(yaw / 2), 0, 0, np.sin(yaw / 2)])),
                           centre)
        local = (pts - centre) @ T[:3, :3]        # world -> local: R^T (p - c)
        return local.astype(np.float32), T

    c1, T1 = view(np.array([0.0, 0.0, 1.5]), rng.uniform(0, 2 * np.pi))
    c2, T2 = view(np.array([6.0, rng.uniform(-1, 1), 1.5]), rng.uniform(0, 2 * np.pi))
    T_2to1 = np.linalg.inv(T1) @ T2
    p = rng.permutation
    return c1[p(len(c1))], c2[p(len(c2))], T_2to1


def _sim_demo_pair(seed: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Two push-broom drives of one small simulated world, one cloud each near the same place
    (cloud 2 starts 3 m further along), as ``make_synthetic`` builds its test clouds."""
    from featnet_jax.sim import generate as G
    from featnet_jax.sim.world import build_world

    route = 70.0
    world = build_world(int(np.random.SeedSequence([seed, 0]).generate_state(1)[0]), route,
                        G.MARGIN)
    out = []
    for j in range(2):
        rng = np.random.default_rng([seed, 1 + j])
        stream = G._scan_stream(world, rng, G.MARGIN - 1.0, G.MARGIN + route + 1.0)
        cloud, centre = next(G._windows(stream, [G.MARGIN + 5.0 + 3.0 * j], 60.0))
        out.append((cloud[:, :3], np.asarray(centre, np.float64)))
    (c1, o1), (c2, o2) = out
    return c1, c2, make_transform(np.eye(3), o2 - o1)     # local frames: world axes at o_i


def demo_pair(seed: int = 0, num_points: int = 16384
              ) -> tuple[np.ndarray, np.ndarray, np.ndarray, str]:
    """A seeded synthetic pair for ``register --demo``.

    Each cloud is randomly rotated about z and downsampled to ``num_points`` (the test protocol).
    Returns ``(src (N1, 3), tgt (N2, 3), T (4, 4) mapping src into tgt, description)``. Made by
    the simulator (:mod:`featnet_jax.sim`); should its internals be unavailable, by a small
    built-in procedural street instead (the description says which).
    """
    try:
        from featnet_jax.sim import demo_pair as sim_pair  # type: ignore[attr-defined]
        tgt, src, T = sim_pair(seed=seed)
        what = "simulator"
    except ImportError:
        try:
            tgt, src, T = _sim_demo_pair(seed)
            what = "simulator, two drives of one world"
        except Exception as e:  # noqa: BLE001 - the simulator's internals may change
            warnings.warn(f"simulator demo pair unavailable ({type(e).__name__}: {e}); using "
                          "the built-in procedural street")
            tgt, src, T = _fallback_demo_pair(seed)
            what = "built-in procedural street"
    rng = np.random.default_rng([seed, 99])
    tgt, R1 = prepare_cloud(np.asarray(tgt, np.float32), rng, num_points)
    src, R2 = prepare_cloud(np.asarray(src, np.float32), rng, num_points)
    return src, tgt, augmented_ground_truth(np.asarray(T, np.float64), R1, R2), what


def register_clouds(src: np.ndarray, tgt: np.ndarray, variables: Any, config: FeatNetConfig,
                    ransac_config: RansacConfig = RansacConfig(), seed: int = 0, icp: bool = False,
                    icp_distance: float = 1.0) -> dict[str, Any]:
    """Register ``src (N1, 3)`` into ``tgt``'s frame with our keypoints, descriptors and RANSAC.

    Returns a JSON-able dict (``transform`` 4x4 list, ``success``, ``failure`` message or None,
    ``keypoints_src/tgt``, ``putative_matches``, ``num_inliers``, ``ransac_iterations``,
    ``timing_s`` per stage, optionally ``icp``) plus ``_features`` (the two NumPy Features) and
    ``_matches`` (matched source keypoints (C, 3), target keypoints (C, 3), inlier mask (C,)).
    """
    from featnet_jax.evaluation.baselines import to_numpy
    from featnet_jax.inference import detect_and_describe
    from featnet_jax.registration import register_features

    timing = {}
    t0 = time.perf_counter()
    f_src = to_numpy(jax.block_until_ready(detect_and_describe(variables, src, config=config)))
    t1 = time.perf_counter()
    f_tgt = to_numpy(jax.block_until_ready(detect_and_describe(variables, tgt, config=config)))
    t2 = time.perf_counter()
    timing["features_src"], timing["features_tgt"] = t1 - t0, t2 - t1
    res = jax.block_until_ready(
        register_features(f_src, f_tgt, jax.random.PRNGKey(seed), ransac_config))
    timing["ransac"] = time.perf_counter() - t2
    T = np.asarray(res.transform, np.float64)
    k_src, k_tgt = int(f_src.num_valid), int(f_tgt.num_valid)
    m = np.asarray(f_src.mask, bool)
    a = f_src.keypoints[m]
    b = f_tgt.keypoints[np.asarray(res.tgt_idx)[m]]
    resid = np.linalg.norm(a @ T[:3, :3].T + T[:3, 3] - b, axis=1)
    inliers = resid < ransac_config.threshold
    failure = None
    if min(k_src, k_tgt) < 3:
        failure = (f"too few keypoints (source {k_src}, target {k_tgt}; RANSAC needs at least 3): "
                   "check the clouds, or lower --beta / --nms_radius")
    elif not bool(res.success):
        failure = (f"RANSAC found no model ({int(res.num_inliers)} inliers among "
                   f"{int(res.num_matches)} matches): the clouds may not overlap")
    out: dict[str, Any] = {
        "success": failure is None, "failure": failure,
        "transform": T.tolist(),
        "keypoints_src": k_src, "keypoints_tgt": k_tgt,
        "putative_matches": int(res.num_matches), "num_inliers": int(res.num_inliers),
        "ransac_iterations": int(res.iterations), "ransac_threshold": ransac_config.threshold,
        "config": {"nms_radius": config.nms_radius, "beta": config.beta,
                   "max_keypoints": config.max_keypoints, "seed": seed,
                   "ransac_max_iterations": ransac_config.max_iterations},
    }
    if icp and failure is None:
        t3 = time.perf_counter()
        out["icp"] = icp_refine(src, tgt, T, icp_distance)
        out["transform_ransac"] = out["transform"]
        out["transform"] = out["icp"].pop("transform")
        timing["icp"] = time.perf_counter() - t3
    out["timing_s"] = timing
    out["_features"] = (f_src, f_tgt)
    out["_matches"] = (a, b, inliers)
    return out


def icp_refine(src: np.ndarray, tgt: np.ndarray, T_init: np.ndarray,
               max_distance: float = 1.0, normal_radius: float = 1.0) -> dict[str, Any]:
    """Open3D point-to-plane ICP from ``T_init``; target normals estimated with r = 1 m.

    Returns ``{"transform": 4x4 list, "fitness", "inlier_rmse"}``.
    """
    import open3d as o3d

    reg = o3d.pipelines.registration
    s = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(np.asarray(src, np.float64)))
    t = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(np.asarray(tgt, np.float64)))
    t.estimate_normals(o3d.geometry.KDTreeSearchParamHybrid(radius=normal_radius, max_nn=50))
    r = reg.registration_icp(s, t, max_distance, np.asarray(T_init, np.float64),
                             reg.TransformationEstimationPointToPlane(),
                             reg.ICPConvergenceCriteria(max_iteration=50))
    return {"transform": np.asarray(r.transformation).tolist(), "fitness": float(r.fitness),
            "inlier_rmse": float(r.inlier_rmse)}


def features_array(f: Features) -> np.ndarray:
    """Valid rows of ``f`` as float32 ``(K, 3 + d)``: ``x y z f_1 .. f_d`` (the original's output)."""
    kp, desc = _valid(f)
    return np.concatenate([kp, desc], axis=1).astype(np.float32)


def save_features(out_dir: str | os.PathLike, features: Sequence[Features],
                  names: Sequence[str]) -> list[str]:
    """Write each cloud's features to ``out_dir/<stem>.bin`` (``x y z f_1..f_d`` float32 rows);
    clashing stems get ``_0``, ``_1`` suffixes. Returns the paths written."""
    from featnet_jax.io import write_bin

    stems = [Path(n).stem for n in names]
    if len(set(stems)) < len(stems):
        stems = [f"{s}_{i}" for i, s in enumerate(stems)]
    paths = []
    for f, s in zip(features, stems):
        p = os.path.join(out_dir, f"{s}.bin")
        write_bin(p, features_array(f))
        paths.append(p)
    return paths


def point_attention(variables: Any, points: np.ndarray, config: FeatNetConfig) -> np.ndarray:
    """Detector attention with every point as a cluster centre: ``(N,)`` float32 (paper Fig. 5)."""
    import featnet_jax.inference as inference

    if hasattr(inference, "detect"):
        attention, _ = inference.detect(variables, jax.numpy.asarray(points), config=config)
        return np.asarray(attention, np.float32)
    from featnet_jax.grouping import ball_query, group_points
    from featnet_jax.model import FeatNet

    model = FeatNet(config)
    pts = jax.numpy.asarray(points, jax.numpy.float32)

    @jax.jit
    def chunk(c):
        idx, _ = ball_query(pts, c, config.radius, config.nsample)
        att, _ = model.apply(variables, group_points(pts, c, idx, config.radius), False,
                             method=FeatNet.detect)
        return att

    step = config.chunk_size
    parts = []
    for s in range(0, len(points), step):
        c = np.asarray(points[s:s + step], np.float32)
        n = len(c)
        if n < step:
            c = np.concatenate([c, np.repeat(c[:1], step - n, axis=0)])
        parts.append(np.asarray(chunk(c))[:n])
    return np.concatenate(parts).astype(np.float32)
