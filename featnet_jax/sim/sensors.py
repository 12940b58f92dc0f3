"""Ray-cast Lidar sensors (Open3D ``RaycastingScene``).

- :class:`PushBroom`: 2D SICK LMS-151 style (270 deg field of view, 0.5 deg steps, 50 Hz, 50 m),
  mounted as on the Oxford RobotCar (1.76 m ahead of the vehicle origin, 1.0 m up, scan plane
  pitched ~83.5 deg from horizontal, across the direction of travel); the blind 90 deg sector
  faces the sky.
- :class:`Spinning`: 3D Velodyne HDL-64E style (64 beams from +2 to -24.9 deg, ~0.17 deg azimuth
  steps, 10 Hz, 120 m), 1.73 m up, as in KITTI.

Both model Gaussian range noise (~2 cm), missed returns at grazing incidence and long range, and
max range.

Every sensor follows the :class:`Sensor` protocol (beam pattern, range limits, noise and dropout,
mounting); :func:`cast_scan` ray-casts one scan of any of them. The catalogue of sensors (VLP-16,
HDL-32E, Ouster, Livox-style rosette, terrestrial scanner) is ``sim/sensor_models/``.
"""
from __future__ import annotations

import dataclasses
from typing import Protocol

import numpy as np
import open3d as o3d

MATERIALS = {"ground": 0, "structure": 1, "trunks": 2, "vegetation": 3, "transient": 4}
_ALBEDO = np.array([0.22, 0.5, 0.35, 0.4, 0.5])  # nominal reflectance per material


class Scene:
    """A ``RaycastingScene`` over named meshes ``{name: (vertices (V,3), triangles (T,3))}``."""

    def __init__(self, meshes: dict):
        self.scene = o3d.t.geometry.RaycastingScene()
        self.material = {}
        for name, (v, t) in meshes.items():
            if len(t) == 0:
                continue
            gid = self.scene.add_triangles(o3d.core.Tensor(np.ascontiguousarray(v, np.float32)),
                                           o3d.core.Tensor(np.ascontiguousarray(t, np.uint32)))
            self.material[int(gid)] = MATERIALS[name]

    def cast(self, origins: np.ndarray, dirs: np.ndarray):
        """Rays ``(N,3)`` -> ``(t_hit (N,), cos_incidence (N,), material (N,) int, -1 for none)``."""
        rays = np.ascontiguousarray(np.c_[origins, dirs], dtype=np.float32)
        out = self.scene.cast_rays(o3d.core.Tensor(rays))
        t = out["t_hit"].numpy()
        gid = out["geometry_ids"].numpy().astype(np.int64)
        nrm = out["primitive_normals"].numpy()
        cos = np.abs((nrm * dirs).sum(1))
        lut = np.full(max(self.material, default=0) + 2, -1)
        for g, m in self.material.items():
            lut[g] = m
        hit = np.isfinite(t)
        mat = np.where(hit, lut[np.where(hit, gid, len(lut) - 1)], -1)
        return t, cos, mat


#: Closest return of the street sensors, m.
MIN_RANGE = 0.3
#: Random loss of returns that would be detected, a share of the rays.
DROPOUT = 0.01
#: Mounting heights from a hand-held sensor to a roof rack, m, and the largest hand-held tilt, deg.
MOUNT_HEIGHTS = (1.2, 2.5)
MAX_TILT_DEG = 10.0


def detect_returns(rng: np.random.Generator, t: np.ndarray, cos: np.ndarray, mat: np.ndarray,
                   max_range: float, noise_std: float, remission_range: float,
                   min_range: float = MIN_RANGE, dropout: float = DROPOUT
                   ) -> tuple[np.ndarray, np.ndarray]:
    """Keep mask ``(N,)`` bool and noisy ranges ``(N,)`` m of rays with hit distances ``t (N,)`` m.

    Detection follows the returned power ``albedo * cos(incidence)^0.5 / r^2`` against the level of
    a 10 % target at ``remission_range`` (SICK LMS-151: 18 m at 10 % remission, 50 m max), with
    a soft threshold, so dark ground at grazing incidence and long range is often missed; plus
    the range limits ``(min_range, max_range)``, a random loss of ``dropout`` of the rays and
    Gaussian range noise ``noise_std`` m (twice as large on foliage).
    """
    hit = np.isfinite(t) & (t < max_range) & (t > min_range)
    tt = np.where(hit, t, 1.0)
    albedo = _ALBEDO[np.clip(mat, 0, None)]
    snr = albedo * np.sqrt(np.clip(cos, 1e-3, 1.0)) / tt ** 2 / (0.1 / remission_range ** 2)
    p_det = np.clip(np.log(snr) / 1.5 + 0.5, 0.0, 1.0) * (1.0 - dropout)
    keep = hit & (rng.random(len(t)) < p_det)
    std = np.where(mat == MATERIALS["vegetation"], 2.0 * noise_std, noise_std)
    r = t + rng.normal(0, 1, size=len(t)) * std
    return keep, r


