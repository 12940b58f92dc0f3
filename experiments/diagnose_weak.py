r"""Why the weak recipe does not beat FPFH on simulated drives: cheap measurements (issue 21).

  python -m experiments.diagnose_weak --data_dir=data/synth --run=runs/study_weak \
      --output_dir=runs/diagnose_weak

No training. Four groups of figures, printed and written to ``OUTPUT_DIR/diagnose_weak.json``:

1. ``gps``: the simulator's GPS noise (``train/metadata.txt`` against the exact poses of
   ``train/poses.txt``) and what it does to the weak labels of ``train.txt`` (positives < 5 m,
   non-negatives < 50 m, horizontal distances as ``sim/layouts.write_train_index``): the true
   distance of labelled positives, the true same-place pairs missed, the truly close non-negatives.
2. ``overlap``: on a random sample of anchor-positive pairs of ``train.txt`` (drawn as the
   sampler draws them), aligned with the exact poses and cropped as in training (``crop_radius``
   around the cloud origin): the share of anchor points with a positive point within 0.5 m / 1 m
   (full clouds and ``num_points`` downsampled), and the share of the anchor's K FPS cluster
   centres whose r-ball in the positive holds at least ``--min_correspondence_points`` points of
   the same surface (within 0.5 m of an anchor point): a true correspondence exists (also
   among the centres whose own ball holds that many, and relative: half the anchor ball's count).
3. ``batches`` and ``style``: the worlds of the negatives the run's sampler draws
   (``datasets/pipeline.py`` with the run's config, every step of both phases), and, for the
   run's checkpoints (latest full, latest pretrain) and the untrained network, descriptor
   distances of (a) true correspondences across a positive pair, (b) different places of the
   same world, (c) clusters of another world; the alignment distances the weak loss compares
   (``loss.alignment_weighted_distance``) for a positive, a same-world and an other-world
   negative; nearest-neighbour matching accuracy; and how well the world is told from the mean
   descriptor of a cloud. If (b) ~ (a) << (c), the loss learned to separate worlds, not to match.
4. ``validation_slab``, ``fpfh``, ``orientation``: on the run's validation pairs
   (``ClusterValidation``): where the first ``nsample`` in-ball points of a cluster file lie (the
   simulator writes them sorted by voxel, x first); with ``--fpfh``, FPFH's FPR@95 on exactly
   those pairs; FPR@95 of the latest full checkpoint with the learned orientation, the PCA
   orientation and no rotation, of the latest pretrain checkpoint without rotation and with
   either orientation, and of the untrained network, each also with the second cluster of every
   pair turned by a random yaw (the test set's clouds are) and with the cluster files read in a
   random point order (a uniform subset of the ball, as training's keyed ball query); and how
   equivariant (a cluster turned by phi gets theta + phi) and repeatable (the same place in two
   drives gets the same theta) the learned and PCA orientations are.

World ids come from the exact positions: the simulator places its worlds
``sim.generate.WORLD_OFFSET`` (10 km) apart along x.
"""
from __future__ import annotations

import copy
import functools
import json
import zlib
from pathlib import Path

import jax
import jax.numpy as jnp
import ml_collections
import numpy as np
from absl import flags
from scipy.spatial import cKDTree

from configs.weak_study import STUDY_LOSSES
from configs.weak_study import get_config as study_config
from experiments._cli import run_main
from featnet_jax import checkpointing
from featnet_jax.config import PHASES, FeatNetConfig
from featnet_jax.datasets import get_dataset
from featnet_jax.datasets.pipeline import (PipelineConfig, TripletPipeline, augment, crop,
                                           random_downsample)
from featnet_jax.datasets.validation_source import config_validation_source
from featnet_jax.errors import DatasetError, UserError
from featnet_jax.evaluation.cluster_validation import ClusterValidation
from featnet_jax.evaluation.fpr import fpr95
from featnet_jax.evaluation.protocol import fpfh_cluster_descriptor
from featnet_jax.geometry import rotation_z, transform_points
from featnet_jax.grouping import ball_query, group_points
from featnet_jax.model import FeatNet
from featnet_jax.orientation import cluster_angles
from featnet_jax.sampling import farthest_point_sample
from featnet_jax.sim.generate import WORLD_OFFSET
from featnet_jax.train_loop import make_pipeline
from featnet_jax.train_config import phase_steps

FLAGS = flags.FLAGS


def define_flags() -> None:
    """This program's flags, defined only when it runs as one (``__main__``): the tests
    import its figures' functions beside other entry points whose flags share names."""
    flags.DEFINE_string("data_dir", None, "the simulator's dataset (train/ with poses.txt)",
                        required=True)
    flags.DEFINE_string("run", None, "the training run folder (config.json, checkpoints/)",
                        required=True)
    flags.DEFINE_string("output_dir", None, "folder for diagnose_weak.json", required=True)
    flags.DEFINE_integer("overlap_pairs", 300, "anchor-positive pairs for the overlap figures")
    flags.DEFINE_integer("style_triplets", 40, "triplets for the descriptor-distance figures")
    flags.DEFINE_integer("min_correspondence_points", 32,
                         "points of the same surface a positive's ball needs for a true "
                         "correspondence")
    flags.DEFINE_bool("models", True, "also the checkpoint figures (3 style, 4); False: data only")
    flags.DEFINE_bool("fpfh", False, "also FPFH's FPR@95 on the same validation pairs (~0.1 s a "
                      "cluster here: 3-4 min for 1,000 pairs)")
    flags.DEFINE_integer("seed", 0, "seed of the samples")


