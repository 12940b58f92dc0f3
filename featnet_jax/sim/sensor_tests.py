"""Per-sensor synthetic test sets (issue 19): for each cell (sensor, scene) of
:data:`SENSOR_TEST_MATRIX`, pairs of scans of two visits of a scene, in the ``test_models/``
layout that ``experiments.evaluate --dataset=synthetic`` reads, so that each sensor has its own
yardstick.

A pair: one seeded scene layout (``sim/scenes/``), two platform poses along its path a spacing
drawn from the platform's baseline range apart, two visits (each with its own transients: parked
cars, people, furniture moved, foliage redrawn), one scan per visit by the cell's sensor on a
mount drawn per visit (height, tilt); a push-broom sensor accumulates its line scans along a
drive instead (``sim/generate.py``'s ``scan_stream`` / ``scan_windows``). Each scan is assembled
as the simulator's test clouds (``clouds.assemble``: 30 m ball about the points' mean, VoxelGrid
0.2 m, normals; at most ``generate.TEST_POINTS`` points), in a gravity-aligned local frame at
the points' mean turned by a random yaw; the ground truth follows from the frames exactly
(push-broom clouds carry the simulated INS error of their line scans, as ``make_synthetic``'s).
The stored clouds are levelled whatever the mount's tilt: the tilt shapes what the sensor sees.

Output, one folder per cell, ``out/<sensor>/<scene>/``: ``test_models/{idx}.bin`` (float32
``x y z nx ny nz``; pair ``i`` is clouds ``2i`` and ``2i + 1``), ``test_models/groundtruths.txt``
(``T`` maps ``2i + 1`` into ``2i``'s frame), ``test_models/viewpoints.txt`` (``idx x y z``: where
the sensor stood in each cloud's frame, metres; single-scan sensors only), ``cell.json`` (per
pair: layout seed, spacing, mounts, point counts), :data:`CELL_SETTINGS` (written first) and
``COMPLETE`` (written last). A cell is seeded by ``[seed, scene, pair, ...]`` only: the cells of
one scene share layouts, poses (per platform) and visits, whatever else is generated; a rerun
skips finished cells.
"""
from __future__ import annotations

import dataclasses
import functools
import json
import os
import time
import zlib
from pathlib import Path
from typing import Iterable, Mapping, Sequence

import numpy as np
from scipy.spatial import cKDTree
from tqdm import tqdm

from featnet_jax.config import RansacConfig
from featnet_jax.errors import DatasetError, UserError
from featnet_jax.geometry import make_transform, rotation_z
from featnet_jax.io import write_bin
from featnet_jax.sim import clouds, layouts
from featnet_jax.sim.completion import MARKER
from featnet_jax.sim.generate import MARGIN, TEST_POINTS, scan_stream, scan_windows
from featnet_jax.sim.scenes import SCENES, SceneKind, SceneLayout, scene_of
from featnet_jax.sim.sensor_models import SENSORS
from featnet_jax.sim.sensors import Mount, PushBroom, Sensor, cast_scan, remount
from featnet_jax.sim.world import build_world

#: Bumped when a change alters the bytes written for the same settings.
VERSION = 1
#: A cell's settings, written first (a rerun with other settings is refused).
CELL_SETTINGS = ".sensor_test.json"
#: A cell's per-pair record.
CELL_RECORD = "cell.json"
#: Per cloud, where its sensor stood in its frame (``idx x y z``, metres), in ``test_models/``.
VIEWPOINTS = "viewpoints.txt"
#: Default pairs per cell.
DEFAULT_PAIRS = 10
#: Route length a push-broom cloud accumulates, m (``make_synthetic``'s test clouds:
#: ``Preset.window``).
PUSH_BROOM_WINDOW = 60.0
#: Route scanned beyond a push-broom window's ends, m (as ``generate.unit_test``).
PUSH_BROOM_SLACK = 1.0
#: Fewest points of a usable test cloud (``generate.scan_windows`` refuses fewer).
MIN_CLOUD_POINTS = 1000
#: Pose draws per pair before giving up (a pose facing a wall at close range may see too little;
#: a narrow field of view at a corner may see nothing of the other scan).
POSE_ATTEMPTS = 8
#: A pair overlaps when at least this share of the second cloud lies within
#: :data:`OVERLAP_DISTANCE` of the first under the ground truth (test sets keep overlapping
#: pairs; 3DMatch keeps pairs with 30 % overlap).
MIN_OVERLAP = 0.3
#: The protocol's RANSAC inlier threshold, m.
OVERLAP_DISTANCE = RansacConfig.threshold
#: A mount stays this far below the lowest thing hanging from a ceiling (the layout's facts
#: ``ceiling_z - ceiling_band``), m: a roof-rack Lidar in a 2.3 m parking garage sits lower.
CEILING_CLEARANCE = 0.2
#: Livox Mid-40 accumulation, s (Livox: denser coverage from ~0.1 s to ~1 s).
LIVOX_INTEGRATION_S = 0.5
#: Angular step of the survey scanner here, deg: 0.13 m at the 30 m crop, finer than the 0.2 m
#: voxels the clouds are averaged to (the catalogue's 0.1 deg casts 4x the rays for the same cloud).
TERRESTRIAL_STEP_DEG = 0.25