def _rotation_x(angle: float) -> np.ndarray:
    c, s = np.cos(angle), np.sin(angle)
    return np.array([[1.0, 0.0, 0.0], [0.0, c, -s], [0.0, s, c]])


def _rotation_y(angle: float) -> np.ndarray:
    c, s = np.cos(angle), np.sin(angle)
    return np.array([[c, 0.0, s], [0.0, 1.0, 0.0], [-s, 0.0, c]])


@dataclasses.dataclass(frozen=True)
class Mount:
    """Where a sensor sits on its platform (vehicle, backpack, hand, tripod).

    Attributes:
      xyz: sensor origin in the platform frame (x forward, y left, z up), m; ``xyz[2]`` is the
        height (1.2 m hand-held to 2.5 m on a roof rack, :data:`MOUNT_HEIGHTS`).
      pitch_deg: tilt about the platform's y axis, deg; positive raises the sensor's x axis.
      roll_deg: tilt about the platform's x axis, deg; positive raises the sensor's y axis
        (left side up, right-handed about x).
    """
    xyz: tuple = (0.0, 0.0, 0.0)
    pitch_deg: float = 0.0
    roll_deg: float = 0.0

    @property
    def height(self) -> float:
        return float(self.xyz[2])

    def rotation(self) -> np.ndarray:
        """Sensor to platform rotation ``(3, 3)``: roll about x first, then pitch about y."""
        return _rotation_y(-np.radians(self.pitch_deg)) @ _rotation_x(np.radians(self.roll_deg))

    @staticmethod
    def random(rng: np.random.Generator, heights: tuple = MOUNT_HEIGHTS,
               max_tilt_deg: float = MAX_TILT_DEG) -> "Mount":
        """Height uniform in ``heights`` m, pitch and roll uniform in ``+-max_tilt_deg`` deg."""
        h = float(rng.uniform(*heights))
        pitch, roll = rng.uniform(-max_tilt_deg, max_tilt_deg, size=2)
        return Mount((0.0, 0.0, h), float(pitch), float(roll))


class Sensor(Protocol):
    """What every simulated Lidar gives (``sim/sensor_models/`` holds the catalogue).

    ``pattern(rng)`` is the ray directions of one scan or accumulation window ``(N, 3)`` unit
    vectors in the sensor frame (x forward, z up); ``returns`` turns ray-cast hits into detections
    (range limits ``min_range`` / ``max_range`` m, Gaussian ``noise_std`` m, random loss
    ``dropout``, weak returns lost, :func:`detect_returns`); ``mount`` places the sensor on its
    platform. Everything random is drawn from the ``rng`` passed in: same seed, same scan.
    """
    min_range: float
    max_range: float
    noise_std: float
    dropout: float

    @property
    def mount(self) -> Mount: ...

    def pattern(self, rng: np.random.Generator) -> np.ndarray: ...

    def returns(self, rng: np.random.Generator, t: np.ndarray, cos: np.ndarray, mat: np.ndarray
                ) -> tuple[np.ndarray, np.ndarray]: ...


@dataclasses.dataclass(frozen=True)
class Scan:
    """One scan of :func:`cast_scan`.

    Attributes:
      points: ``(M, 3)`` float64 returns in the sensor frame, m.
      origin: ``(3,)`` the sensor's position in the world, m.
      rotation: ``(3, 3)`` sensor to world rotation.
      cos: ``(M,)`` cosine of the incidence angle of each return.
      material: ``(M,)`` int, index into :data:`MATERIALS`.
    """
    points: np.ndarray
    origin: np.ndarray
    rotation: np.ndarray
    cos: np.ndarray
    material: np.ndarray

    def world_points(self) -> np.ndarray:
        """``(M, 3)`` float64 returns in the world frame, m."""
        return self.points @ self.rotation.T + self.origin


