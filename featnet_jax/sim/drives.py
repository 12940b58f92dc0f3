"""Simulated drives with loops (issue 29): a route that revisits places, a sensor on a platform,
one scan every ``spacing_m`` metres of travel, written in the KITTI odometry layout with the
ground truth, a drifting odometry and noisy GPS, for loop-closure and SLAM experiments.

A drive (:class:`DrivePreset`, registry :data:`DRIVES`) is a scene of the catalogue
(``sim/scenes/``), a sensor of ``sim/sensor_models/`` carried by a :class:`Carrier` (vehicle or
walker: speed, mount, heading and lateral wander) along the scene's path in a sequence of
:class:`Leg` s (forward or back, each with its visit's transients: parked cars, people):

- ``hdl64e_street`` / ``vlp16_street``: a car drives the street, U-turns and drives it back on
  the other side of the road (revisits ~180 deg apart), then on a second day (other parked cars)
  forward again; each pass keeps its own lane offset, right of the direction of travel.
- ``os0_128_campus``: a hand-held OS0-128 walks the closed loop of the campus square twice (the
  second lap with its own people and offset).
- ``os0_128_hall``: a hand-held OS0-128 walks the indoor hall's aisles there and back.

:func:`make_drive` is cheap (the layout, the poses, odometry and GPS, no ray casting): the scans
are cast lazily, one at a time (:meth:`Drive.scan`, :meth:`Drive.iter_scans`), so that a drive
of ~200 HDL-64E scans (~120k points each) never sits in memory; :func:`write_drive` writes them.

Frames: the ground truth ``Drive.poses (N, 4, 4)`` maps each scan's sensor frame to the world of
the drive, which is the first scan's sensor frame (KITTI's convention: pose 0 is the identity);
``Drive.world_poses`` are the same poses in the scene's frame (z up, gravity-aligned). The
odometry (:func:`drift_odometry`) composes the true relative motions with a drawn scale error,
a slow yaw drift and per-step noise; GPS (:func:`gps_fixes`) is the sensor position with a
receiver-like wandering bias and white noise, in the drive's world.

Seeds: ``make_drive(preset, seed)`` is deterministic by ``(preset, seed)``; presets on the same
scene with the same carrier and legs (``hdl64e_street`` and ``vlp16_street``) share the layout,
route, odometry and GPS of a seed, only the scans differ. Seeds 0-99 are for tests
(:data:`TEST_SEED`), 100 and up for reported figures (:data:`FIGURE_SEEDS`).

Output of :func:`write_drive` (KITTI odometry style)::

    OUT/velodyne/000000.bin  float32 x y z reflectance (in [0, 1]), sensor frame, m
    OUT/poses.txt            ground truth, 12 numbers a line (row-major 3x4), sensor -> world
    OUT/odometry.txt         the drifting odometry, same format
    OUT/gps.csv              header ``timestamp,x,y,z``, one noisy fix per scan (m, world)
    OUT/times.txt            one timestamp (s) a line
    OUT/drive.json           preset, seed, settings, per-scan pass, scans, route length, the
                             revisits [i, j] (j < i, :func:`true_revisits`), final drift
    OUT/.drive_settings.json written first: what the bytes depend on
    OUT/COMPLETE             written last (a summary)

A rerun with the same settings skips a finished drive and resumes an interrupted one (scans
already written are kept); other settings in the same folder are refused (``DatasetError``).
"""
from __future__ import annotations

import dataclasses
import functools
import json
import os
import zlib
from pathlib import Path
from typing import Iterator

import numpy as np
from scipy.spatial import cKDTree
from tqdm import tqdm

from featnet_jax.errors import DatasetError, UserError
from featnet_jax.geometry import make_transform, rre_deg
from featnet_jax.io import write_bin
from featnet_jax.sim import layouts
from featnet_jax.sim.completion import MARKER
from featnet_jax.sim.scenes import SCENES, SceneLayout, scene_of
from featnet_jax.sim.scenes.base import LATERAL_JITTER, TANGENT_WINDOW, YAW_JITTER_DEG, arclength
from featnet_jax.sim.sensor_models import SENSORS
from featnet_jax.sim.sensor_tests import HAND_HELD, VEHICLE, Platform, mount_heights
from featnet_jax.sim.sensors import Mount, Scene, Spinning, remount