@dataclasses.dataclass(frozen=True)
class Platform:
    """What carries the sensor, and how far apart the two scans of a pair are.

    Attributes:
      name: ``vehicle``, ``hand_held`` or ``tripod``.
      heights: sensor height range above the ground, m (``Mount.random``).
      max_tilt_deg: pitch and roll drawn uniform in ``+-max_tilt_deg`` deg per visit.
      baselines: spacing along the path of the two poses of a pair, uniform in this range, m.
    """
    name: str
    heights: tuple
    max_tilt_deg: float
    baselines: tuple


#: Roof rack of a car or van (level), scans 2-12 m apart.
VEHICLE = Platform("vehicle", (1.7, 2.5), 0.0, (2.0, 12.0))
#: Hand-held or backpack, tilted up to ``sensors.MAX_TILT_DEG``, scans 1-6 m apart.
HAND_HELD = Platform("hand_held", (1.2, 1.6), 10.0, (1.0, 6.0))
#: Survey tripod (self-levelling), stations 3-10 m apart.
TRIPOD = Platform("tripod", (1.3, 1.7), 0.0, (3.0, 10.0))


@dataclasses.dataclass(frozen=True)
class Cell:
    """One (sensor, scene) of the matrix.

    Attributes:
      sensor: name in ``SENSORS``; scene: name in ``SCENES``; platform: its :class:`Platform`.
      changes: ``((field, value), ...)`` applied to the catalogue's sensor
        (``dataclasses.replace``), e.g. a longer accumulation.
    """
    sensor: str
    scene: str
    platform: Platform
    changes: tuple = ()

    @property
    def name(self) -> str:
        """``"<sensor>/<scene>"``, the cell's folder under the output."""
        return f"{self.sensor}/{self.scene}"

    def make_sensor(self) -> Sensor:
        """The catalogue's sensor with :attr:`changes`."""
        return dataclasses.replace(SENSORS[self.sensor], **dict(self.changes))

    def to_dict(self) -> dict:
        return {"sensor": self.sensor, "scene": self.scene,
                "platform": dataclasses.asdict(self.platform),
                "changes": {k: v for k, v in self.changes}}


def _cells(sensors: Sequence[str], scenes: Sequence[str], platform: Platform,
           changes: tuple = ()) -> tuple[Cell, ...]:
    return tuple(Cell(s, k, platform, changes) for s in sensors for k in scenes)


#: Which sensor in which scenes on what platform (issue 19).
SENSOR_TEST_MATRIX: tuple[Cell, ...] = (
    _cells(("vlp16", "hdl32e", "hdl64e", "os1_64", "os1_128"),
           ("street", "campus_square", "parking_garage"), VEHICLE)
    + _cells(("os0_128",), ("indoor_hall", "corridor", "forest_path"), HAND_HELD)
    + _cells(("livox_mid40",), ("street",), VEHICLE,
             (("integration_s", LIVOX_INTEGRATION_S),))
    + _cells(("livox_mid40",), ("indoor_hall",), HAND_HELD,
             (("integration_s", LIVOX_INTEGRATION_S),))
    + _cells(("terrestrial",), ("forest_path", "campus_square"), TRIPOD,
             (("step_deg", TERRESTRIAL_STEP_DEG),))
    # push-broom line scans accumulated along a drive: only a street has a drivable route; the
    # SICK keeps its RobotCar mount (sensors.PushBroom)
    + _cells(("sick_lms151",), ("street",), VEHICLE)
)