def cast_scan(sensor: Sensor, scene: Scene, pose: np.ndarray, rng: np.random.Generator) -> Scan:
    """One scan (``sensor.pattern(rng)``) of ``sensor`` mounted on a platform at ``pose (4, 4)``
    (platform to world), ray-cast in ``scene``; the sensor stands still during the scan."""
    d = sensor.pattern(rng)
    mount = sensor.mount
    R = pose[:3, :3] @ mount.rotation()
    org = pose[:3, 3] + pose[:3, :3] @ np.asarray(mount.xyz, dtype=np.float64)
    dirs = d @ R.T
    t, cos, mat = scene.cast(np.broadcast_to(org, dirs.shape), dirs)
    keep, r = sensor.returns(rng, t, cos, mat)
    return Scan(d[keep] * r[keep, None], org, R, cos[keep], mat[keep])


def remount(sensor, mount: Mount):
    """A copy of a sensor that sits on the platform's z axis (``mount_z``, ``mount_pitch_deg``,
    ``mount_roll_deg`` fields: :class:`Spinning` and the ``sim/sensor_models/`` classes) with
    ``mount``; ``ValueError`` for a horizontal offset or a sensor without those fields."""
    if not all(hasattr(sensor, f) for f in ("mount_z", "mount_pitch_deg", "mount_roll_deg")):
        raise ValueError(f"{type(sensor).__name__} has no mount_z / mount_pitch_deg / mount_roll_deg")
    if mount.xyz[0] != 0.0 or mount.xyz[1] != 0.0:
        raise ValueError(f"{type(sensor).__name__} sits on the platform's z axis, not at {mount.xyz}")
    return dataclasses.replace(sensor, mount_z=mount.height, mount_pitch_deg=mount.pitch_deg,
                               mount_roll_deg=mount.roll_deg)


class DetectsReturns:
    """:meth:`returns` (:func:`detect_returns`) from a sensor's fields ``max_range``, ``noise_std``,
    ``remission_range``, ``min_range`` and ``dropout`` (every sensor of the registry)."""

    def returns(self, rng: np.random.Generator, t: np.ndarray, cos: np.ndarray, mat: np.ndarray
                ) -> tuple[np.ndarray, np.ndarray]:
        return detect_returns(rng, t, cos, mat, self.max_range, self.noise_std, self.remission_range,
                              self.min_range, self.dropout)


class MastMounted(DetectsReturns):
    """A sensor on the platform's vertical axis (spinning, rosette, terrestrial): :attr:`mount`
    from its fields ``mount_z`` (metres), ``mount_pitch_deg`` and ``mount_roll_deg``."""

    @property
    def mount(self) -> Mount:
        return Mount((0.0, 0.0, self.mount_z), self.mount_pitch_deg, self.mount_roll_deg)


