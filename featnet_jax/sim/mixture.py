"""The training mixture over sensors and scenes (issue 19): a training set in the Oxford layout
(``train/`` with exact poses, ``clusters/`` for validation) whose clouds come from every sensor
of the catalogue (``sim/sensor_models/``) in every scene it is used in (``sim/scenes/``), with
domain randomisation of density, noise, dropout and ground share.

A *route* is one seeded scene layout walked (or driven) twice: ``poses_per_route`` poses per
visit, the two visits interleaved along one stretch of the path (``pose_spacing`` m between
consecutive poses of a visit, half that between the visits), each visit with its own transients,
mount (height and tilt drawn from the platform) and randomised sensor. Each scan is assembled as
the simulator's training clouds (``clouds.assemble``: 30 m ball about the points' mean, VoxelGrid
0.2 m, normals), in a gravity-aligned frame at the points' mean, so the pose of a cloud is a
translation; noisy positions (``generate._gps_noise``) give the weak labels. Routes are placed
:data:`ROUTE_OFFSET` m apart, so that positives (< 5 m) and non-negatives (< 50 m) are clouds of
one route. Push-broom drives of street worlds (``generate.scan_stream`` / ``scan_windows``, as
``make_synthetic``'s training drives) join as their own routes.

The layouts are drawn from seeds salted with :data:`LAYOUT_SALT`, so they are not those of the
per-sensor test sets (``sim/sensor_tests.py``) or of ``make_synthetic``'s worlds.

Work is split into units (one route), each seeded by ``[seed, LAYOUT_SALT, unit]`` only and
written atomically with a record ``.units/<name>.npz``: a resumed run skips finished units; the
indices, the cluster pairs and ``COMPLETE`` are written last.
"""
from __future__ import annotations

import dataclasses
import json
import os
import time
from pathlib import Path
from typing import Sequence

import numpy as np
from tqdm import tqdm

from featnet_jax.datasets.oxford import GROUPS_FILE
from featnet_jax.errors import DatasetError, UserError
from featnet_jax.io import write_bin
from featnet_jax.sim import clouds, generate, layouts
from featnet_jax.sim.completion import MARKER, MIXTURE_KIND, SETTINGS
from featnet_jax.sim.mixture_presets import (MIXTURE_PRESETS, MixtureConfig, Randomisation,
                                             plain_config)
from featnet_jax.sim.scenes import SCENES, scene_of
from featnet_jax.sim.sensor_models import SENSORS
from featnet_jax.sim.sensor_tests import (HAND_HELD, LIVOX_INTEGRATION_S, MIN_CLOUD_POINTS,
                                          TERRESTRIAL_STEP_DEG, TRIPOD, VEHICLE, Platform,
                                          mount_heights)
from featnet_jax.sim.sensors import MATERIALS, Mount, cast_scan, remount
from featnet_jax.sim.world import build_world

#: Bumped when a change alters the bytes written for the same settings.
VERSION = 1
#: Salt of the mixture's layout seeds (other than the test sets' and make_synthetic's).
LAYOUT_SALT = 0x31F
#: Distance between routes in the coordinates of the index files, m (>> the 50 m of tau_n).
ROUTE_OFFSET = 10000.0
#: Cluster radius and fewest points of a cluster (``generate``'s).
CLUSTER_RADIUS = generate.CLUSTER_RADIUS
MIN_CLUSTER_POINTS = generate.MIN_CLUSTER_POINTS
#: A non-matching cluster pair is at least this far apart, m (``generate.unit_clusters``).
NON_MATCH_DISTANCE = 20.0
#: Pose draws of a route before giving up.
ROUTE_ATTEMPTS = 8


@dataclasses.dataclass(frozen=True)
class Source:
    """Sensor on a platform in some scenes; a route picks a source by ``weight``, then a scene.

    Attributes:
      sensor: name in ``SENSORS``; scenes: names in ``SCENES``; platform: its ``Platform``.
      changes: ``((field, value), ...)`` applied to the catalogue's sensor (the Livox's
        ``integration_s`` is then redrawn per visit, :attr:`Randomisation.integration_s`).
      weight: relative share of the single-scan routes.
    """
    sensor: str
    scenes: tuple
    platform: Platform
    changes: tuple = ()
    weight: float = 1.0


_VEHICLE_SCENES = ("street", "campus_square", "parking_garage")
_HAND_HELD_SCENES = ("indoor_hall", "corridor", "forest_path", "campus_square", "parking_garage")