#: Distances of the overlap figures, metres: an anchor point "has a partner" within these.
OVERLAP_DISTANCES = (0.5, 1.0)
#: A positive point is on the anchor's surface when an anchor point is this close, metres.
SURFACE_DISTANCE = 0.5
#: Different places: cluster centres at least this far apart, metres (2 r, balls disjoint).
DIFFERENT_PLACE = 4.0
#: A nearest-descriptor match is correct when its centre lies this close, metres
#: (``FeatNetConfig.match_radius``'s default).
MATCH_RADIUS = 1.0
#: A positive's ball overlaps "relatively" when it holds this share of the anchor ball's count.
RELATIVE_OVERLAP = 0.5
#: Random cluster pairs drawn per triplet for the (b) / (c) distance figures.
PAIRS_PER_TRIPLET = 256
#: An orientation is right within this many degrees.
ANGLE_TOLERANCE_DEG = 15
#: Cluster pairs read for the figures of where the validation's first points lie.
SLAB_PAIRS = 500
#: Quantiles reported for distributions.
QUANTILES = (0.5, 0.9, 0.99)


# ---- the run ------------------------------------------------------------------------------

def read_run_config(run: Path) -> tuple[ml_collections.ConfigDict, list[str]]:
    """``run/config.json`` as a ConfigDict; fields it lacks (a run started before they existed)
    from ``configs/weak_study.py`` of its loss. Returns ``(config, filled field names)``."""
    path = run / "config.json"
    if not path.is_file():
        raise UserError(f"{path}: missing file (not a training run folder)")
    saved = json.loads(path.read_text())
    base = study_config(saved["loss"] if saved.get("loss") in STUDY_LOSSES else None)
    filled = [k for k in base.keys() if k not in saved]
    for k in filled:
        saved[k] = base[k]
    return ml_collections.ConfigDict(saved), filled


def latest_step_dir(run: Path, phase: str) -> Path:
    """``run/checkpoints/<phase>/<latest step>`` (a committed checkpoint)."""
    d = checkpointing.phase_dir(run, phase)
    steps = sorted(int(p.name) for p in d.glob("*")
                   if p.name.isdigit() and (p / "commit_success.txt").exists())
    if not steps:
        raise UserError(f"{d}: no checkpoint of the {phase} phase")
    return d / str(steps[-1])


def world_ids(positions: np.ndarray) -> np.ndarray:
    """``(N,)`` int64 world of each cloud from its position ``(N, 3)``, metres (worlds are
    ``WORLD_OFFSET`` apart along x)."""
    return np.rint(positions[:, 0] / WORLD_OFFSET).astype(np.int64)


def _quantiles(x: np.ndarray) -> dict[str, float]:
    x = np.asarray(x, np.float64)
    out = {"mean": float(x.mean()) if x.size else float("nan")}
    for q in QUANTILES:
        out[f"p{round(100 * q)}"] = float(np.quantile(x, q)) if x.size else float("nan")
    out["max"] = float(x.max()) if x.size else float("nan")
    return out


# ---- 1. GPS noise against the labels -------------------------------------------------------