#: Bumped when a change alters the bytes written for the same settings.
VERSION = 1
#: The seed of tests (seeds 0-99 are for tests) and the seeds of reported figures (100 and up).
TEST_SEED = 0
FIGURE_SEEDS = (101, 102, 103)
#: Revisits: scans whose sensors are closer than this, m, ...
REVISIT_RADIUS_M = 10.0
#: ... and at least this far apart in time, s (consecutive scans of a pass, and the scans either
#: side of a U-turn, are never revisits; the two ends of a lap are).
MIN_GAP_S = 30.0
#: Pause of a U-turn or turning round on foot, s, and between the two days of a drive, s.
TURN_S = 20.0
WALKER_TURN_S = 5.0
DAY_S = 24 * 3600.0
#: A vehicle keeps a lane offset right of its direction of travel, this share of the path's
#: half width (``SceneLayout.half_width``) from the centre line.
LANE_SHARE = (0.3, 0.9)
#: Lateral wander about a pass's offset: a sine of wavelength in this range, m.
WANDER_WAVELENGTH_M = (40.0, 100.0)
#: A vehicle's body follows the ground: pitch over half a wheelbase, roll over half a track, m.
HALF_WHEELBASE_M = 1.35
HALF_TRACK_M = 0.8
#: The settings of a drive folder, written first.
SETTINGS_FILE = ".drive_settings.json"
#: Names of the files of a drive folder.
SCAN_DIR = "velodyne"
POSES_FILE = "poses.txt"
ODOMETRY_FILE = "odometry.txt"
GPS_FILE = "gps.csv"
TIMES_FILE = "times.txt"
RECORD_FILE = "drive.json"
#: Bytes per point of a scan file (float32 x y z reflectance).
POINT_BYTES = 16
#: Streams of the drive's generators (``default_rng([seed, scene id, carrier id, STREAM])``).
ROUTE_STREAM, ODOMETRY_STREAM, GPS_STREAM, VISIT_STREAM, SCAN_STREAM = 1, 2, 3, 4, 5


@dataclasses.dataclass(frozen=True)
class Carrier:
    """How the sensor is carried along the path.

    Attributes:
      name: ``vehicle`` or ``hand_held``.
      platform: the sensor test platform (``sensor_tests``): its ``heights`` range, m, below
        the layout's ceiling (``sensor_tests.mount_heights``).
      speed_m_s: mean speed, m/s; a pass's speed is drawn within ``+-speed_spread`` of it (share).
      yaw_jitter_deg: heading noise about the direction of travel per scan, deg (sigma).
      wander_m: amplitude of the slow lateral wander about a pass's offset, m.
      keep_right: a pass's offset is right of its direction of travel (:data:`LANE_SHARE`); else
        uniform across the path's width.
      follow_terrain: the body pitches and rolls with the ground (a car); else it stays level.
      lean_deg: a pass's mean pitch and roll of the sensor, uniform in ``+-lean_deg`` deg.
      wobble_deg: per-scan pitch and roll about the lean, deg (sigma), hand-held wobble.
      max_tilt_deg: pitch and roll are clipped to ``+-max_tilt_deg`` deg.
      height_wobble_m: per-scan height noise about a pass's height, m (sigma).
      turn_s: pause when the route turns round, s.
    """
    name: str
    platform: Platform
    speed_m_s: float
    speed_spread: float
    yaw_jitter_deg: float
    wander_m: float
    keep_right: bool
    follow_terrain: bool
    lean_deg: float = 0.0
    wobble_deg: float = 0.0
    max_tilt_deg: float = 0.0
    height_wobble_m: float = 0.0
    turn_s: float = TURN_S


#: A car with a roof-rack Lidar (level mount, one height for the drive), ~8 m/s.
CAR = Carrier("vehicle", VEHICLE, speed_m_s=8.0, speed_spread=0.15, yaw_jitter_deg=0.5,
              wander_m=0.3, keep_right=True, follow_terrain=True)
#: A walker with a hand-held Lidar, ~1.3 m/s: leaning up to 2 deg per pass, wobbling 1 deg per
#: scan, never more than 4 deg; 2 cm of height wobble.
WALKER = Carrier("hand_held", HAND_HELD, speed_m_s=1.3, speed_spread=0.1,
                 yaw_jitter_deg=YAW_JITTER_DEG, wander_m=0.2, keep_right=False,
                 follow_terrain=False, lean_deg=2.0, wobble_deg=1.0, max_tilt_deg=4.0,
                 height_wobble_m=0.02, turn_s=WALKER_TURN_S)


@dataclasses.dataclass(frozen=True)
class Leg:
    """One pass along the scene's whole path.

    Attributes:
      reverse: walk / drive the path from its end to its start.
      visit: index of the transients seen (legs with the same visit see the same parked cars
        and people; a new day is a new visit).
      pause_s: time between the previous leg's last scan and this leg's first beyond the travel
        between them, s (a U-turn, a day); ignored for the first leg.
    """
    reverse: bool = False
    visit: int = 0
    pause_s: float = 0.0


@dataclasses.dataclass(frozen=True)
class OdometryNoise:
    """Errors of the odometry (:func:`drift_odometry`), drawn per drive.

    Attributes:
      scale_pct: the scale error's size, uniform in this range, % of distance, random sign.
      yaw_bias_deg_per_100m: the yaw drift's size, uniform in this range, deg per 100 m of
        travel, random sign.
      yaw_bias_walk: random walk of that yaw drift, deg per 100 m, per sqrt(100 m) of travel.
      step_m: per-step translation noise, m (sigma, per axis).
      step_yaw_deg: per-step yaw noise, deg (sigma); step_tilt_deg: per-step pitch and roll
        noise, deg (sigma).
    """
    scale_pct: tuple = (0.2, 0.6)
    yaw_bias_deg_per_100m: tuple = (0.6, 1.2)
    yaw_bias_walk: float = 0.1
    step_m: float = 0.02
    step_yaw_deg: float = 0.05
    step_tilt_deg: float = 0.02