#: What scans the single-scan routes: every spinning sensor on a vehicle, hand-held sensors
#: indoors and on paths, the Livox on both, the survey scanner on a tripod.
TRAINING_SOURCES: tuple[Source, ...] = (
    Source("vlp16", _VEHICLE_SCENES, VEHICLE),
    Source("hdl32e", _VEHICLE_SCENES, VEHICLE),
    Source("hdl64e", _VEHICLE_SCENES, VEHICLE),
    Source("os1_64", _VEHICLE_SCENES, VEHICLE),
    Source("os1_128", _VEHICLE_SCENES, VEHICLE),
    Source("os0_128", _HAND_HELD_SCENES, HAND_HELD, weight=1.5),
    Source("vlp16", ("indoor_hall", "corridor", "forest_path"), HAND_HELD, weight=0.5),
    Source("os1_64", ("indoor_hall", "corridor", "forest_path"), HAND_HELD, weight=0.5),
    Source("livox_mid40", ("street", "campus_square"), VEHICLE,
           (("integration_s", LIVOX_INTEGRATION_S),)),
    Source("livox_mid40", ("indoor_hall", "corridor", "parking_garage"), HAND_HELD,
           (("integration_s", LIVOX_INTEGRATION_S),)),
    Source("terrestrial", ("forest_path", "campus_square", "indoor_hall", "parking_garage"),
           TRIPOD, (("step_deg", TERRESTRIAL_STEP_DEG),), weight=1.5),
)


def _unit_rng(seed: int, unit: int, *more: int) -> np.random.Generator:
    return np.random.default_rng([seed, LAYOUT_SALT, unit, *more])


def choose_source(rng: np.random.Generator, sources: Sequence[Source] = TRAINING_SOURCES
                  ) -> tuple[Source, str]:
    """A source by weight, then one of its scenes uniformly."""
    w = np.array([s.weight for s in sources], np.float64)
    src = sources[int(rng.choice(len(sources), p=w / w.sum()))]
    return src, str(src.scenes[int(rng.integers(len(src.scenes)))])


def randomised_sensor(src: Source, rng: np.random.Generator, rnd: Randomisation):
    """The catalogue's sensor with the source's changes and a drawn noise and dropout."""
    sensor = dataclasses.replace(SENSORS[src.sensor], **dict(src.changes))
    changes = {"noise_std": sensor.noise_std * float(rng.uniform(*rnd.noise_scale)),
               "dropout": float(rng.uniform(*rnd.dropout))}
    if hasattr(sensor, "integration_s"):
        changes["integration_s"] = float(rng.uniform(*rnd.integration_s))
    return dataclasses.replace(sensor, **changes)


def randomised_returns(material: np.ndarray, rng: np.random.Generator, rnd: Randomisation
                       ) -> np.ndarray:
    """Keep mask ``(M,)`` bool of a scan's returns with materials ``material (M,)``: density
    thinning and ground thinning, each applied with its probability."""
    keep = np.ones(len(material), bool)
    if rng.random() < rnd.thin_probability:
        keep &= rng.random(len(material)) < rng.uniform(*rnd.keep_share)
    if rng.random() < rnd.ground_probability:
        ground = material == MATERIALS["ground"]
        keep &= ~ground | (rng.random(len(material)) < rng.uniform(*rnd.ground_keep))
    return keep


def _record(out: str, name: str) -> str:
    return os.path.join(out, ".units", name + ".npz")


def _single_scan_route(out: str, seed: int, cfg: MixtureConfig, unit: int) -> None:
    """Route ``unit``: a source and scene, ``2 x poses_per_route`` scans, written as
    ``r{unit:04d}/v{visit}_{k:02d}.bin``; record: paths, centres (world), visit, sensor, scene."""
    rng = _unit_rng(seed, unit)
    src, scene_name = choose_source(rng)
    kind = SCENES[scene_name]
    layout = kind.build(int(rng.integers(2 ** 31)))
    n = cfg.poses_per_route
    for attempt in range(ROUTE_ATTEMPTS):
        spacing = float(rng.uniform(*cfg.pose_spacing))
        try:
            poses = layout.poses(rng, 2 * n, spacing / 2)
        except ValueError:
            n = max(2, n - 1)
            continue
        written = []
        for visit in range(2):
            vrng = _unit_rng(seed, unit, attempt, visit)
            scene = scene_of(layout, layout.transients(vrng))
            sensor = randomised_sensor(src, vrng, cfg.randomisation)
            mount = Mount.random(vrng, mount_heights(src.platform, layout.facts),
                                 src.platform.max_tilt_deg)
            sensor = remount(sensor, mount)
            for k, pose in enumerate(poses[visit::2]):
                scan = cast_scan(sensor, scene, pose, vrng)
                keep = randomised_returns(scan.material, vrng, cfg.randomisation)
                world = scan.world_points()[keep]
                if len(world) < MIN_CLOUD_POINTS:
                    continue
                cloud, centre = clouds.assemble(world, np.broadcast_to(scan.origin, world.shape))
                if len(cloud) < MIN_CLOUD_POINTS:
                    continue
                written.append((f"r{unit:04d}/v{visit}_{k:02d}.bin", cloud, centre, visit))
        if sum(w[3] == 0 for w in written) and sum(w[3] == 1 for w in written):
            break
    else:
        raise DatasetError(f"mixture route {unit} ({src.sensor} in {scene_name}): no two visits "
                           f"with {MIN_CLOUD_POINTS}-point scans in {ROUTE_ATTEMPTS} attempts")
    for rel, cloud, _, _ in written:
        write_bin(os.path.join(out, "train", rel), cloud)
    centres = np.array([w[2] for w in written]) + [ROUTE_OFFSET * unit, 0.0, 0.0]
    noisy = np.concatenate([centres[np.array([w[3] for w in written]) == v]
                            + generate._gps_noise(rng, sum(w[3] == v for w in written))
                            for v in (0, 1)])
    order = np.argsort([w[3] for w in written], kind="stable")
    centres = centres[order]
    layouts.write_npz(_record(out, f"route_{unit:04d}"),
                      rels=np.asarray([written[i][0] for i in order]), centres=centres,
                      noisy=noisy, visit=np.asarray([written[i][3] for i in order]),
                      sensor=np.asarray(src.sensor), scene=np.asarray(scene_name),
                      platform=np.asarray(src.platform.name))