def gps_statistics(noisy: np.ndarray, exact: np.ndarray, entries, world: np.ndarray,
                   pos_radius: float = 5.0, nonneg_radius: float = 50.0,
                   crop_radius: float = 20.0) -> dict:
    """The noise of ``noisy (N, 3)`` against ``exact (N, 3)`` positions (metres) and the truth
    of the labels ``entries`` (``TrainEntry`` per cloud). Distances horizontal, as the labels."""
    err = noisy - exact
    true_xy = exact[:, :2]
    pos_pairs = np.array([(i, j) for i, e in enumerate(entries) for j in e.positives if i < j],
                         dtype=np.int64).reshape(-1, 2)
    nonneg_only = np.array([(i, j) for i, e in enumerate(entries)
                            for j in np.setdiff1d(e.non_negatives, e.positives) if i < j],
                           dtype=np.int64).reshape(-1, 2)

    def dist(p):
        return np.linalg.norm(true_xy[p[:, 0]] - true_xy[p[:, 1]], axis=1)

    d_pos, d_nn = dist(pos_pairs), dist(nonneg_only)
    labelled = {(int(i), int(j)) for i, j in pos_pairs}
    tree = cKDTree(true_xy)
    true_close = np.array(sorted(tree.query_pairs(pos_radius)), dtype=np.int64).reshape(-1, 2)
    missed = sum((int(i), int(j)) not in labelled for i, j in true_close)
    # negatives (neither positive nor non-negative) that are truly within the non-negative
    # radius, or whose crops overlap (centres < 2 R apart): they share geometry with the anchor
    excluded = [set(e.non_negatives.tolist()) | set(e.positives.tolist()) for e in entries]
    near = np.array(sorted(tree.query_pairs(nonneg_radius)), dtype=np.int64).reshape(-1, 2)
    near_neg = np.array([(i, j) for i, j in near if j not in excluded[i]],
                        dtype=np.int64).reshape(-1, 2)
    d_near_neg = dist(near_neg)
    n_neg_pairs = sum(int((world == world[i]).sum()) - 1 - len(excluded[i] - {i})
                      for i in range(len(entries))) // 2
    return {
        "noise_xy_std_m": err[:, :2].std(axis=0).tolist(),
        "noise_z_std_m": float(err[:, 2].std()),
        "noise_horizontal_m": _quantiles(np.linalg.norm(err[:, :2], axis=1)),
        "positive_pairs": int(len(pos_pairs)),
        "positive_true_distance_m": _quantiles(d_pos),
        "positive_true_over_5m": float((d_pos > pos_radius).mean()),
        "positive_true_over_10m": float((d_pos > 2 * pos_radius).mean()),
        "true_close_pairs": int(len(true_close)),
        "true_close_missed_share": float(missed / max(len(true_close), 1)),
        "nonneg_only_pairs": int(len(nonneg_only)),
        "nonneg_only_true_under_5m": float((d_nn < pos_radius).mean()) if d_nn.size else 0.0,
        "nonneg_only_true_under_2R": (float((d_nn < 2 * crop_radius).mean())
                                      if d_nn.size else 0.0),
        "same_world_negative_pairs": int(n_neg_pairs),
        "negatives_true_under_50m": int(len(near_neg)),
        "negatives_true_under_2R": int((d_near_neg < 2 * crop_radius).sum()),
    }


# ---- 2. overlap of positive pairs ------------------------------------------------------------

@functools.partial(jax.jit, static_argnums=1)
def _fps(points: jax.Array, k: int) -> jax.Array:
    return farthest_point_sample(points, k)


def sample_positive_pairs(entries, anchors: np.ndarray, n: int,
                          rng: np.random.Generator) -> np.ndarray:
    """``(n, 2)`` int64 (anchor, positive) drawn as the sampler draws them (uniform anchor, then
    uniform positive other than itself)."""
    a = rng.choice(anchors, n)
    return np.array([(i, entries[i].positives[rng.integers(entries[i].positives.size)])
                     for i in a], dtype=np.int64)


def relative_pose(poses: np.ndarray, anchor: int, other: int) -> np.ndarray:
    """(4, 4): ``other``'s local points into ``anchor``'s frame (poses: frame -> world)."""
    return np.linalg.solve(poses[anchor], poses[other])


def overlap_statistics(load, pairs: np.ndarray, poses: np.ndarray, crop_radius: float,
                       num_points: int, num_clusters: int, radius: float, min_points: int,
                       rng: np.random.Generator) -> dict:
    """Overlap figures of anchor-positive ``pairs (P, 2)``; ``load(index) -> (N, 3)`` local
    points. See the module docstring (group 2)."""
    share_full = {d: [] for d in OVERLAP_DISTANCES}
    share_down = {d: [] for d in OVERLAP_DISTANCES}
    corr, corr_dense, half, raw, anchor_ok, true_d = [], [], [], [], [], []
    for a, p in pairs:
        A = crop(load(a), crop_radius)
        T = relative_pose(poses, a, p)
        Pa = transform_points(T, crop(load(p), crop_radius).astype(np.float64))
        true_d.append(float(np.linalg.norm(T[:2, 3])))
        dist, _ = cKDTree(Pa).query(A, distance_upper_bound=max(OVERLAP_DISTANCES))
        for d in OVERLAP_DISTANCES:
            share_full[d].append(float((dist <= d).mean()))
        a4 = random_downsample(A, num_points, rng)
        p4 = random_downsample(Pa, num_points, rng)
        dist4, _ = cKDTree(p4).query(a4, distance_upper_bound=max(OVERLAP_DISTANCES))
        for d in OVERLAP_DISTANCES:
            share_down[d].append(float((dist4 <= d).mean()))
        centres = a4[np.asarray(_fps(jnp.asarray(a4, jnp.float32), num_clusters))]
        on_surface = cKDTree(A).query(p4, distance_upper_bound=SURFACE_DISTANCE)[0] <= \
            SURFACE_DISTANCE
        n_raw = cKDTree(p4).query_ball_point(centres, radius, return_length=True)
        n_same = (cKDTree(p4[on_surface]).query_ball_point(centres, radius, return_length=True)
                  if on_surface.any() else np.zeros(len(centres), int))
        n_anchor = cKDTree(a4).query_ball_point(centres, radius, return_length=True)
        dense = n_anchor >= min_points
        corr.append(float((n_same >= min_points).mean()))
        corr_dense.append(float((n_same[dense] >= min_points).mean()) if dense.any() else 0.0)
        half.append(float((n_same >= RELATIVE_OVERLAP * n_anchor).mean()))
        raw.append(float((n_raw >= min_points).mean()))
        anchor_ok.append(float(dense.mean()))
    true_d = np.asarray(true_d)
    corr = np.asarray(corr)
    bins = {"true_d<2.5m": true_d < 2.5, "2.5<=true_d<5m": (true_d >= 2.5) & (true_d < 5.0),
            "true_d>=5m": true_d >= 5.0}
    return {
        "pairs": int(len(pairs)),
        "true_distance_m": _quantiles(true_d),
        **{f"points_within_{d}m_full": _quantiles(share_full[d]) for d in OVERLAP_DISTANCES},
        **{f"points_within_{d}m_downsampled": _quantiles(share_down[d])
           for d in OVERLAP_DISTANCES},
        "centres_with_true_correspondence": _quantiles(corr),
        "centres_with_true_correspondence_given_anchor_dense": _quantiles(corr_dense),
        "centres_with_half_the_anchor_ball": _quantiles(half),
        "centres_with_min_points_any_surface": _quantiles(raw),
        "centres_with_min_points_in_anchor": _quantiles(anchor_ok),
        "correspondence_by_true_distance": {
            k: {"pairs": int(m.sum()), "mean": float(corr[m].mean()) if m.any() else None}
            for k, m in bins.items()},
    }