@dataclasses.dataclass(frozen=True)
class GpsNoise:
    """Errors of the GPS fixes (:func:`gps_fixes`): a first-order Gauss-Markov bias per axis
    (a slowly wandering receiver error) plus white noise.

    Attributes:
      horizontal_m / vertical_m: the bias's sigma per horizontal axis (1.1 m: ~1.5 m horizontal
        RMS) and vertically, m.
      correlation_s: the bias's correlation time, s.
      white_horizontal_m / white_vertical_m: white noise per horizontal axis and vertically, m.
    """
    horizontal_m: float = 1.1
    vertical_m: float = 2.5
    correlation_s: float = 45.0
    white_horizontal_m: float = 0.3
    white_vertical_m: float = 0.6


@dataclasses.dataclass(frozen=True)
class DrivePreset:
    """A drive.

    Attributes:
      name: the name in :data:`DRIVES`.
      sensor: name in ``SENSORS`` (a spinning sensor); scene: name in ``SCENES``.
      carrier: the :class:`Carrier`; legs: the passes, in order (:class:`Leg`).
      spacing_m: travel between scans, m.
      odometry / gps: the error models.
    """
    name: str
    sensor: str
    scene: str
    carrier: Carrier
    legs: tuple
    spacing_m: float
    odometry: OdometryNoise = OdometryNoise()
    gps: GpsNoise = GpsNoise()


#: There, back (U-turn, the same parked cars) and, the next day, there again.
THERE_BACK_AGAIN = (Leg(False, 0), Leg(True, 0, TURN_S), Leg(False, 1, DAY_S))
#: Two laps of a closed path, people moved in the second.
TWO_LAPS = (Leg(False, 0), Leg(False, 1))
#: There and back on foot.
THERE_BACK_ON_FOOT = (Leg(False, 0), Leg(True, 0, WALKER_TURN_S))
#: Odometry of a car's Lidar odometry (the default :class:`OdometryNoise`: a scan matcher's
#: scale error is small, its drift mostly yaw; 0.9-1.6 % of the street drives' 600 m at their
#: end, seeds 101-103) and of a hand-held Lidar-inertial unit (yaw drifts faster per metre
#: walked: 1.5-2.3 % at the end of the hall walks, less on the campus loop, whose yaw error
#: turns the loop about itself).
CAR_ODOMETRY = OdometryNoise()
WALKER_ODOMETRY = OdometryNoise(yaw_bias_deg_per_100m=(3.0, 6.0))
#: Travel between scans: a car, m; a walker, m.
CAR_SPACING_M = 3.0
WALKER_SPACING_M = 1.5
HALL_SPACING_M = 2.0
#: A car in a parking garage: slower, a scan every 1.5 m of its ~120 m aisles.
GARAGE_SPACING_M = 1.5

DRIVES: dict[str, DrivePreset] = {
    "hdl64e_street": DrivePreset("hdl64e_street", "hdl64e", "street", CAR, THERE_BACK_AGAIN,
                                 CAR_SPACING_M),
    "vlp16_street": DrivePreset("vlp16_street", "vlp16", "street", CAR, THERE_BACK_AGAIN,
                                CAR_SPACING_M),
    "os0_128_campus": DrivePreset("os0_128_campus", "os0_128", "campus_square", WALKER,
                                  TWO_LAPS, WALKER_SPACING_M, WALKER_ODOMETRY),
    "os0_128_hall": DrivePreset("os0_128_hall", "os0_128", "indoor_hall", WALKER,
                                THERE_BACK_ON_FOOT, HALL_SPACING_M, WALKER_ODOMETRY),
    # a user's drives for weak fine-tuning (issue 30): the cells where the shipped weights are
    # weakest on the per-sensor test sets (parking garages; the hand-held corridor)
    **{f"{sensor}_garage": DrivePreset(f"{sensor}_garage", sensor, "parking_garage", CAR,
                                       THERE_BACK_AGAIN, GARAGE_SPACING_M)
       for sensor in ("vlp16", "hdl32e", "os1_64")},
    "os0_128_corridor": DrivePreset("os0_128_corridor", "os0_128", "corridor", WALKER,
                                    THERE_BACK_ON_FOOT, WALKER_SPACING_M, WALKER_ODOMETRY),
}


# --------------------------------------------------------------------------- small helpers


def _name_id(name: str) -> int:
    """A stable number of a name (seeds must not depend on the catalogues' order)."""
    return zlib.crc32(name.encode())


def _rng(seed: int, preset: DrivePreset, stream: int, *more: int) -> np.random.Generator:
    return np.random.default_rng([seed, _name_id(preset.scene), _name_id(preset.carrier.name),
                                  stream, *more])


def layout_seed(seed: int, scene: str) -> int:
    """The layout seed of a drive of ``seed`` in ``scene`` (one layout per scene and seed)."""
    return int(np.random.SeedSequence([seed, _name_id(scene)]).generate_state(1)[0])


@functools.lru_cache(maxsize=2)
def _layout(scene: str, lseed: int) -> SceneLayout:
    return SCENES[scene].build(lseed)