def _push_broom_route(out: str, seed: int, cfg: MixtureConfig, unit: int, world_index: int
                      ) -> None:
    """Push-broom drives of one street world: ``push_broom_traversals`` drives, clouds every
    ``Preset.cloud_spacing`` m over ``Preset.window`` m windows (``generate.unit_train``)."""
    rng = _unit_rng(seed, unit)
    world = build_world(int(rng.integers(2 ** 31)), cfg.push_broom_route, generate.MARGIN)
    spacing, window = 10.0, 60.0
    K = int((cfg.push_broom_route - window) // spacing) + 1
    starts = generate.MARGIN + spacing * np.arange(K)
    rels, centres, noisy, visit = [], [], [], []
    for j in range(cfg.push_broom_traversals):
        trng = _unit_rng(seed, unit, j)
        stream = generate.scan_stream(world, trng, generate.MARGIN - 1.0,
                                      generate.MARGIN + cfg.push_broom_route + 1.0)
        cs = []
        for k, (cloud, c) in enumerate(generate.scan_windows(stream, starts, window)):
            rel = f"p{world_index:02d}_t{j:02d}/{k:03d}.bin"
            write_bin(os.path.join(out, "train", rel), cloud)
            rels.append(rel)
            cs.append(c)
            visit.append(j)
        cs = np.asarray(cs) + [ROUTE_OFFSET * unit, 0.0, 0.0]
        centres.append(cs)
        noisy.append(cs + generate._gps_noise(trng, len(cs)))
    layouts.write_npz(_record(out, f"route_{unit:04d}"), rels=np.asarray(rels),
                      centres=np.concatenate(centres), noisy=np.concatenate(noisy),
                      visit=np.asarray(visit), sensor=np.asarray("sick_lms151"),
                      scene=np.asarray("street"), platform=np.asarray("vehicle"))


def _units(cfg: MixtureConfig) -> list[tuple]:
    singles = [("single", u) for u in range(cfg.routes)]
    brooms = [("push_broom", cfg.routes + w, w) for w in range(cfg.push_broom_worlds)]
    return brooms + singles


def _run(args) -> None:
    out, seed, cfg, unit = args
    if unit[0] == "single":
        _single_scan_route(out, seed, cfg, unit[1])
    else:
        _push_broom_route(out, seed, cfg, unit[1], unit[2])


def _cluster_pairs(out: str, seed: int, cfg: MixtureConfig, recs: list[dict]) -> list[int]:
    """Validation cluster pairs ``clusters/{i}_{0,1}.bin``, even = matching (one place seen on
    both visits of a route), odd = non-matching (a cloud of any route, the two places at least
    :data:`NON_MATCH_DISTANCE` m apart). Returns the labels."""
    labels, i = [], 0
    cache: dict = {}

    def cloud(rel):
        if rel not in cache:
            if len(cache) > 64:
                cache.clear()
            cache[rel] = np.fromfile(os.path.join(out, "train", rel), np.float32).reshape(-1, 6)
        return cache[rel]

    for r, rec in enumerate(recs):
        rng = _unit_rng(seed, 10 ** 6 + r)
        v = rec["visit"]
        first, second = np.flatnonzero(v == v.min()), np.flatnonzero(v != v.min())
        for p in range(cfg.cluster_pairs_per_route):
            match = p % 2 == 0
            for _ in range(200):
                a = int(rng.choice(first))
                A = cloud(str(rec["rels"][a]))
                wgt = np.where(np.abs(A[:, 5]) < 0.8, 1.0, 0.3)
                pa = A[rng.choice(len(A), p=wgt / wgt.sum()), :3]
                P = pa + rec["centres"][a]
                if match:
                    b = int(second[np.argmin(np.linalg.norm(rec["centres"][second] - P, axis=1))])
                    B, pb = cloud(str(rec["rels"][b])), P - rec["centres"][b]
                    if np.linalg.norm(pb) > 30.0 - CLUSTER_RADIUS:
                        continue
                else:
                    other = recs[int(rng.integers(len(recs)))]
                    b = int(rng.integers(len(other["rels"])))
                    B = cloud(str(other["rels"][b]))
                    pb = B[rng.integers(len(B)), :3]
                    if np.linalg.norm(pb + other["centres"][b] - P) < NON_MATCH_DISTANCE:
                        continue
                ca = clouds.crop_ball(A, pa, CLUSTER_RADIUS)
                cb = clouds.crop_ball(B, pb, CLUSTER_RADIUS)
                if len(ca) >= MIN_CLUSTER_POINTS and len(cb) >= MIN_CLUSTER_POINTS:
                    break
            else:
                continue
            write_bin(os.path.join(out, "clusters", f"{i}_0.bin"), ca)
            write_bin(os.path.join(out, "clusters", f"{i}_1.bin"), cb)
            labels.append(int(match))
            i += 1
    return labels


def _settings(seed: int, cfg: MixtureConfig) -> dict:
    s = {"version": VERSION, "kind": MIXTURE_KIND, "seed": int(seed), "config": plain_config(cfg),
         "sources": [dataclasses.asdict(s) for s in TRAINING_SOURCES]}
    return json.loads(json.dumps(s, sort_keys=True))


def make_mixture(out: str | os.PathLike, cfg: MixtureConfig = MixtureConfig(), seed: int = 0,
                 workers: int = 2, progress: bool = True) -> dict:
    """Generate (or resume) the mixture in ``out``; returns the summary written to
    ``out/COMPLETE`` (clouds per sensor, scene and platform)."""
    if cfg.routes < 1 or cfg.poses_per_route < 2:
        raise UserError(f"a mixture needs routes >= 1 and poses_per_route >= 2, got "
                        f"{cfg.routes} and {cfg.poses_per_route}")
    out = os.path.abspath(out)
    settings = _settings(seed, cfg)
    cfg_path, marker = os.path.join(out, SETTINGS), os.path.join(out, MARKER)
    if os.path.exists(cfg_path):
        if json.loads(Path(cfg_path).read_text()) != settings:
            raise DatasetError(f"{out} holds a dataset made with other settings ({cfg_path}); "
                               "delete it or choose another --out")
        if os.path.exists(marker):
            return json.loads(Path(marker).read_text())
    elif os.path.isdir(out) and os.listdir(out):
        raise DatasetError(f"{out} exists, is not empty and is not a mixture; choose another --out")
    os.makedirs(os.path.join(out, ".units"), exist_ok=True)
    layouts.write_text(cfg_path, [json.dumps(settings, sort_keys=True)])
    t0 = time.time()
    units = _units(cfg)
    todo = [(out, seed, cfg, u) for u in units
            if not os.path.exists(_record(out, f"route_{u[1]:04d}"))]
    with tqdm(total=len(units), initial=len(units) - len(todo), desc="mixture routes",
              unit="route", disable=not progress) as bar:
        generate.run_units(_run, todo, workers, bar)
    recs = [dict(np.load(_record(out, f"route_{u[1]:04d}"))) for u in units]
    rels = [str(x) for r in recs for x in r["rels"]]
    centres = np.concatenate([r["centres"] for r in recs])
    noisy = np.concatenate([r["noisy"] for r in recs])
    poses = np.tile(np.eye(4), (len(centres), 1, 1))
    poses[:, :3, 3] = centres
    layouts.write_train_index(os.path.join(out, "train"), rels, noisy, poses)
    layouts.write_text(os.path.join(out, "train", GROUPS_FILE),
                       [f"{r['sensor']}/{r['scene']}" for r in recs for _ in r["rels"]])
    labels = _cluster_pairs(out, seed, cfg, recs)
    layouts.write_cluster_index(os.path.join(out, "clusters", "filenames.txt"), labels)
    counts: dict = {}
    for r in recs:
        key = f"{r['sensor']}/{r['scene']}"
        counts[key] = counts.get(key, 0) + len(r["rels"])
    summary = {"train_clouds": len(rels), "cluster_pairs": len(labels), "routes": len(recs),
               "clouds_per_cell": dict(sorted(counts.items())),
               "seconds": round(time.time() - t0, 1), "config": settings}
    layouts.write_text(marker, [json.dumps(summary, sort_keys=True)])
    return summary