# ---- 3. batch composition and the descriptors' distances -------------------------------------

def _excluded(entry, index: int) -> np.ndarray:
    """Sorted indices that are not negatives of cloud ``index``: itself, its positives and
    non-negatives (the sampler's rule, ``OxfordDataset.sample_triplet``)."""
    return np.union1d(np.union1d(entry.positives, entry.non_negatives), [index])


def negative_composition(pipelines: dict[str, tuple[TripletPipeline, int]],
                         world: np.ndarray, exact: np.ndarray, entries) -> dict:
    """Worlds of the negatives of every step of each phase (``{phase: (pipeline, steps)}``),
    and the share the sampler's uniform rule implies."""
    out = {}
    for phase, (pipe, steps) in pipelines.items():
        t = np.concatenate([pipe.triplets_at(s) for s in range(steps)])
        same = world[t[:, 0]] == world[t[:, 2]]
        d = np.linalg.norm(exact[t[same, 0], :2] - exact[t[same, 2], :2], axis=1)
        out[phase] = {"steps": int(steps), "triplets": int(len(t)),
                      "negatives_same_world": float(same.mean()),
                      "same_world_negative_distance_m": _quantiles(d)}
    expected = []
    everything = np.arange(len(world))
    for i in pipelines[next(iter(pipelines))][0].anchors:
        allowed = np.setdiff1d(everything, _excluded(entries[i], i))
        expected.append(float((world[allowed] == world[i]).mean()))
    out["expected_same_world_share"] = float(np.mean(expected))
    return out


def sample_style_triplets(entries, anchors: np.ndarray, world: np.ndarray, n: int,
                          rng: np.random.Generator) -> np.ndarray:
    """``(n, 4)`` int64 (anchor, positive, same-world negative, other-world negative)."""
    out = []
    everything = np.arange(len(world))
    for a in rng.choice(anchors, n, replace=False):
        e = entries[a]
        same = np.setdiff1d(everything[world == world[a]], _excluded(e, a))
        other = everything[world != world[a]]
        if not same.size or not other.size:
            continue
        out.append((a, e.positives[rng.integers(e.positives.size)], rng.choice(same),
                    rng.choice(other)))
    if not out:
        raise DatasetError("no triplet with a same-world and an other-world negative "
                           "(the dataset needs at least two worlds)")
    return np.asarray(out, dtype=np.int64)


@functools.partial(jax.jit, static_argnames=("config", "rotate"))
def _describe_clusters(variables, points, centres, key, config: FeatNetConfig, rotate: bool):
    """One cloud ``points (N, 3)``, ``centres (K, 3)`` -> attention (K,), descriptors (K, d),
    counts (K,): the keyed ball query of training, the networks in inference mode."""
    idx, counts = ball_query(points, centres, config.radius, config.nsample, key=key,
                             chunk_size=config.num_clusters)
    grouped = group_points(points, centres, idx, config.radius)
    model = FeatNet(config)
    att, learned = model.apply(variables, grouped, False, method=FeatNet.detect)
    _, desc = model.apply(variables, grouped, counts, learned, False, rotate,
                          method=FeatNet.orient_and_describe)
    return att, desc, counts