def _choose(names: Iterable[str] | None, valid: Sequence[str], what: str) -> list[str]:
    if names is None:
        return list(valid)
    names = list(dict.fromkeys(names))
    bad = [n for n in names if n not in valid]
    if not names or bad:
        raise UserError(f"unknown {what} {', '.join(map(repr, bad)) or '(none given)'}; "
                        f"choose from {', '.join(valid)}")
    return names


def select_cells(sensors: Iterable[str] | None = None, scenes: Iterable[str] | None = None,
                 matrix: Sequence[Cell] = SENSOR_TEST_MATRIX) -> list[Cell]:
    """The cells of ``matrix`` whose sensor is in ``sensors`` and scene in ``scenes`` (None:
    all). ``UserError`` naming an unknown name (with the valid ones) or an empty selection."""
    sensor_names = list(dict.fromkeys(c.sensor for c in matrix))
    scene_names = list(dict.fromkeys(c.scene for c in matrix))
    chosen_sensors = _choose(sensors, sensor_names, "sensor")
    chosen_scenes = _choose(scenes, scene_names, "scene")
    cells = [c for c in matrix if c.sensor in chosen_sensors and c.scene in chosen_scenes]
    if not cells:
        where = {s: [c.scene for c in matrix if c.sensor == s] for s in chosen_sensors}
        raise UserError("no cell of the sensor test matrix has "
                        f"{' or '.join(chosen_sensors)} in {' or '.join(chosen_scenes)}; those "
                        "sensors are tested in: "
                        + "; ".join(f"{s}: {', '.join(k)}" for s, k in where.items()))
    return cells


def _name_id(name: str) -> int:
    """A stable number of a name (seeds must not depend on the catalogues' order)."""
    return zlib.crc32(name.encode())


def _layout_seed(seed: int, scene: str, pair: int) -> int:
    return int(np.random.SeedSequence([seed, _name_id(scene), pair]).generate_state(1)[0])


@functools.lru_cache(maxsize=2 * DEFAULT_PAIRS)
def _layout(kind: SceneKind, seed: int) -> SceneLayout:
    return kind.build(seed)