def _rotation(yaw: np.ndarray, pitch: np.ndarray, roll: np.ndarray) -> np.ndarray:
    """``(N, 3, 3)`` ``Rz(yaw) Ry(pitch) Rx(roll)`` from angles ``(N,)`` rad (positive pitch:
    nose down, as ``trajectory``; positive roll: left side up)."""
    cy, sy, cp, sp, cr, sr = (f(a) for a in (yaw, pitch, roll) for f in (np.cos, np.sin))
    R = np.zeros((len(yaw), 3, 3))
    R[:, 0] = np.c_[cy * cp, cy * sp * sr - sy * cr, cy * sp * cr + sy * sr]
    R[:, 1] = np.c_[sy * cp, sy * sp * sr + cy * cr, sy * sp * cr - cy * sr]
    R[:, 2] = np.c_[-sp, cp * sr, cp * cr]
    return R


def invert(T: np.ndarray) -> np.ndarray:
    """Inverse of rigid transforms ``(..., 4, 4)``."""
    R = np.swapaxes(T[..., :3, :3], -1, -2)
    out = np.zeros_like(T)
    out[..., :3, :3] = R
    out[..., :3, 3] = -(R @ T[..., :3, 3:])[..., 0]
    out[..., 3, 3] = 1.0
    return out


def relative_to_first(poses: np.ndarray) -> np.ndarray:
    """``(N, 4, 4)`` poses expressed in the frame of the first: ``inv(P_0) P_i`` (the first
    exactly the identity)."""
    out = invert(poses[0]) @ poses
    out[0] = np.eye(4)
    return out


# --------------------------------------------------------------------------- route


def _interp(path: np.ndarray, s_path: np.ndarray, s: np.ndarray) -> np.ndarray:
    return np.c_[np.interp(s, s_path, path[:, 0]), np.interp(s, s_path, path[:, 1])]