def _sq_dist(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    return np.maximum((a * a).sum(1)[:, None] + (b * b).sum(1)[None] - 2 * a @ b.T, 0.0)


def _alignment(fa, fb, w, mask_b=None) -> float:
    """``loss.alignment_weighted_distance`` of one pair (squared NN distances, weights w)."""
    d2 = _sq_dist(fa, fb)
    if mask_b is not None and mask_b.any():
        d2 = np.where(mask_b[None], d2, np.inf)
    best = d2.min(1)
    return float((w * best).sum() / max(w.sum(), 1e-12))


def _nearest_centroid_accuracy(x: np.ndarray, labels: np.ndarray) -> float:
    """Leave-one-out nearest-centroid accuracy of ``x (n, d)`` (cosine), ``labels (n,)``."""
    x = x / np.maximum(np.linalg.norm(x, axis=1, keepdims=True), 1e-12)
    classes = np.unique(labels)
    sums = np.stack([x[labels == c].sum(0) for c in classes])
    counts = np.array([(labels == c).sum() for c in classes], np.float64)
    right = 0
    for i in range(len(x)):
        c = np.searchsorted(classes, labels[i])
        s, n = sums.copy(), counts.copy()
        s[c] -= x[i]
        n[c] -= 1
        score = (s / np.maximum(n, 1)[:, None]) @ x[i]
        score[n == 0] = -np.inf
        right += int(classes[np.argmax(score)] == labels[i])
    return right / len(x)


def style_statistics(variables, config: FeatNetConfig, phase: str, triplets: np.ndarray,
                     load, poses: np.ndarray, world: np.ndarray, run: ml_collections.ConfigDict,
                     min_points: int, seed: int) -> dict:
    """Descriptor-distance figures of one model (group 3 of the module docstring), the clouds
    prepared as the ``phase`` of training prepares them (Rotate1D and rotation only in
    ``full``)."""
    rotate = phase == "full"
    pc = PipelineConfig(num_points=int(run.num_points), crop_radius=float(run.crop_radius),
                        rotate_1d=rotate, augment_order=str(run.augment_order))
    variables = {"params": variables["params"], "batch_stats": variables["batch_stats"]}
    K = config.num_clusters
    corr, far_pair, same_w, other_w = [], [], [], []
    d_pos, d_same, d_other = {"uniform": [], "attention": []}, {"uniform": [], "attention": []}, \
        {"uniform": [], "attention": []}
    nn_correct, nn_possible, means, mean_world = [], [], [], []
    for t, (a, p, ns, no) in enumerate(triplets):
        rng = np.random.default_rng([seed, t])
        key = jax.random.PRNGKey(seed * 100003 + t)
        pts, aug = {}, {}
        for name, idx in (("a", a), ("p", p), ("ns", ns), ("no", no)):
            cloud = random_downsample(crop(load(idx), pc.crop_radius), pc.num_points, rng)
            pts[name], aug[name] = augment(cloud, rng, pc)
        # positive (augmented) -> anchor (augmented) frame
        T = aug["a"] @ relative_pose(poses, a, p) @ np.linalg.inv(aug["p"])
        cent = {n: pts[n][np.asarray(_fps(jnp.asarray(pts[n]), K))] for n in pts}
        mapped = transform_points(np.linalg.inv(T), cent["a"].astype(np.float64)).astype(
            np.float32)
        keys = jax.random.split(key, 5)
        out = {}
        for i, (n, c) in enumerate((("a", cent["a"]), ("p", cent["p"]), ("pm", mapped),
                                    ("ns", cent["ns"]), ("no", cent["no"]))):
            cloud = pts["p"] if n == "pm" else pts[n]
            att, desc, cnt = _describe_clusters(variables, jnp.asarray(cloud), jnp.asarray(c),
                                                keys[i], config, rotate)
            out[n] = (np.asarray(att, np.float64), np.asarray(desc, np.float64),
                      np.asarray(cnt))
        att_a, fa, ca = out["a"]
        _, fp, cp = out["p"]
        _, fpm, cpm = out["pm"]
        _, fns, _ = out["ns"]
        _, fno, _ = out["no"]
        ok = (cpm >= min_points) & (ca >= min_points)
        corr.append(np.linalg.norm(fa[ok] - fpm[ok], axis=1))
        p_in_a = transform_points(T, cent["p"].astype(np.float64))
        centre_d = np.linalg.norm(cent["a"][:, None].astype(np.float64) - p_in_a[None], axis=2)
        i, j = rng.integers(K, size=(2, PAIRS_PER_TRIPLET))
        far = centre_d[i, j] > DIFFERENT_PLACE
        far_pair.append(np.linalg.norm(fa[i[far]] - fp[j[far]], axis=1))
        same_w.append(np.linalg.norm(fa[i] - fns[j], axis=1))
        other_w.append(np.linalg.norm(fa[i] - fno[j], axis=1))
        for name, w in (("uniform", np.ones(K)), ("attention", att_a)):
            d_pos[name].append(_alignment(fa, fp, w, cp > 0))
            d_same[name].append(_alignment(fa, fns, w))
            d_other[name].append(_alignment(fa, fno, w))
        nn = _sq_dist(fa[ok], fp).argmin(1)
        nn_correct.append(centre_d[ok, nn] <= MATCH_RADIUS)
        nn_possible.append(centre_d[ok].min(1) <= MATCH_RADIUS)
        for n, idx in (("a", a), ("ns", ns), ("no", no)):
            f, c = out[n][1], out[n][2]
            means.append(f[c > 0].mean(0))
            mean_world.append(world[idx])
    margin = float(run.model.margin)
    res = {"phase_conditions": phase, "triplets": int(len(triplets))}
    for label, x in (("a_correspondence", corr), ("b_same_pair_other_place", far_pair),
                     ("b_same_world_negative", same_w), ("c_other_world", other_w)):
        res[f"dist_{label}"] = _quantiles(np.concatenate(x))
    for name in ("uniform", "attention"):
        dp, ds, do = map(np.asarray, (d_pos[name], d_same[name], d_other[name]))
        res[f"loss_D_{name}"] = {
            "pos": float(dp.mean()), "neg_same_world": float(ds.mean()),
            "neg_other_world": float(do.mean()),
            "satisfied_same_world": float((dp + margin <= ds).mean()),
            "satisfied_other_world": float((dp + margin <= do).mean()),
            "hinge_same_world": float(np.maximum(dp - ds + margin, 0).mean()),
            "hinge_other_world": float(np.maximum(dp - do + margin, 0).mean())}
    correct = np.concatenate(nn_correct)
    res["nn_match_correct_1m"] = float(correct.mean()) if correct.size else float("nan")
    res["nn_match_possible_1m"] = float(np.concatenate(nn_possible).mean())
    res["correspondences_per_cloud"] = float(np.mean([len(c) for c in corr]))
    res["world_from_mean_descriptor"] = _nearest_centroid_accuracy(np.stack(means),
                                                                   np.asarray(mean_world))
    res["world_chance"] = float(np.max(np.bincount(np.asarray(mean_world))) / len(mean_world))
    return res


# ---- 4. orientation -------------------------------------------------------------------------

class ShuffledClusters:
    """Cluster pairs whose points are read in a random order (seeded per file), so that the
    first ``nsample`` in-ball points ``group_cluster`` takes are a uniform subset of the ball,
    as the keyed ball query of training draws them, instead of the first in file order (the
    simulator writes clusters sorted by voxel, x first: a slab at the ball's -x side)."""

    def __init__(self, pairs, seed: int):
        self.pairs = pairs
        self.root = pairs.root
        self.seed = int(seed)

    def cluster_pairs(self):
        return self.pairs.cluster_pairs()

    def load_cluster(self, name: str) -> np.ndarray:
        c = self.pairs.load_cluster(name)
        rng = np.random.default_rng([self.seed, zlib.crc32(name.encode())])
        return c[rng.permutation(len(c))]


class RecordedClusters:
    """Cluster pairs that remember which files were read, in order (so that a baseline can be
    run on exactly the pairs ``ClusterValidation`` drew)."""

    def __init__(self, pairs):
        self.inner = pairs
        self.root = pairs.root
        self.names: list[str] = []

    def cluster_pairs(self):
        return self.inner.cluster_pairs()

    def load_cluster(self, name: str) -> np.ndarray:
        self.names.append(name)
        return self.inner.load_cluster(name)

    def pairs(self) -> list[tuple[str, str]]:
        """The ``(file0, file1)`` pairs read so far (ClusterValidation reads both per pair)."""
        return list(zip(self.names[0::2], self.names[1::2]))


def fpfh_statistics(pairs, names: list[tuple[str, str]]) -> dict:
    """FPR@95 of FPFH (r = 2 m, ``evaluation.protocol.fpfh_cluster_descriptor``, every point of
    the ball) on the cluster pairs ``names``; labels from ``pairs.cluster_pairs()``."""
    label = {(f0, f1): lab for f0, f1, lab in pairs.cluster_pairs()}
    dist = np.array([np.linalg.norm(
        fpfh_cluster_descriptor(pairs.load_cluster(f0)).astype(np.float64)
        - fpfh_cluster_descriptor(pairs.load_cluster(f1))) for f0, f1 in names])
    labels = np.array([label[n] == 1 for n in names])
    return {"pairs": int(len(names)), "fpr95": fpr95(dist[labels], dist[~labels])}


def slab_statistics(pairs, radius: float, nsample: int, num_pairs: int) -> dict:
    """Where the first ``nsample`` in-ball points of the first ``num_pairs`` pairs' cluster
    files lie: in-ball counts, and the mean x of those points against all in-ball points."""
    counts, x_first, x_all = [], [], []
    for f0, f1, _ in pairs.cluster_pairs()[:num_pairs]:
        for f in (f0, f1):
            p = pairs.load_cluster(f)[:, :3]
            inside = np.flatnonzero(np.einsum("ij,ij->i", p, p) <= radius * radius)
            if inside.size:
                counts.append(inside.size)
                x_first.append(float(p[inside[:nsample], 0].mean()))
                x_all.append(float(p[inside, 0].mean()))
    counts = np.asarray(counts)
    return {"clusters": int(counts.size), "in_ball_points": _quantiles(counts),
            "share_over_nsample": float((counts > nsample).mean()),
            "mean_x_first_nsample_m": float(np.mean(x_first)),
            "mean_x_all_in_ball_m": float(np.mean(x_all))}


def yaw_turned(validation: ClusterValidation, seed: int
               ) -> tuple[ClusterValidation, np.ndarray]:
    """The same pairs with the second cluster of each turned about z by a random yaw; and the
    yaws ``(P,)`` radians."""
    other = copy.copy(validation)
    g = validation.grouped.copy()
    angles = np.random.default_rng(seed).uniform(0, 2 * np.pi, len(g) // 2)
    for k, ang in enumerate(angles):
        g[2 * k + 1] = g[2 * k + 1] @ rotation_z(ang).T.astype(np.float32)
    other.grouped = g
    return other, angles


def orientation_variant(validation: ClusterValidation, config: FeatNetConfig, rotate: bool,
                        orientation: str | None) -> ClusterValidation:
    other = validation.with_rotation(rotate)
    other.config = config if orientation is None else config.replace(orientation=orientation)
    return other


@functools.partial(jax.jit, static_argnames=("config",))
def _cluster_angles(variables, grouped, counts, config: FeatNetConfig):
    """(M, ns, 3), (M,) -> the angle (M,) radians ``orient_and_describe`` turns each cluster by."""
    _, learned = FeatNet(config).apply(variables, grouped, False, method=FeatNet.detect)
    return cluster_angles(learned, grouped, counts, config.orientation)


def _angles(variables, config: FeatNetConfig, validation: ClusterValidation) -> np.ndarray:
    variables = {"params": variables["params"], "batch_stats": variables["batch_stats"]}
    g, c, bs = validation.grouped, validation.counts, validation.batch_size
    out = []
    for i in range(0, len(g), bs):
        chunk, cnt = g[i:i + bs], c[i:i + bs]
        pad = bs - len(chunk)
        chunk = np.concatenate([chunk, np.zeros((pad,) + chunk.shape[1:], chunk.dtype)])
        cnt = np.concatenate([cnt, np.zeros(pad, cnt.dtype)])
        out.append(np.asarray(_cluster_angles(variables, jnp.asarray(chunk), jnp.asarray(cnt),
                                              config))[:bs - pad])
    return np.concatenate(out)


def _angle_error_deg(a: np.ndarray) -> np.ndarray:
    return np.degrees(np.abs(np.arctan2(np.sin(a), np.cos(a))))


def orientation_agreement(variables, config: FeatNetConfig, validation: ClusterValidation,
                          turned: ClusterValidation, yaws: np.ndarray) -> dict:
    """How well an orientation does its job on the validation clusters: equivariance (a
    cluster turned by phi gets theta + phi) and repeatability (the two clusters of a matching
    pair, both in the world's axes, get the same theta). Errors in degrees."""
    theta = _angles(variables, config, validation)
    theta_t = _angles(variables, config, turned)
    equi = _angle_error_deg(theta_t[1::2] - theta[1::2] - yaws)
    rep = _angle_error_deg(theta[0::2] - theta[1::2])[validation.labels]
    return {"equivariance_error_deg": _quantiles(equi),
            f"equivariant_within_{ANGLE_TOLERANCE_DEG}deg": float(
                (equi <= ANGLE_TOLERANCE_DEG).mean()),
            "matching_pair_error_deg": _quantiles(rep),
            f"repeatable_within_{ANGLE_TOLERANCE_DEG}deg": float(
                (rep <= ANGLE_TOLERANCE_DEG).mean())}


def orientation_statistics(models: dict, validation: ClusterValidation,
                           shuffled: ClusterValidation, seed: int) -> dict:
    """FPR@95 of each (model, orientation) variant, on the pairs as they are, yaw-turned, and
    read in a random point order; and each orientation's equivariance and repeatability."""
    turned, yaws = yaw_turned(validation, seed)
    variants = {"full": (("learned", True, "learned"), ("pca", True, "pca"),
                         ("none", False, None)),
                "pretrain": (("none", False, None), ("learned", True, "learned"),
                             ("pca", True, "pca"))}
    out = {"pairs": validation.num_pairs}
    for phase, (variables, config, _) in models.items():
        for name, rotate, orient in variants.get(phase, (("none", False, None),)):
            for tag, val in (("", validation), ("+yaw", turned), ("+shuffled", shuffled)):
                v = orientation_variant(val, config, rotate, orient)
                dist = v.distances(variables)
                out[f"fpr95 {phase}/{name}{tag}"] = fpr95(dist[v.labels], dist[~v.labels])
    for phase, orient in (("full", "learned"), ("pretrain", "learned"), ("full", "pca")):
        variables, config, _ = models[phase]
        out[f"angles {phase}/{orient}"] = orientation_agreement(
            variables, config.replace(orientation=orient), validation, turned, yaws)
    return out


# ---- the command ------------------------------------------------------------------------------

def _load_models(run: Path, config: FeatNetConfig, seed: int) -> dict:
    """``{phase: (variables, config, description)}``: the latest checkpoint of each phase and
    the untrained network (``"init"``)."""
    models = {}
    for phase in reversed(PHASES):
        d = latest_step_dir(run, phase)
        variables, cfg, sel = checkpointing.restore_selected(d)
        models[phase] = (variables, cfg, f"{d} (validation FPR@95 {sel.fpr95})")
    init = FeatNet(config).init(jax.random.PRNGKey(seed),
                                jnp.zeros((1, config.nsample, 3), jnp.float32), False)
    models["init"] = (init, config, f"untrained, seed {seed}")
    return models


def _print_section(title: str, d: dict, indent: str = "  ") -> None:
    print(f"\n## {title}")
    for k, v in d.items():
        if isinstance(v, dict):
            body = ", ".join(f"{a}={b:.3f}" if isinstance(b, float) else f"{a}={b}"
                             for a, b in v.items())
            print(f"{indent}{k}: {body}")
        elif isinstance(v, float):
            print(f"{indent}{k}: {v:.4f}")
        else:
            print(f"{indent}{k}: {v}")


def main(argv):
    del argv
    run = Path(FLAGS.run)
    out_dir = Path(FLAGS.output_dir)
    run_cfg, filled = read_run_config(run)
    dataset = get_dataset(str(run_cfg.dataset), FLAGS.data_dir)
    poses = dataset.train_poses
    noisy = dataset.train_positions()
    if poses is None or noisy is None:
        raise DatasetError(f"{FLAGS.data_dir}/train: needs poses.txt and metadata.txt "
                           "(the simulator's layout)")
    exact = poses[:, :3, 3]
    world = world_ids(exact)
    entries = dataset.entries
    anchors = dataset.valid_anchors()
    rng = np.random.default_rng(FLAGS.seed)
    model_cfg = FeatNetConfig.from_dict(dict(run_cfg.model.to_dict()))

    def load(i):
        return np.ascontiguousarray(dataset.load_train_cloud(int(i))[:, :3], np.float32)

    report = {"run": str(run), "data_dir": FLAGS.data_dir, "filled_config_fields": filled}
    report["gps"] = gps_statistics(noisy, exact, entries, world,
                                   crop_radius=float(run_cfg.crop_radius))
    _print_section("1. GPS noise and the weak labels", report["gps"])
    pairs = sample_positive_pairs(entries, anchors, FLAGS.overlap_pairs, rng)
    report["overlap"] = overlap_statistics(
        load, pairs, poses, float(run_cfg.crop_radius), int(run_cfg.num_points),
        model_cfg.num_clusters, model_cfg.radius, FLAGS.min_correspondence_points, rng)
    _print_section("2. overlap of positive pairs (exact alignment, training crop)",
                   report["overlap"])
    steps_per_epoch = max(1, len(anchors) // int(run_cfg.batch_size))
    pipes = {p: (make_pipeline(run_cfg, dataset, p), phase_steps(run_cfg, p, steps_per_epoch))
             for p in PHASES}
    report["batches"] = negative_composition(pipes, world, exact, entries)
    _print_section("3a. worlds of the sampled negatives", report["batches"])
    if FLAGS.models:
        models = _load_models(run, model_cfg, FLAGS.seed)
        report["models"] = {k: m[2] for k, m in models.items()}
        triplets = sample_style_triplets(entries, anchors, world, FLAGS.style_triplets, rng)
        report["style"] = {}
        for name, (variables, cfg, _) in models.items():
            phase = "full" if name == "full" else "pretrain"
            report["style"][name] = style_statistics(
                variables, cfg, phase, triplets, load, poses, world, run_cfg,
                FLAGS.min_correspondence_points, FLAGS.seed)
            _print_section(f"3b. descriptor distances, {name} ({report['models'][name]})",
                           report["style"][name])
    source = config_validation_source(ml_collections.ConfigDict(
        {**run_cfg.to_dict(), "data_dir": FLAGS.data_dir}))
    if source.pairs is None:
        report["validation"] = {"skipped": source.description}
    else:
        recorder = RecordedClusters(source.pairs)
        validation = ClusterValidation(recorder, model_cfg, int(run_cfg.eval_num_pairs),
                                       int(run_cfg.eval_batch_size), int(run_cfg.seed))
        report["validation_slab"] = slab_statistics(
            source.pairs, model_cfg.radius, model_cfg.nsample, SLAB_PAIRS)
        _print_section("4a. the validation clusters' first points", report["validation_slab"])
        if FLAGS.fpfh:
            report["fpfh"] = fpfh_statistics(source.pairs, recorder.pairs())
            _print_section("4b. FPFH on the same validation pairs", report["fpfh"])
        if FLAGS.models:
            shuffled = ClusterValidation(ShuffledClusters(source.pairs, FLAGS.seed), model_cfg,
                                         int(run_cfg.eval_num_pairs),
                                         int(run_cfg.eval_batch_size), int(run_cfg.seed))
            report["orientation"] = orientation_statistics(models, validation, shuffled,
                                                           FLAGS.seed)
            _print_section("4c. validation FPR@95 by orientation", report["orientation"])
    out_dir.mkdir(parents=True, exist_ok=True)
    path = out_dir / "diagnose_weak.json"
    path.write_text(json.dumps(report, indent=1))
    print(f"\nwritten: {path}")


if __name__ == "__main__":
    define_flags()
    run_main(main)