def local_cloud(world_points: np.ndarray, origins: np.ndarray, rng: np.random.Generator
                ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """A test cloud from world points ``(P, 3)`` and their sensor ``origins (P, 3)``, m ->
    ``(cloud (M, 6) float32 x y z nx ny nz, centre (3,) m, R (3, 3))``: ``clouds.assemble`` (30 m
    ball about the points' mean, 0.2 m voxels, normals), a random subset of at most
    ``TEST_POINTS`` points, then turned by the random yaw ``R``: ``p = R (x - centre)``."""
    cloud, centre = clouds.assemble(world_points, origins)
    return finish_cloud(cloud, centre, rng)


def finish_cloud(cloud: np.ndarray, centre: np.ndarray, rng: np.random.Generator
                 ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """``generate.unit_test``'s last steps on an assembled ``cloud (M, 6)``: subset, random yaw."""
    R = rotation_z(rng.uniform(0, 2 * np.pi))
    if len(cloud) > TEST_POINTS:
        cloud = cloud[np.sort(rng.choice(len(cloud), TEST_POINTS, replace=False))]
    out = np.c_[cloud[:, :3] @ R.T, cloud[:, 3:] @ R.T].astype(np.float32)
    return out, np.asarray(centre, np.float64), R


def pair_transform(c1: np.ndarray, R1: np.ndarray, c2: np.ndarray, R2: np.ndarray) -> np.ndarray:
    """``T (4, 4)`` mapping cloud 2 into cloud 1's frame, for frames ``p_i = R_i (x - c_i)``:
    ``p_1 = R_1 R_2^T p_2 + R_1 (c_2 - c_1)``."""
    return make_transform(R1 @ R2.T, R1 @ (c2 - c1))


def overlap_share(cloud1: np.ndarray, cloud2: np.ndarray, T_2to1: np.ndarray,
                  distance: float = OVERLAP_DISTANCE) -> float:
    """Share of ``cloud2 (N2, >=3)``'s points within ``distance`` m of ``cloud1 (N1, >=3)``
    once mapped by ``T_2to1 (4, 4)``."""
    p = np.asarray(cloud2[:, :3], np.float64) @ T_2to1[:3, :3].T + T_2to1[:3, 3]
    d, _ = cKDTree(np.asarray(cloud1[:, :3], np.float64)).query(p, distance_upper_bound=distance)
    return float(np.isfinite(d).mean())


def _scan_pair(cell: Cell, kind: SceneKind, seed: int, pair: int) -> tuple[list, dict]:
    """Pair ``pair``'s two clouds ``[(cloud (M, 6) float32, centre (3,) m, R (3, 3))] * 2``
    (frames ``p = R (x - centre)`` in the scene's world) and its record."""
    sensor = cell.make_sensor()
    scene_id, sensor_id = _name_id(cell.scene), _name_id(cell.sensor)
    lseed = _layout_seed(seed, cell.scene, pair)
    platform_id = _name_id(cell.platform.name)
    for attempt in range(POSE_ATTEMPTS):
        prng = np.random.default_rng([seed, scene_id, pair, platform_id, attempt])
        spacing = float(prng.uniform(*cell.platform.baselines))
        if isinstance(sensor, PushBroom):
            out = _push_broom_pair(sensor, kind, lseed, prng, spacing, seed, scene_id, sensor_id,
                                   pair)
        else:
            out = _single_scan_pair(sensor, cell.platform, kind, lseed, prng, spacing, seed,
                                    scene_id, sensor_id, pair)
        if out is None:
            continue
        clouds_, extra = out
        (c1, o1, R1), (c2, o2, R2) = clouds_
        overlap = overlap_share(c1, c2, pair_transform(o1, R1, o2, R2))
        if overlap >= MIN_OVERLAP:
            origins = extra.pop("origins", None)
            for k, (scan, (_, centre, R)) in enumerate(zip(extra["scans"], clouds_)):
                scan["centre_m"] = [round(float(x), 4) for x in centre]
                scan["yaw_deg"] = round(float(np.degrees(np.arctan2(R[1, 0], R[0, 0]))), 4)
                if origins is not None:
                    # where the sensor stood, in the stored cloud's frame (free-space checks)
                    scan["sensor_m"] = [round(float(x), 4) for x in R @ (origins[k] - centre)]
            record = {"pair": pair, "layout_seed": lseed, "attempt": attempt,
                      "spacing_m": round(spacing, 4), "overlap": round(overlap, 4),
                      "centre_distance_m": round(float(np.linalg.norm(clouds_[1][1]
                                                                       - clouds_[0][1])), 4),
                      **extra}
            return clouds_, record
    raise DatasetError(f"{cell.name}: pair {pair} found no poses where both scans hold "
                       f"{MIN_CLOUD_POINTS} points and overlap by {MIN_OVERLAP:.0%} in "
                       f"{POSE_ATTEMPTS} attempts")


def mount_heights(platform: Platform, facts: Mapping[str, float]) -> tuple[float, float]:
    """The platform's height range (m), its top lowered to :data:`CEILING_CLEARANCE` below what
    hangs lowest from the ceiling of a layout with ``facts["ceiling_z"]`` (and
    ``"ceiling_band"``); never below the range's bottom."""
    low, high = platform.heights
    if "ceiling_z" in facts:
        room = facts["ceiling_z"] - facts.get("ceiling_band", 0.0) - CEILING_CLEARANCE
        high = max(low, min(high, room))
    return float(low), float(high)


def _single_scan_pair(sensor, platform: Platform, kind: SceneKind, lseed: int,
                      prng: np.random.Generator, spacing: float, seed: int, scene_id: int,
                      sensor_id: int, pair: int):
    layout = _layout(kind, lseed)
    try:
        poses = layout.poses(prng, 2, spacing)
    except ValueError as e:
        raise DatasetError(f"{kind.name} (layout seed {lseed}): {e}") from None
    out, mounts, origins = [], [], []
    for visit in range(2):
        vrng = np.random.default_rng([seed, scene_id, pair, 1 + visit])
        scene = scene_of(layout, layout.transients(vrng))
        srng = np.random.default_rng([seed, scene_id, pair, 1 + visit, sensor_id])
        mount = Mount.random(srng, mount_heights(platform, layout.facts), platform.max_tilt_deg)
        scan = cast_scan(remount(sensor, mount), scene, poses[visit], srng)
        if len(scan.points) < MIN_CLOUD_POINTS:
            return None
        world = scan.world_points()
        cloud, centre, R = local_cloud(world, np.broadcast_to(scan.origin, world.shape), srng)
        if len(cloud) < MIN_CLOUD_POINTS:
            return None
        out.append((cloud, centre, R))
        origins.append(scan.origin)
        mounts.append({"height_m": round(mount.height, 4), "pitch_deg": round(mount.pitch_deg, 3),
                       "roll_deg": round(mount.roll_deg, 3), "points": len(cloud)})
    extra = {"sensor_distance_m": round(float(np.linalg.norm(origins[1] - origins[0])), 4),
             "scans": mounts, "origins": origins}
    return out, extra


def _push_broom_pair(sensor: PushBroom, kind: SceneKind, lseed: int, prng: np.random.Generator,
                     spacing: float, seed: int, scene_id: int, sensor_id: int, pair: int):
    """Two drives of the street world of ``lseed`` (the world ``kind.build(lseed)`` wraps), each
    accumulating :data:`PUSH_BROOM_WINDOW` m of line scans, the second window ``spacing`` m
    further along the route."""
    if sensor != PushBroom():
        raise DatasetError("the push-broom test clouds are scanned by generate.scan_stream, "
                           "which uses the default sensors.PushBroom")
    if not hasattr(kind, "route_length"):
        raise DatasetError(f"{kind.name}: a push-broom sensor needs a drivable route (street)")
    world = build_world(lseed, kind.route_length, kind.margin)
    free = kind.route_length - PUSH_BROOM_WINDOW - spacing
    if free < 0:
        raise DatasetError(f"{kind.name}: a {kind.route_length:.0f} m route holds no "
                           f"{PUSH_BROOM_WINDOW:.0f} m windows {spacing:.1f} m apart")
    start = MARGIN + float(prng.uniform(0.0, free))
    out, points = [], []
    for visit in range(2):
        vrng = np.random.default_rng([seed, scene_id, pair, 1 + visit, sensor_id])
        a = start + spacing * visit
        stream = scan_stream(world, vrng, a - PUSH_BROOM_SLACK,
                             a + PUSH_BROOM_WINDOW + PUSH_BROOM_SLACK)
        try:
            cloud, centre = next(scan_windows(stream, [a], PUSH_BROOM_WINDOW))
        except DatasetError:
            return None
        cloud, centre, R = finish_cloud(cloud, centre, vrng)
        out.append((cloud, centre, R))
        points.append(len(cloud))
    return out, {"route_start_m": round(start, 4), "scans": [{"points": n} for n in points]}


def cell_settings(cell: Cell, kind: SceneKind, seed: int, pairs: int) -> dict:
    """What a cell's bytes depend on (JSON-normalised)."""
    cfg = {"version": VERSION, "seed": int(seed), "pairs": int(pairs), "cell": cell.to_dict(),
           "scene_kind": dataclasses.asdict(kind), "test_points": TEST_POINTS}
    return json.loads(json.dumps(cfg, sort_keys=True))


def cell_finished(cell_dir: str | os.PathLike, settings: dict) -> bool:
    """Whether ``cell_dir`` holds a finished cell of ``settings``; ``DatasetError`` when it holds
    another cell's files or something else."""
    cell_dir = Path(cell_dir)
    path = cell_dir / CELL_SETTINGS
    if path.is_file():
        try:
            old = json.loads(path.read_text())
        except ValueError:
            old = None
        if old != settings:
            raise DatasetError(f"{cell_dir} holds a sensor test cell made with other settings "
                               f"({path}); delete it or choose another output folder")
        return (cell_dir / MARKER).is_file()
    if cell_dir.is_dir() and any(cell_dir.iterdir()):
        raise DatasetError(f"{cell_dir} exists, is not empty and is not a sensor test cell; "
                           "choose another output folder")
    return False


def scan_pair(cell: Cell, seed: int, pair: int, scenes: Mapping[str, SceneKind] = SCENES
              ) -> tuple[np.ndarray, np.ndarray, np.ndarray, dict]:
    """Pair ``pair`` of ``cell`` in the set of ``seed``, in memory, as :func:`generate_cell`
    writes it: ``(cloud_a (M1, 6) float32, cloud_b (M2, 6) float32, T (4, 4) mapping cloud_b
    into cloud_a's frame, record)`` (clouds ``2 * pair`` and ``2 * pair + 1`` of the cell)."""
    (a, b), record = _scan_pair(cell, scenes[cell.scene], seed, pair)
    return a[0], b[0], pair_transform(a[1], a[2], b[1], b[2]), record


def generate_cell(out: str | os.PathLike, cell: Cell, seed: int, pairs: int = DEFAULT_PAIRS,
                  scenes: Mapping[str, SceneKind] = SCENES, bar=None) -> dict:
    """Write (or skip, when finished) the cell ``out/<sensor>/<scene>/``; returns its summary.

    Args:
      out: the output root. cell: the cell. seed: the seed of the whole set. pairs: pairs of the
        cell. scenes: the scene kinds (the catalogue; tests pass smaller ones). bar: a tqdm bar
        advanced once per pair, or None.
    """
    if pairs < 1:
        raise UserError(f"pairs must be >= 1, got {pairs}")
    kind = scenes[cell.scene]
    cell_dir = Path(out) / cell.sensor / cell.scene
    settings = cell_settings(cell, kind, seed, pairs)
    if cell_finished(cell_dir, settings):
        if bar is not None:
            bar.update(pairs)
        return {**json.loads((cell_dir / MARKER).read_text()), "skipped": True}
    t0 = time.time()
    layouts.write_text(str(cell_dir / CELL_SETTINGS), [json.dumps(settings, sort_keys=True)])
    test_dir = cell_dir / "test_models"
    records, gts = [], []
    for i in range(pairs):
        cloud_a, cloud_b, T, record = scan_pair(cell, seed, i, scenes)
        for k, cloud in enumerate((cloud_a, cloud_b)):
            write_bin(str(test_dir / f"{2 * i + k}.bin"), cloud)
        gts.append((2 * i, 2 * i + 1, T))
        records.append(record)
        if bar is not None:
            bar.update()
    layouts.write_text(str(cell_dir / CELL_RECORD),
                       [json.dumps({"cell": cell.to_dict(), "pairs": records}, indent=1)])
    layouts.write_groundtruths(str(test_dir / "groundtruths.txt"), gts)
    viewpoints = [(2 * i + k, s["sensor_m"]) for i, r in enumerate(records)
                  for k, s in enumerate(r["scans"]) if "sensor_m" in s]
    if viewpoints:
        layouts.write_text(str(test_dir / VIEWPOINTS),
                           [f"{idx} {x:.4f} {y:.4f} {z:.4f}" for idx, (x, y, z) in viewpoints])
    summary = {"cell": cell.name, "pairs": pairs, "clouds": 2 * pairs,
               "points_mean": round(float(np.mean([s["points"] for r in records
                                                   for s in r["scans"]])), 1),
               "seconds": round(time.time() - t0, 1)}
    layouts.write_text(str(cell_dir / MARKER), [json.dumps(summary, sort_keys=True)])
    return summary


def make_sensor_tests(out: str | os.PathLike, pairs: int = DEFAULT_PAIRS, seed: int = 0,
                      cells: Sequence[Cell] | None = None,
                      scenes: Mapping[str, SceneKind] = SCENES, progress: bool = True
                      ) -> list[dict]:
    """Every cell of ``cells`` (default :data:`SENSOR_TEST_MATRIX`) under ``out``, finished
    cells skipped; cells of one scene in a row (they share layouts). Returns the summaries."""
    cells = list(SENSOR_TEST_MATRIX if cells is None else cells)
    order = {k: i for i, k in enumerate(dict.fromkeys(c.scene for c in cells))}
    cells.sort(key=lambda c: order[c.scene])
    summaries = []
    with tqdm(total=pairs * len(cells), desc="sensor tests", unit="pair",
              disable=not progress) as bar:
        for cell in cells:
            bar.set_postfix_str(cell.name)
            summaries.append(generate_cell(out, cell, seed, pairs, scenes, bar))
    _layout.cache_clear()
    return summaries


def find_cells(root: str | os.PathLike) -> list[Path]:
    """Finished cells ``root/<sensor>/<scene>/`` (with ``COMPLETE``), in matrix order (others
    after, by name)."""
    root = Path(root)
    found = sorted(p.parent for p in root.glob(f"*/*/{MARKER}")
                   if (p.parent / CELL_SETTINGS).is_file())
    rank = {c.name: i for i, c in enumerate(SENSOR_TEST_MATRIX)}
    key = lambda p: (rank.get(f"{p.parent.name}/{p.name}", len(rank)), str(p))  # noqa: E731
    return sorted(found, key=key)