def leg_poses(layout: SceneLayout, leg: Leg, carrier: Carrier, rng: np.random.Generator,
              spacing_m: float) -> np.ndarray:
    """``(n, 4, 4)`` float64 platform poses (platform -> scene world, m) of one pass along
    ``layout.path``, a scan every ``spacing_m`` m of path from a random start within the first
    spacing; the pass keeps an offset (:attr:`Carrier.keep_right`) with a slow wander, heads
    along its track (:attr:`Carrier.yaw_jitter_deg` noise) and stands on ``layout.ground``."""
    path, hw = layout.path, layout.half_width
    s_path = arclength(path)
    length = s_path[-1]
    s = rng.uniform(0.0, spacing_m) + spacing_m * np.arange(int(length // spacing_m) + 1)
    s = s[s <= length]
    u = length - s if leg.reverse else s               # position along the path, m
    direction = -1.0 if leg.reverse else 1.0
    if carrier.keep_right:   # right of travel: a negative offset along the path's left normal
        base = -direction * rng.uniform(*LANE_SHARE) * hw
    else:
        base = rng.uniform(-hw, hw)
    wavelength = rng.uniform(*WANDER_WAVELENGTH_M)
    phase = rng.uniform(0.0, 2 * np.pi)

    def offset(x: np.ndarray) -> np.ndarray:        # smooth lateral offset at path position x
        return np.clip(base + carrier.wander_m * np.sin(2 * np.pi * x / wavelength + phase),
                       -hw, hw)

    def track(x: np.ndarray) -> np.ndarray:         # the smooth track's xy at path position x
        x = np.clip(x, 0.0, length)
        a = _interp(path, s_path, np.minimum(x + TANGENT_WINDOW, length))
        b = _interp(path, s_path, np.maximum(x - TANGENT_WINDOW, 0.0))
        t = (a - b) / np.maximum(np.linalg.norm(a - b, axis=1, keepdims=True), 1e-9)
        return _interp(path, s_path, x) + offset(x)[:, None] * np.c_[-t[:, 1], t[:, 0]]

    ahead = track(u + direction * TANGENT_WINDOW) - track(u - direction * TANGENT_WINDOW)
    yaw = (np.arctan2(ahead[:, 1], ahead[:, 0])
           + np.radians(carrier.yaw_jitter_deg) * rng.normal(size=len(u)))
    lateral = np.clip(rng.normal(0.0, LATERAL_JITTER, size=len(u)), -hw, hw)
    fwd = np.c_[np.cos(yaw), np.sin(yaw)]
    left = np.c_[-fwd[:, 1], fwd[:, 0]]
    xy = track(u) + lateral[:, None] * left
    pitch = roll = np.zeros(len(u))
    if carrier.follow_terrain:
        h = layout.ground
        pitch = -np.arctan((h(xy + HALF_WHEELBASE_M * fwd) - h(xy - HALF_WHEELBASE_M * fwd))
                           / (2 * HALF_WHEELBASE_M))
        roll = np.arctan((h(xy + HALF_TRACK_M * left) - h(xy - HALF_TRACK_M * left))
                         / (2 * HALF_TRACK_M))
    poses = np.tile(np.eye(4), (len(u), 1, 1))
    poses[:, :3, :3] = _rotation(yaw, pitch, roll)
    poses[:, :2, 3] = xy
    poses[:, 2, 3] = layout.ground(xy)
    return poses


def leg_mounts(carrier: Carrier, heights: tuple, n: int, rng: np.random.Generator,
               fixed: Mount | None = None) -> list[Mount]:
    """``n`` sensor mounts of a pass: ``fixed`` for every scan when given (a vehicle's one
    mount), else a pass height uniform in ``heights`` m and lean (:attr:`Carrier.lean_deg`)
    with per-scan wobble (:attr:`Carrier.wobble_deg`, :attr:`Carrier.height_wobble_m`)."""
    if fixed is not None:
        return [fixed] * n
    h0 = rng.uniform(*heights)
    lean = rng.uniform(-carrier.lean_deg, carrier.lean_deg, size=2)
    h = np.clip(h0 + rng.normal(0.0, carrier.height_wobble_m, size=n), *heights)
    tilt = np.clip(lean + rng.normal(0.0, carrier.wobble_deg, size=(n, 2)),
                   -carrier.max_tilt_deg, carrier.max_tilt_deg)
    return [Mount((0.0, 0.0, float(z)), float(p), float(r)) for z, (p, r) in zip(h, tilt)]


def mount_transform(mount: Mount) -> np.ndarray:
    """``(4, 4)`` sensor -> platform transform of ``mount`` (as ``sensors.cast_scan``)."""
    return make_transform(mount.rotation(), np.asarray(mount.xyz, np.float64))


# --------------------------------------------------------------------------- errors


def drift_odometry(poses: np.ndarray, rng: np.random.Generator,
                   noise: OdometryNoise = OdometryNoise()) -> np.ndarray:
    """``(N, 4, 4)`` float64 odometry from the true ``poses (N, 4, 4)`` (sensor -> world, m):
    each true relative motion ``inv(P_{i-1}) P_i`` has its translation scaled by ``1 + scale``
    (one drawn scale error) plus noise and its rotation turned about the sensor's z by the yaw
    drift times the step's length plus noise (and tilted by noise); composed from the identity.
    """
    n = len(poses)
    sign = rng.choice([-1.0, 1.0], size=2)
    scale = 1.0 + sign[0] * rng.uniform(*noise.scale_pct) / 100.0
    bias = sign[1] * rng.uniform(*noise.yaw_bias_deg_per_100m)      # deg per 100 m
    rel = invert(poses[:-1]) @ poses[1:]
    step = np.linalg.norm(rel[:, :3, 3], axis=1) / 100.0             # 100 m units
    walk = np.cumsum(rng.normal(0.0, 1.0, size=n - 1) * noise.yaw_bias_walk * np.sqrt(step))
    yaw = np.radians((bias + walk) * step + rng.normal(0.0, noise.step_yaw_deg, size=n - 1))
    tilt = np.radians(rng.normal(0.0, noise.step_tilt_deg, size=(n - 1, 2)))
    err = np.tile(np.eye(4), (n - 1, 1, 1))
    err[:, :3, :3] = _rotation(yaw, tilt[:, 0], tilt[:, 1])
    moved = rel.copy()
    moved[:, :3, 3] = scale * rel[:, :3, 3] + rng.normal(0.0, noise.step_m, size=(n - 1, 3))
    moved = err @ moved
    out = np.empty_like(poses)
    out[0] = np.eye(4)
    for i in range(1, n):
        out[i] = out[i - 1] @ moved[i - 1]
    return out


def gps_noise(times: np.ndarray, rng: np.random.Generator, noise: GpsNoise = GpsNoise()
              ) -> np.ndarray:
    """``(N, 3)`` GPS errors, m (east, north, up) at ``times (N,)`` s (non-decreasing): a
    first-order Gauss-Markov bias per axis (stationary from the first fix) plus white noise."""
    sigma = np.array([noise.horizontal_m, noise.horizontal_m, noise.vertical_m])
    white = np.array([noise.white_horizontal_m, noise.white_horizontal_m, noise.white_vertical_m])
    phi = np.exp(-np.diff(np.asarray(times, np.float64)) / noise.correlation_s)
    z = rng.normal(size=(len(times), 3))
    bias = np.empty((len(times), 3))
    bias[0] = sigma * z[0]
    for i in range(1, len(times)):
        bias[i] = phi[i - 1] * bias[i - 1] + np.sqrt(1.0 - phi[i - 1] ** 2) * sigma * z[i]
    return bias + white * rng.normal(size=(len(times), 3))


def gps_fixes(world_poses: np.ndarray, times: np.ndarray, rng: np.random.Generator,
              noise: GpsNoise = GpsNoise()) -> np.ndarray:
    """``(N, 3)`` noisy sensor positions, m, in the frame of the first pose (the drive's world):
    :func:`gps_noise` is added in the scene's gravity-aligned frame of ``world_poses (N, 4, 4)``
    (sensor -> scene world)."""
    fixes = world_poses[:, :3, 3] + gps_noise(times, rng, noise)
    first = world_poses[0]
    return (fixes - first[:3, 3]) @ first[:3, :3]


def true_revisits(poses: np.ndarray, times: np.ndarray, radius: float = REVISIT_RADIUS_M,
                  min_gap_s: float = MIN_GAP_S) -> np.ndarray:
    """``(K, 2)`` int pairs ``[i, j]``, ``j < i``, sorted, of scans whose sensors (``poses
    (N, 4, 4)``) are closer than ``radius`` m and whose ``times (N,)`` s are at least
    ``min_gap_s`` apart: the other passes' scans and a lap's far end, never the neighbours
    within a pass nor the scans either side of a turn."""
    pos = np.asarray(poses)[:, :3, 3]
    pairs = cKDTree(pos).query_pairs(radius, output_type="ndarray")
    if len(pairs) == 0:
        return np.zeros((0, 2), np.int64)
    pairs = np.sort(pairs, axis=1)[:, ::-1]
    t = np.asarray(times, np.float64)
    pairs = pairs[np.abs(t[pairs[:, 0]] - t[pairs[:, 1]]) >= min_gap_s]
    return pairs[np.lexsort((pairs[:, 1], pairs[:, 0]))].astype(np.int64)


# --------------------------------------------------------------------------- the drive


@dataclasses.dataclass(frozen=True, eq=False)
class Drive:
    """One drive of :func:`make_drive`; the scans are cast on demand (:meth:`scan`).

    Attributes:
      name: the preset's name; seed: the drive's seed; preset: its :class:`DrivePreset`.
      spacing_m: travel between scans, m; max_scans: the cut (None: the whole route).
      poses: ``(N, 4, 4)`` float64 ground truth, sensor -> world (the first scan's sensor
        frame), m; ``poses[0]`` is the identity.
      odometry: ``(N, 4, 4)`` float64 drifting odometry, same frames (:func:`drift_odometry`).
      gps: ``(N, 3)`` float64 noisy sensor positions in the world, m (:func:`gps_fixes`).
      times: ``(N,)`` float64 timestamps, s from the first scan.
      passes: ``(N,)`` int, the leg of each scan; visits: ``(N,)`` int, its transients.
      world_poses: ``(N, 4, 4)`` float64 sensor -> scene world, m.
      platform_poses: ``(N, 4, 4)`` float64 platform -> scene world, m; mounts: per scan.
      layout: the scene layout the scans are cast in.
    """
    name: str
    seed: int
    preset: DrivePreset
    spacing_m: float
    max_scans: int | None
    poses: np.ndarray
    odometry: np.ndarray
    gps: np.ndarray
    times: np.ndarray
    passes: np.ndarray
    visits: np.ndarray
    world_poses: np.ndarray
    platform_poses: np.ndarray
    mounts: tuple
    layout: SceneLayout
    _scene: dict = dataclasses.field(default_factory=dict, repr=False)

    def __len__(self) -> int:
        return len(self.poses)

    @property
    def distance(self) -> np.ndarray:
        """``(N,)`` distance travelled by the sensor up to each scan, m (straight between
        scans)."""
        step = np.linalg.norm(np.diff(self.poses[:, :3, 3], axis=0), axis=1)
        return np.r_[0.0, np.cumsum(step)]

    @property
    def route_length(self) -> float:
        """Distance travelled from the first scan to the last, m."""
        return float(self.distance[-1])

    def revisits(self) -> np.ndarray:
        """``(K, 2)`` :func:`true_revisits` of the drive."""
        return true_revisits(self.poses, self.times)

    def drift(self) -> tuple[float, float]:
        """The odometry's final error: ``(translation m, rotation deg)``."""
        return (float(np.linalg.norm(self.odometry[-1, :3, 3] - self.poses[-1, :3, 3])),
                rre_deg(self.odometry[-1], self.poses[-1]))

    def settings(self) -> dict:
        """What the written bytes depend on (JSON-normalised)."""
        cfg = {"version": VERSION, "preset": dataclasses.asdict(self.preset),
               "seed": int(self.seed), "spacing_m": float(self.spacing_m),
               "max_scans": self.max_scans}
        return json.loads(json.dumps(cfg, sort_keys=True))

    def _scene_of(self, visit: int) -> Scene:
        """The ray-casting scene of ``visit`` (the last one kept)."""
        if visit not in self._scene:
            self._scene.clear()
            rng = _rng(self.seed, self.preset, VISIT_STREAM, visit)
            self._scene[visit] = scene_of(self.layout, self.layout.transients(rng))
        return self._scene[visit]

    def scan(self, i: int) -> np.ndarray:
        """Scan ``i``: ``(M, 4)`` float32 ``x y z`` (sensor frame, m) and reflectance in
        ``[0, 1]`` (material albedo and incidence, ``Spinning.scan``); deterministic by
        ``(preset, seed, i)``, whatever was cast before."""
        sensor = remount(SENSORS[self.preset.sensor], self.mounts[i])
        rng = _rng(self.seed, self.preset, SCAN_STREAM, i)
        points, reflectance = sensor.scan(self._scene_of(int(self.visits[i])),
                                          self.platform_poses[i], rng)
        return np.c_[points, reflectance].astype(np.float32)

    def iter_scans(self, start: int = 0) -> Iterator[np.ndarray]:
        """The scans from ``start`` on, in order (:meth:`scan`)."""
        for i in range(start, len(self)):
            yield self.scan(i)

    def summary(self) -> dict:
        """Scans, route length, revisits and final odometry drift."""
        m, deg = self.drift()
        return {"drive": self.name, "seed": self.seed, "scans": len(self),
                "route_length_m": round(self.route_length, 2),
                "revisits": int(len(self.revisits())),
                "final_drift_m": round(m, 3), "final_drift_deg": round(deg, 3),
                "final_drift_pct": round(100.0 * m / max(self.route_length, 1e-9), 3)}


def preset_of(preset: str | DrivePreset) -> DrivePreset:
    """The :class:`DrivePreset` of a name in :data:`DRIVES` (or a preset); ``UserError`` for
    an unknown name or a preset whose sensor or scene is not in the catalogues."""
    if isinstance(preset, str):
        if preset not in DRIVES:
            raise UserError(f"unknown drive {preset!r}; choose from {', '.join(DRIVES)}")
        preset = DRIVES[preset]
    if preset.scene not in SCENES:
        raise UserError(f"{preset.name}: unknown scene {preset.scene!r}; choose from "
                        f"{', '.join(SCENES)}")
    if not isinstance(SENSORS.get(preset.sensor), Spinning):
        spinning = [k for k, v in SENSORS.items() if isinstance(v, Spinning)]
        raise UserError(f"{preset.name}: sensor {preset.sensor!r} is not a spinning sensor of "
                        f"the catalogue; choose from {', '.join(spinning)}")
    if not preset.legs:
        raise UserError(f"{preset.name}: a drive needs at least one leg")
    return preset


def make_drive(preset: str | DrivePreset, seed: int, max_scans: int | None = None,
               spacing_m: float | None = None) -> Drive:
    """The drive of ``preset`` (a name in :data:`DRIVES`) and ``seed``: poses, odometry, GPS
    and times, its scans cast lazily (:meth:`Drive.scan`).

    Args:
      preset: the drive. seed: its seed (0-99 tests, 100+ figures).
      max_scans: keep the first ``max_scans`` scans (a prefix of the whole drive: the same
        poses, odometry, GPS and scans), or None.
      spacing_m: travel between scans, m (default the preset's); another spacing is another
        drive.

    Raises:
      UserError: an unknown preset, ``max_scans < 1`` or ``spacing_m <= 0``.
    """
    preset = preset_of(preset)
    spacing = float(preset.spacing_m if spacing_m is None else spacing_m)
    if not spacing > 0:
        raise UserError(f"spacing_m must be > 0, got {spacing_m}")
    if max_scans is not None and max_scans < 1:
        raise UserError(f"max_scans must be >= 1, got {max_scans}")
    layout = _layout(preset.scene, layout_seed(seed, preset.scene))
    carrier = preset.carrier
    heights = mount_heights(carrier.platform, layout.facts)
    rng = _rng(seed, preset, ROUTE_STREAM)
    fixed = None
    if not carrier.lean_deg and not carrier.wobble_deg and not carrier.height_wobble_m:
        fixed = Mount((0.0, 0.0, float(rng.uniform(*heights))), 0.0, 0.0)
    platform, mounts, passes, visits, times = [], [], [], [], []
    t_end, last = 0.0, None
    for k, leg in enumerate(preset.legs):
        poses = leg_poses(layout, leg, carrier, rng, spacing)
        leg_mount = leg_mounts(carrier, heights, len(poses), rng, fixed)
        speed = carrier.speed_m_s * (1.0 + rng.uniform(-carrier.speed_spread,
                                                        carrier.speed_spread))
        xyz = poses[:, :3, 3]
        step = np.linalg.norm(np.diff(xyz, axis=0), axis=1) / speed
        if last is None:
            start = 0.0
        else:
            start = t_end + leg.pause_s + float(np.linalg.norm(xyz[0] - last)) / speed
        t = start + np.r_[0.0, np.cumsum(step)]
        t_end, last = float(t[-1]), xyz[-1]
        platform.append(poses)
        mounts += leg_mount
        passes.append(np.full(len(poses), k))
        visits.append(np.full(len(poses), leg.visit))
        times.append(t)
    platform = np.concatenate(platform)
    world = platform @ np.stack([mount_transform(m) for m in mounts])
    times = np.concatenate(times)
    poses = relative_to_first(world)
    odometry = drift_odometry(poses, _rng(seed, preset, ODOMETRY_STREAM), preset.odometry)
    gps = gps_fixes(world, times, _rng(seed, preset, GPS_STREAM), preset.gps)
    n = len(poses) if max_scans is None else min(max_scans, len(poses))
    return Drive(preset.name, int(seed), preset, spacing, max_scans, poses[:n], odometry[:n],
                 gps[:n], times[:n], np.concatenate(passes)[:n], np.concatenate(visits)[:n],
                 world[:n], platform[:n], tuple(mounts[:n]), layout)


# --------------------------------------------------------------------------- writing


def kitti_lines(poses: np.ndarray) -> list[str]:
    """KITTI pose lines of ``poses (N, 4, 4)``: the 3x4 top rows, row-major, 12 numbers."""
    return [" ".join(f"{x:.9e}" for x in p[:3, :4].ravel()) for p in poses]


def read_kitti_poses(path: str | os.PathLike) -> np.ndarray:
    """``(N, 4, 4)`` float64 poses of a KITTI pose file (12 numbers a line); ``DatasetError``
    for a line of another length."""
    rows = []
    for lineno, line in enumerate(Path(path).read_text().splitlines(), 1):
        if not line.strip():
            continue
        vals = line.split()
        if len(vals) != 12:
            raise DatasetError(f"{path}:{lineno}: expected 12 numbers, got {len(vals)}")
        rows.append(np.r_[np.asarray(vals, np.float64), 0.0, 0.0, 0.0, 1.0].reshape(4, 4))
    return np.asarray(rows).reshape(-1, 4, 4)


def scan_path(out_dir: str | os.PathLike, i: int) -> Path:
    """``out_dir/velodyne/{i:06d}.bin``."""
    return Path(out_dir) / SCAN_DIR / f"{i:06d}.bin"


def _valid_scan(path: Path) -> bool:
    """A finished scan file (``write_bin`` is atomic): non-empty, whole points."""
    return path.is_file() and path.stat().st_size > 0 and path.stat().st_size % POINT_BYTES == 0


def drive_finished(out_dir: str | os.PathLike, settings: dict) -> bool:
    """Whether ``out_dir`` holds a finished drive of ``settings``; ``DatasetError`` when it
    holds another drive or something else (a fresh or interrupted one: False)."""
    out_dir = Path(out_dir)
    path = out_dir / SETTINGS_FILE
    if path.is_file():
        try:
            old = json.loads(path.read_text())
        except ValueError:
            old = None
        if old != settings:
            was = f"{old.get('preset', {}).get('name')}, seed {old.get('seed')}" \
                if isinstance(old, dict) else "unreadable settings"
            raise DatasetError(f"{out_dir} holds a drive made with other settings ({was}; "
                               f"{path}); delete it or choose another output folder")
        return (out_dir / MARKER).is_file()
    if out_dir.is_dir() and any(out_dir.iterdir()):
        raise DatasetError(f"{out_dir} exists, is not empty and is not a drive; choose another "
                           "output folder")
    return False


def _record(drive: Drive, points: list[int]) -> dict:
    m, deg = drive.drift()
    return {"preset": drive.name, "seed": drive.seed, "settings": drive.settings(),
            "scans": len(drive), "route_length_m": round(drive.route_length, 4),
            "passes": drive.passes.tolist(), "visits": drive.visits.tolist(),
            "points": points, "revisit_radius_m": REVISIT_RADIUS_M, "min_gap_s": MIN_GAP_S,
            "revisits": drive.revisits().tolist(),
            "final_drift": {"translation_m": round(m, 4), "rotation_deg": round(deg, 4),
                            "translation_pct": round(100.0 * m / max(drive.route_length, 1e-9),
                                                     4)}}


def _json_lines(record: dict) -> list[str]:
    """``record`` as JSON, one key a line (long lists stay on their line)."""
    items = [f" {json.dumps(k)}: {json.dumps(v, sort_keys=True)}" for k, v in record.items()]
    return ["{", ",\n".join(items), "}"]


def write_drive(out_dir: str | os.PathLike, drive: Drive, progress: bool = True) -> Path:
    """Write ``drive`` to ``out_dir`` (the module's layout) and return ``out_dir``; a finished
    drive of the same settings is skipped, an interrupted one resumed (valid scan files kept).
    ``DatasetError`` when ``out_dir`` holds another drive or other files."""
    out = Path(out_dir)
    settings = drive.settings()
    if drive_finished(out, settings):
        return out
    layouts.write_text(str(out / SETTINGS_FILE), [json.dumps(settings, sort_keys=True)])
    points = []
    with tqdm(total=len(drive), desc=f"{drive.name} seed {drive.seed}", unit="scan",
              disable=not progress) as bar:
        for i in range(len(drive)):
            path = scan_path(out, i)
            if not _valid_scan(path):
                write_bin(path, drive.scan(i))
            points.append(path.stat().st_size // POINT_BYTES)
            bar.update()
    layouts.write_text(str(out / POSES_FILE), kitti_lines(drive.poses))
    layouts.write_text(str(out / ODOMETRY_FILE), kitti_lines(drive.odometry))
    layouts.write_text(str(out / GPS_FILE), ["timestamp,x,y,z"] + [
        f"{t:.6f},{x:.4f},{y:.4f},{z:.4f}" for t, (x, y, z) in zip(drive.times, drive.gps)])
    layouts.write_text(str(out / TIMES_FILE), [f"{t:.6f}" for t in drive.times])
    layouts.write_text(str(out / RECORD_FILE), _json_lines(_record(drive, points)))
    layouts.write_text(str(out / MARKER), [json.dumps(drive.summary(), sort_keys=True)])
    return out
