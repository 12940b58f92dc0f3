"""Tests of the training mixture over sensors and scenes (featnet_jax/sim/mixture.py, issue 19)
and its entry point (experiments/make_mixture.py): the same seed gives the same bytes and a
rerun resumes, other settings and foreign folders are refused, the files are what the training
reader and pipeline take, the exact poses align overlapping clouds (a shifted pose does not),
the weak labels stay within a route, each cluster pair is cut from the clouds it claims, and
the draws of sources and randomisations follow their settings. One mixture of two single-scan
routes and one push-broom world: seconds."""
from __future__ import annotations

import dataclasses
import json
import shutil
from pathlib import Path

import numpy as np
import pytest
from scipy.spatial import cKDTree

from _cli import run_cli
from featnet_jax.datasets import get_dataset
from featnet_jax.datasets.pipeline import make_pipeline
from featnet_jax.errors import DatasetError, UserError
from featnet_jax.sim import mixture as mx
from featnet_jax.sim.completion import MARKER, SETTINGS
from featnet_jax.sim.scenes import SCENES
from featnet_jax.sim.sensor_models import SENSORS
from featnet_jax.sim.sensor_tests import CEILING_CLEARANCE, mount_heights
from featnet_jax.sim.sensors import MATERIALS

#: The mixture of the tests: two single-scan routes of two poses per visit and one push-broom
#: world of two drives over 80 m (windows of 60 m every 10 m: three clouds a drive).
CFG = dataclasses.replace(mx.MIXTURE_PRESETS["tiny"], routes=2, poses_per_route=2,
                          push_broom_worlds=1, push_broom_traversals=2, push_broom_route=80.0,
                          cluster_pairs_per_route=4)