@dataclasses.dataclass(frozen=True)
class PushBroom(DetectsReturns):
    """SICK LMS-151 (datasheet: 270 deg field, 0.5 deg steps at 50 Hz, 18 m at 10 % remission,
    50 m max) as on the Oxford RobotCar; its scan plane is the sensor's y-z plane (ray 0 down),
    mounted pitched by ``pitch_deg`` from horizontal (:attr:`mount`)."""
    fov_deg: float = 270.0
    step_deg: float = 0.5
    rate_hz: float = 50.0
    max_range: float = 50.0
    mount_xyz: tuple = (1.76, 0.0, 1.0)
    pitch_deg: float = 83.5
    noise_std: float = 0.02
    min_range: float = MIN_RANGE
    remission_range: float = 18.0
    dropout: float = DROPOUT

    @property
    def mount(self) -> Mount:
        return Mount(tuple(self.mount_xyz), 90.0 - self.pitch_deg, 0.0)

    def pattern(self, rng: np.random.Generator | None = None) -> np.ndarray:
        """One line ``(541, 3)`` in the sensor frame (y-z plane, from -135 deg right of down)."""
        th = np.radians(np.arange(-self.fov_deg / 2, self.fov_deg / 2 + 1e-6, self.step_deg))
        return np.c_[np.zeros_like(th), np.sin(th), -np.cos(th)]

    def beam_dirs(self) -> np.ndarray:
        """Beam directions ``(541, 3)`` in the vehicle frame."""
        half = self.fov_deg / 2
        th = np.radians(np.arange(-half, half + 1e-6, self.step_deg))
        tilt = np.radians(90.0 - self.pitch_deg)
        down = np.array([np.sin(tilt), 0.0, -np.cos(tilt)])
        left = np.array([0.0, 1.0, 0.0])
        return np.cos(th)[:, None] * down + np.sin(th)[:, None] * left

    def scan(self, scene: Scene, poses: np.ndarray, speeds: np.ndarray, rng: np.random.Generator):
        """Line scans from vehicle ``poses (n,4,4)``.

        Returns world ``points (M,3)``, sensor ``origins (M,3)`` and the line index ``(M,)`` of
        each return (float64).
        """
        d = self.beam_dirs()
        nb = len(d)
        R = poses[:, :3, :3]
        mount = np.asarray(self.mount_xyz)
        org = poses[:, :3, 3] + R @ mount
        # motion during the sweep (1/rate s for 360 deg, 270 deg used)
        frac = np.arange(nb) / nb * (self.fov_deg / 360.0) / self.rate_hz
        fwd = R[:, :, 0] * speeds[:, None]
        origins = org[:, None, :] + fwd[:, None, :] * frac[None, :, None]
        dirs = np.einsum("nij,bj->nbi", R, d)
        origins = origins.reshape(-1, 3)
        dirs = dirs.reshape(-1, 3)
        t, cos, mat = scene.cast(origins, dirs)
        keep, r = self.returns(rng, t, cos, mat)
        line = np.repeat(np.arange(len(poses)), nb)
        pts = origins[keep] + dirs[keep] * r[keep, None]
        return pts, origins[keep], line[keep]


@dataclasses.dataclass(frozen=True)
class Spinning(MastMounted):
    """A spinning multi-beam Lidar: ``n_beams`` elevations evenly spaced from ``elev_max_deg`` to
    ``elev_min_deg``, one revolution in ``az_step_deg`` steps; the defaults are the HDL-64E as in
    KITTI (64 beams, +2 to -24.9 deg, 0.1728 deg at 10 Hz, 120 m, 50 m at 10 % remission, 1.73 m
    up). ``sim/sensor_models/spinning.py`` has the other models."""
    n_beams: int = 64
    elev_max_deg: float = 2.0
    elev_min_deg: float = -24.9
    az_step_deg: float = 0.1728
    max_range: float = 120.0
    mount_z: float = 1.73
    noise_std: float = 0.02
    min_range: float = MIN_RANGE
    remission_range: float = 50.0
    dropout: float = DROPOUT
    rate_hz: float = 10.0
    mount_pitch_deg: float = 0.0
    mount_roll_deg: float = 0.0

    def beam_dirs(self) -> np.ndarray:
        """One revolution ``(n_beams * columns, 3)``, beam-major, sensor frame."""
        el = np.radians(np.linspace(self.elev_max_deg, self.elev_min_deg, self.n_beams))
        az = np.radians(np.arange(0, 360, self.az_step_deg))
        ee, aa = np.meshgrid(el, az, indexing="ij")
        return np.stack([np.cos(ee) * np.cos(aa), np.cos(ee) * np.sin(aa), np.sin(ee)], -1).reshape(-1, 3)

    def pattern(self, rng: np.random.Generator | None = None) -> np.ndarray:
        """:meth:`beam_dirs` (the pattern repeats every revolution: ``rng`` is not used)."""
        return self.beam_dirs()

    def scan(self, scene: Scene, pose: np.ndarray, rng: np.random.Generator):
        """One revolution at vehicle ``pose (4,4)`` -> ``(points (M,3) sensor frame, reflectance (M,))``."""
        s = cast_scan(self, scene, pose, rng)
        refl = np.clip(_ALBEDO[np.clip(s.material, 0, None)] * (0.4 + 0.6 * s.cos)
                       + rng.normal(0, 0.05, size=len(s.points)), 0, 1)
        return s.points.astype(np.float32), refl.astype(np.float32)