#: Push-broom clouds of CFG: traversals x windows (``_push_broom_route``'s 10 m / 60 m).
PUSH_BROOM_CLOUDS = CFG.push_broom_traversals * (int((CFG.push_broom_route - 60.0) // 10.0) + 1)
#: Seed of the fixture (its routes are quick to cast: Lidars on a campus square) and another.
SEED, OTHER_SEED = 1, 7
#: Median point-to-plane distance of a positive's points to the anchor's surfaces under the
#: exact poses, m (tests/test_sensor_tests.py's bound: range noise and 0.2 m voxels); a pose
#: shifted by SHIFT along x and y must give more than twice the residual.
MAX_RESIDUAL = 0.1
SHIFT = 0.5
#: A cluster's points are its cloud's rows less the cluster centre (float32 rounding, m).
ROW_TOLERANCE = 1e-3


@pytest.fixture(scope="module")
def made(tmp_path_factory):
    out = tmp_path_factory.mktemp("mixture")
    summary = mx.make_mixture(out, CFG, seed=SEED, workers=1, progress=False)
    return out, summary


@pytest.fixture(scope="module")
def dataset(made):
    return get_dataset("synthetic", made[0])


def _files(root: Path, folders=("train", "clusters")) -> dict[str, bytes]:
    return {p.relative_to(root).as_posix(): p.read_bytes()
            for f in folders for p in sorted((root / f).rglob("*")) if p.is_file()}


def _route_visit(rel: str) -> tuple[str, str]:
    """``r0001/v0_01.bin`` -> ``("r0001", "v0")``, ``p00_t01/002.bin`` -> ``("p00", "t01")``."""
    folder, name = rel.split("/")
    if folder.startswith("r"):
        return folder, name.split("_")[0]
    route, visit = folder.split("_")
    return route, visit


def _rels(ds) -> list[str]:
    return [ds.train_path(i).relative_to(ds.train_dir).as_posix() for i in range(ds.num_train)]


# ---- the files --------------------------------------------------------------------------

def test_same_seed_same_bytes_and_resume(made, tmp_path):
    out, summary = made
    again = tmp_path / "again"
    second = mx.make_mixture(again, CFG, seed=SEED, workers=1, progress=False)
    reference = _files(out)
    assert _files(again) == reference and len(reference) > 2 * summary["train_clouds"]
    assert ({k: v for k, v in second.items() if k != "seconds"}
            == {k: v for k, v in summary.items() if k != "seconds"})
    # an interrupted run: one route's record and clouds gone, no COMPLETE
    kept = sorted((again / "train" / "r0000").iterdir())
    stamps = [p.stat().st_mtime_ns for p in kept]
    (again / MARKER).unlink()
    (again / ".units" / "route_0001.npz").unlink()
    shutil.rmtree(again / "train" / "r0001")
    mx.make_mixture(again, CFG, seed=SEED, workers=1, progress=False)
    assert _files(again) == reference
    assert [p.stat().st_mtime_ns for p in kept] == stamps          # finished routes skipped
    assert (again / MARKER).is_file()
    # a finished folder returns its summary and writes nothing
    finished = (again / MARKER).read_text()
    everything = {p: p.stat().st_mtime_ns for p in again.rglob("*") if p.is_file()}
    third = mx.make_mixture(again, CFG, seed=SEED, workers=1, progress=False)
    assert third == json.loads(finished)
    assert {p: p.stat().st_mtime_ns for p in again.rglob("*") if p.is_file()} == everything


def test_another_seed_other_bytes(made, tmp_path):
    out, _ = made
    one = dataclasses.replace(CFG, routes=1, push_broom_worlds=0)
    mx.make_mixture(tmp_path, one, seed=OTHER_SEED, workers=1, progress=False)
    common = [p for p in sorted((tmp_path / "train" / "r0000").iterdir())
              if (out / "train" / "r0000" / p.name).exists()]
    assert common and all(p.read_bytes() != (out / "train" / "r0000" / p.name).read_bytes()
                          for p in common)


def test_refuses_other_settings_and_foreign_folders(made, tmp_path):
    out, _ = made
    before = (out / MARKER).read_bytes(), (out / SETTINGS).read_bytes()
    for cfg, seed in ((dataclasses.replace(CFG, routes=3), SEED), (CFG, SEED + 1)):
        with pytest.raises(DatasetError, match="made with other settings"):
            mx.make_mixture(out, cfg, seed=seed, workers=1, progress=False)
    assert ((out / MARKER).read_bytes(), (out / SETTINGS).read_bytes()) == before
    (tmp_path / "notes.txt").write_text("mine\n")
    with pytest.raises(DatasetError, match="is not empty and is not a mixture"):
        mx.make_mixture(tmp_path, CFG, seed=SEED, workers=1, progress=False)
    assert [p.name for p in tmp_path.iterdir()] == ["notes.txt"]
    for bad in (dataclasses.replace(CFG, routes=0), dataclasses.replace(CFG, poses_per_route=1)):
        with pytest.raises(UserError, match="needs routes >= 1 and poses_per_route >= 2"):
            mx.make_mixture(tmp_path / "new", bad, seed=SEED, workers=1, progress=False)


def test_summary_counts(made, dataset):
    out, summary = made
    assert summary["train_clouds"] == dataset.num_train == len(list((out / "train").rglob("*.bin")))
    assert summary["routes"] == CFG.routes + CFG.push_broom_worlds
    assert summary["cluster_pairs"] == len(dataset.cluster_pairs())
    cells = summary["clouds_per_cell"]
    assert sum(cells.values()) == summary["train_clouds"]
    assert cells["sick_lms151/street"] == PUSH_BROOM_CLOUDS
    for cell in cells:
        sensor, scene = cell.split("/")
        assert sensor in SENSORS and scene in SCENES, cell
    groups = dataset.train_groups        # train/groups.txt: each cloud's cell, train.txt order
    assert len(groups) == dataset.num_train
    assert dict(zip(*np.unique(groups, return_counts=True))) == cells
    assert all(groups[i] == "sick_lms151/street" for i, r in enumerate(_rels(dataset))
               if r.startswith("p"))
    single = [r for r in _rels(dataset) if r.startswith("r")]
    assert sorted({_route_visit(r) for r in single}) == [
        (f"r{u:04d}", v) for u in range(CFG.routes) for v in ("v0", "v1")]   # two visits each


def test_train_index_read_by_the_training_reader(dataset):
    ds = dataset
    rels = _rels(ds)
    noisy = ds.train_positions()
    poses = ds.train_poses
    assert ds.has_poses and poses.shape == (ds.num_train, 4, 4)
    for i in range(ds.num_train):
        c = ds.load_train_cloud(i)
        assert c.shape[1] == 6 and len(c) >= mx.MIN_CLOUD_POINTS
        assert np.allclose(np.linalg.norm(c[:, 3:], axis=1), 1.0, atol=1e-4)
        assert np.max(np.linalg.norm(c[:, :3], axis=1)) <= 30.0 + 1e-3    # the 30 m ball
        route = _route_visit(rels[i])[0]
        for j in ds.positives(i):       # positives: the same route, < 5 m by the weak labels
            assert _route_visit(rels[j])[0] == route
            assert np.linalg.norm(noisy[i, :2] - noisy[j, :2]) < 5.0
        for j in ds.non_negatives(i):
            assert _route_visit(rels[j])[0] == route
    # the weak labels are noisy, the poses exact and gravity-aligned translations
    assert np.allclose(poses[:, :3, :3], np.eye(3)) and np.allclose(poses[:, 3], [0, 0, 0, 1])
    error = np.linalg.norm(noisy - poses[:, :3, 3], axis=1)
    assert 0.0 < np.median(error) < 10.0
    assert set(ds.valid_anchors()) >= {i for i in range(ds.num_train) if ds.positives(i).size}


def _residual(anchor: np.ndarray, positive: np.ndarray, offset: np.ndarray) -> float:
    """Median point-to-plane distance (the anchor's normals) of the positive's points moved by
    ``offset (3,)`` (its frame into the anchor's) to their nearest anchor point, over those
    within 1 m of one; the larger of the medians on walls (``|n_z| < 0.7``) and on the rest."""
    p = positive[:, :3].astype(np.float64) + offset
    d, j = cKDTree(anchor[:, :3]).query(p)
    near = d < 1.0
    assert near.mean() > 0.5, "the positive barely overlaps its anchor"
    q, n = anchor[j[near], :3], anchor[j[near], 3:6]
    dist = np.abs(((p[near] - q) * n).sum(axis=1))
    wall = np.abs(n[:, 2]) < 0.7
    assert wall.sum() > 50 and (~wall).sum() > 50
    return float(max(np.median(dist[wall]), np.median(dist[~wall])))


def test_poses_align_the_positives(dataset):
    """poses.txt holds each cloud's centre: a positive moved by the difference of the poses
    lies on its anchor's surfaces; moved by a shifted pose, it does not."""
    ds, poses = dataset, dataset.train_poses
    checked = set()
    for i in range(ds.num_train):
        for j in ds.positives(i):
            if (j, i) in checked:
                continue
            checked.add((i, j))
            a, b = ds.load_train_cloud(i), ds.load_train_cloud(j)
            offset = poses[j, :3, 3] - poses[i, :3, 3]
            good = _residual(a, b, offset)
            assert good < MAX_RESIDUAL, (i, j, good)
            assert _residual(a, b, offset + [SHIFT, SHIFT, 0.0]) > 2 * good, (i, j)
    routes = {_route_visit(ds.train_path(i).relative_to(ds.train_dir).as_posix())[0]
              for i, _ in checked}
    assert len(routes) == CFG.routes + CFG.push_broom_worlds   # every route has a pair


def test_pipeline_batch_has_exact_poses(dataset):
    ds = dataset
    pipe = make_pipeline(ds, batch_size=2, num_points=512, jitter=False, shift=False,
                         small_rotation=False, rotate_1d=False, prefetch=1, num_threads=1)
    batch = pipe.batch_at(0)
    assert batch["has_pose"].tolist() == [True, True]
    poses = ds.train_poses
    for (a, p, _), T in zip(pipe.triplets_at(0), batch["T_pos_to_anchor"]):
        expected = np.eye(4)
        expected[:3, 3] = poses[p, :3, 3] - poses[a, :3, 3]
        np.testing.assert_allclose(T, expected, atol=1e-4)


# ---- the cluster pairs -------------------------------------------------------------------

def _locate(cluster: np.ndarray, clouds: list[np.ndarray], trees: list[cKDTree]
            ) -> list[tuple[int, np.ndarray]]:
    """``(cloud index, centre (3,) in its frame)`` of every training cloud that ``cluster``
    is the crop of: all its rows within :data:`mx.CLUSTER_RADIUS` of the centre, re-centred
    (the normals are the cloud's, unchanged)."""
    hits = []
    for k, (cloud, tree) in enumerate(zip(clouds, trees)):
        for r in np.flatnonzero(np.all(cloud[:, 3:] == cluster[0, 3:], axis=1)):
            centre = cloud[r, :3].astype(np.float64) - cluster[0, :3]
            d, _ = tree.query(cluster[:, :3].astype(np.float64) + centre)
            inside = np.linalg.norm(cloud[:, :3] - centre, axis=1) <= mx.CLUSTER_RADIUS
            if d.max() < ROW_TOLERANCE and abs(int(inside.sum()) - len(cluster)) <= 2:
                hits.append((k, centre))
    return hits


def test_cluster_pairs_are_cut_from_the_clouds(dataset):
    """Each pair is two crops of training clouds: a matching one the same world point seen by
    the two visits of one route, a non-matching one points at least NON_MATCH_DISTANCE apart;
    half match; all centred and within the cluster radius."""
    ds = dataset
    rels = _rels(ds)
    t = ds.train_poses[:, :3, 3]
    clouds = [ds.load_train_cloud(i) for i in range(ds.num_train)]
    trees = [cKDTree(c[:, :3]) for c in clouds]
    labels = []
    for f0, f1, label in ds.cluster_pairs():
        A, B = ds.load_cluster(f0), ds.load_cluster(f1)
        labels.append(label)
        for c in (A, B):
            assert len(c) >= mx.MIN_CLUSTER_POINTS
            assert np.linalg.norm(c[:, :3], axis=1).max() <= mx.CLUSTER_RADIUS + 1e-4
        assert np.linalg.norm(A[:, :3], axis=1).min() < 1e-5   # centred on one of its points
        hits_a = _locate(A, clouds, trees)
        assert hits_a, f0
        (a, ca) = hits_a[0]
        world = ca + t[a]          # one world point, whichever cloud holds the rows
        assert all(np.linalg.norm(c + t[k] - world) < ROW_TOLERANCE for k, c in hits_a)
        hits_b = _locate(B, clouds, trees)
        assert hits_b, f1
        if label:
            route, visit = _route_visit(rels[a])
            assert any(_route_visit(rels[b])[0] == route and _route_visit(rels[b])[1] != visit
                       and np.linalg.norm(cb + t[b] - world) < ROW_TOLERANCE
                       for b, cb in hits_b), f1
        else:
            assert np.linalg.norm(B[:, :3], axis=1).min() < 1e-5
            assert all(np.linalg.norm(cb + t[b] - world) >= mx.NON_MATCH_DISTANCE - 1e-3
                       for b, cb in hits_b), f1
    per_route = (CFG.routes + CFG.push_broom_worlds) * CFG.cluster_pairs_per_route
    assert len(labels) >= per_route // 2
    assert 0.3 <= np.mean(labels) <= 0.7
    if len(labels) == per_route:                 # none given up: even match, odd does not
        assert labels == [1, 0] * (per_route // 2)


# ---- the draws ---------------------------------------------------------------------------

def test_choose_source_follows_the_weights():
    rng = np.random.default_rng(0)
    n = 20000
    counts = np.zeros(len(mx.TRAINING_SOURCES))
    scenes: dict[int, dict[str, int]] = {}
    for _ in range(n):
        src, scene = mx.choose_source(rng)
        k = mx.TRAINING_SOURCES.index(src)
        counts[k] += 1
        assert scene in src.scenes
        scenes.setdefault(k, {}).setdefault(scene, 0)
        scenes[k][scene] += 1
    w = np.array([s.weight for s in mx.TRAINING_SOURCES])
    p = w / w.sum()
    assert np.all(np.abs(counts - n * p) < 5 * np.sqrt(n * p * (1 - p))), (counts, n * p)
    for k, by_scene in scenes.items():    # scenes uniform within a source
        m, q = counts[k], 1 / len(mx.TRAINING_SOURCES[k].scenes)
        assert len(by_scene) == len(mx.TRAINING_SOURCES[k].scenes)
        assert all(abs(c - m * q) < 5 * np.sqrt(m * q * (1 - q)) for c in by_scene.values())
    never = dataclasses.replace(mx.TRAINING_SOURCES[0], weight=0.0)
    only = mx.TRAINING_SOURCES[1]
    assert all(mx.choose_source(rng, (never, only))[0] is only for _ in range(200))


def test_randomised_sensor_within_the_ranges():
    rnd = mx.Randomisation()
    for src in mx.TRAINING_SOURCES:
        base = dataclasses.replace(SENSORS[src.sensor], **dict(src.changes))
        rng = np.random.default_rng(3)
        draws = [mx.randomised_sensor(src, rng, rnd) for _ in range(200)]
        scale = np.array([s.noise_std / base.noise_std for s in draws])
        dropout = np.array([s.dropout for s in draws])
        ranges = [(scale, rnd.noise_scale), (dropout, rnd.dropout)]
        if hasattr(base, "integration_s"):
            ranges.append((np.array([s.integration_s for s in draws]), rnd.integration_s))
        for values, (lo, hi) in ranges:
            assert lo - 1e-12 <= values.min() and values.max() <= hi + 1e-12, src
            assert values.min() < lo + 0.1 * (hi - lo) and values.max() > hi - 0.1 * (hi - lo)
        drawn = {"noise_std", "dropout", "integration_s"}
        for s in draws[:3]:      # the rest is the catalogue's sensor with the source's changes
            assert type(s) is type(base)
            assert ({k: v for k, v in dataclasses.asdict(s).items() if k not in drawn}
                    == {k: v for k, v in dataclasses.asdict(base).items() if k not in drawn})
        for field, value in src.changes:
            if field not in drawn:
                assert getattr(draws[0], field) == value


def _materials(n: int, ground_share: float, rng: np.random.Generator) -> np.ndarray:
    others = [v for k, v in MATERIALS.items() if k != "ground"]
    m = rng.choice(others, size=n)
    m[rng.random(n) < ground_share] = MATERIALS["ground"]
    return m


def _kept(keep: np.ndarray, material: np.ndarray) -> tuple[float, float]:
    ground = material == MATERIALS["ground"]
    return float(keep[ground].mean()), float(keep[~ground].mean())


def test_randomised_returns_thin_by_the_drawn_shares():
    rng = np.random.default_rng(5)
    material = _materials(100_000, 0.4, rng)
    off = mx.Randomisation(thin_probability=0.0, ground_probability=0.0)
    assert mx.randomised_returns(material, rng, off).all()
    ground_only = dataclasses.replace(off, ground_probability=1.0, ground_keep=(0.25, 0.25))
    g, o = _kept(mx.randomised_returns(material, rng, ground_only), material)
    assert abs(g - 0.25) < 0.01 and o == 1.0
    thin_only = dataclasses.replace(off, thin_probability=1.0, keep_share=(0.5, 0.5))
    g, o = _kept(mx.randomised_returns(material, rng, thin_only), material)
    assert abs(g - 0.5) < 0.01 and abs(o - 0.5) < 0.01
    # the defaults: each thinning with its probability, shares within their ranges
    rnd = mx.Randomisation()
    material = _materials(20_000, 0.4, rng)
    shares = np.array([_kept(mx.randomised_returns(material, rng, rnd), material)
                       for _ in range(300)])
    g, o = shares[:, 0], shares[:, 1]
    assert o.min() > rnd.keep_share[0] - 0.02
    assert g.min() > rnd.keep_share[0] * rnd.ground_keep[0] - 0.02
    # (sampling noise of a share: ~2 % of the ratio; the bounds are 5 of it)
    assert np.all(g / o < 1.1) and (g / o).min() > rnd.ground_keep[0] - 0.05
    thinned, ground_thinned = np.mean(o < 0.98), np.mean(g / o < 0.95)
    p_thin = rnd.thin_probability * (0.98 - rnd.keep_share[0]) / np.ptp(rnd.keep_share)
    p_ground = rnd.ground_probability * (0.95 - rnd.ground_keep[0]) / np.ptp(rnd.ground_keep)
    assert abs(thinned - p_thin) < 0.1 and abs(ground_thinned - p_ground) < 0.1


def test_sources_cover_the_catalogue_and_fit_their_scenes():
    """Every source names a catalogue sensor (and fields it has) and catalogue scenes; every
    sensor but the push-broom line scanner (its own routes) and every scene is in the mixture;
    each platform fits under the ceilings of its scenes and each scene holds a default route."""
    for src in mx.TRAINING_SOURCES:
        assert src.sensor in SENSORS and src.weight > 0
        assert set(src.scenes) <= set(SCENES) and len(set(src.scenes)) == len(src.scenes)
        dataclasses.replace(SENSORS[src.sensor], **dict(src.changes))   # fields it has
    assert {s.sensor for s in mx.TRAINING_SOURCES} == set(SENSORS) - {"sick_lms151"}
    assert {sc for s in mx.TRAINING_SOURCES for sc in s.scenes} == set(SCENES)
    cfg = mx.MixtureConfig()
    layouts = {(scene, 0): SCENES[scene].build(0) for scene in SCENES}
    for scene in SCENES:       # ceilings drawn per layout: a few more (indoor layouts are quick)
        if "ceiling_z" in layouts[scene, 0].facts:
            layouts.update({(scene, seed): SCENES[scene].build(seed) for seed in (1, 2)})
    for src in mx.TRAINING_SOURCES:
        for (scene, seed), layout in layouts.items():
            if scene in src.scenes:
                low, high = mount_heights(src.platform, layout.facts)
                assert src.platform.heights[0] <= low <= high <= src.platform.heights[1]
                if "ceiling_z" in layout.facts:
                    room = (layout.facts["ceiling_z"] - layout.facts.get("ceiling_band", 0.0)
                            - CEILING_CLEARANCE)
                    assert high <= room + 1e-9, (src.sensor, src.platform.name, scene, seed)
                poses = layout.poses(np.random.default_rng(seed), 2 * cfg.poses_per_route,
                                     cfg.pose_spacing[1] / 2)
                assert poses.shape == (2 * cfg.poses_per_route, 4, 4)


# ---- the training config -----------------------------------------------------------------

def _flat(cfg, prefix: str = "") -> dict:
    out = {}
    for k, v in cfg.items():
        out.update(_flat(v, f"{prefix}{k}.") if hasattr(v, "items") else {prefix + k: v})
    return out


def test_config_fine_tunes_the_shipped_weights():
    """configs/mixture.py: configs/synthetic.py's fields (none new: a mistyped name would be a
    new field, silently unused), the network of the weights it starts from, and its command."""
    import sys

    from configs import mixture as mixture_config
    from configs import synthetic
    from featnet_jax import pretrained, train_config
    from featnet_jax.warm_start import INIT_PARTS

    c, base = mixture_config.get_config(), synthetic.get_config()
    assert set(_flat(c)) == set(_flat(base))
    assert c.dataset == base.dataset == "synthetic"
    assert Path(c.init_from).is_file() and c.init_parts in INIT_PARTS
    _, shipped = pretrained.load_variables(c.init_from)
    # "all" parts load into the same network; it trains at the paper's 2 m ball, the one the
    # shipped weights were trained at (they ship with a 4 m ball, an inference setting that no
    # parameter's shape depends on)
    assert train_config.model_config(c) == dataclasses.replace(shipped, radius=2.0)
    assert shipped.radius == 4.0
    assert train_config.phase_loss(c, "full") == train_config.phase_loss(base, "full")
    doc = sys.modules[mixture_config.__name__].__doc__
    assert "python -m experiments.train --config=configs/mixture.py" in doc
    assert "python -m experiments.make_mixture --out=" in doc


# ---- the entry point ---------------------------------------------------------------------

def test_cli_errors_are_one_line(tmp_path):
    r = run_cli("make_mixture")
    assert r.returncode == 2 and "Traceback" not in r.stderr, r.stderr
    assert "error: --out is required (the folder of the mixture)" in r.stderr
    (tmp_path / "notes.txt").write_text("mine\n")
    r = run_cli("make_mixture", f"--out={tmp_path}", "--preset=tiny", "--workers=1")
    assert r.returncode == 2 and "Traceback" not in r.stderr, r.stderr
    assert f"error: {tmp_path} exists, is not empty and is not a mixture" in r.stderr
    assert [p.name for p in tmp_path.iterdir()] == ["notes.txt"]


def test_unfinished_mixture_says_how_to_resume(made, tmp_path):
    """An interrupted mixture (settings written, no COMPLETE) names make_mixture, not
    make_synthetic; a named preset gives the command line."""
    from featnet_jax.sim.completion import unfinished_message

    root, _ = made
    partial = tmp_path / "partial"
    partial.mkdir()
    shutil.copy(Path(root) / SETTINGS, partial / SETTINGS)
    msg = unfinished_message(partial)
    assert "make_mixture was interrupted" in msg and "make_synthetic" not in msg
    assert "make_mixture(" in msg                     # CFG is not a named preset
    named = json.loads((Path(root) / SETTINGS).read_text())
    named["config"] = mx.plain_config(mx.MIXTURE_PRESETS["tiny"])
    (partial / SETTINGS).write_text(json.dumps(named))
    assert (f"python -m experiments.make_mixture --preset=tiny --seed={named['seed']} "
            f"--out={partial}") in unfinished_message(partial)
    (partial / MARKER).write_text("{}")
    assert unfinished_message(partial) is None


def test_generalist_config_balances_the_cells(dataset):
    """configs/generalist.py: configs/mixture.py's fields and recipe, anchors balanced over the
    cells (which the mixture's groups.txt makes possible), and its command."""
    import sys

    from configs import generalist
    from configs import mixture as mixture_config
    from featnet_jax.train_loop import make_pipeline

    c, base = generalist.get_config(), mixture_config.get_config()
    assert set(_flat(c)) == set(_flat(base))
    assert c.balance == "group" and base.balance == "none"
    assert c.init_from == base.init_from and c.loss == base.loss and c.model == base.model
    p = make_pipeline(c, dataset, "full")                     # what experiments.train builds
    assert p.config.balance == "group"
    groups = dataset.train_groups[p.anchors]
    drawn = dataset.train_groups[np.concatenate([p.epoch_anchors(e) for e in range(50)])]
    shares = {g: np.mean(drawn == g) for g in np.unique(groups)}
    assert max(shares.values()) - min(shares.values()) < 0.1, shares
    doc = sys.modules[generalist.__name__].__doc__
    assert "python -m experiments.train --config=configs/generalist.py" in doc
