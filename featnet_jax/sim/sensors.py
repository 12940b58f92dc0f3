"""Ray-cast Lidar sensors (Open3D ``RaycastingScene``).

- :class:`PushBroom`: 2D SICK LMS-151 style (270 deg field of view, 0.5 deg steps, 50 Hz, 50 m),
  mounted as on the Oxford RobotCar (1.76 m ahead of the vehicle origin, 1.0 m up, scan plane
  pitched ~83.5 deg from horizontal, across the direction of travel); the blind 90 deg sector
  faces the sky.
- :class:`Spinning`: 3D Velodyne HDL-64E style (64 beams from +2 to -24.9 deg, ~0.17 deg azimuth
  steps, 10 Hz, 120 m), 1.73 m up, as in KITTI.

Both model Gaussian range noise (~2 cm), missed returns at grazing incidence and long range, and
max range.
"""
from __future__ import annotations

import dataclasses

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


def _returns(rng, t, cos, mat, max_range, noise_std, remission_range=18.0):
    """Keep mask and noisy ranges.

    Detection follows the returned power ``albedo * cos(incidence)^0.5 / r^2`` against the level of
    a 10 % target at ``remission_range`` (SICK LMS-151: 18 m at 10 % remission, 50 m max), with
    a soft threshold, so dark ground at grazing incidence and long range is often missed; plus
    ``max_range``, a 1 % random loss and Gaussian range noise (twice as large on foliage).
    """
    hit = np.isfinite(t) & (t < max_range) & (t > 0.3)
    tt = np.where(hit, t, 1.0)
    albedo = _ALBEDO[np.clip(mat, 0, None)]
    snr = albedo * np.sqrt(np.clip(cos, 1e-3, 1.0)) / tt ** 2 / (0.1 / remission_range ** 2)
    p_det = np.clip(np.log(snr) / 1.5 + 0.5, 0.0, 1.0) * 0.99
    keep = hit & (rng.random(len(t)) < p_det)
    std = np.where(mat == MATERIALS["vegetation"], 2.0 * noise_std, noise_std)
    r = t + rng.normal(0, 1, size=len(t)) * std
    return keep, r


@dataclasses.dataclass(frozen=True)
class PushBroom:
    fov_deg: float = 270.0
    step_deg: float = 0.5
    rate_hz: float = 50.0
    max_range: float = 50.0
    mount_xyz: tuple = (1.76, 0.0, 1.0)
    pitch_deg: float = 83.5
    noise_std: float = 0.02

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
        keep, r = _returns(rng, t, cos, mat, self.max_range, self.noise_std)
        line = np.repeat(np.arange(len(poses)), nb)
        pts = origins[keep] + dirs[keep] * r[keep, None]
        return pts, origins[keep], line[keep]


@dataclasses.dataclass(frozen=True)
class Spinning:
    n_beams: int = 64
    elev_max_deg: float = 2.0
    elev_min_deg: float = -24.9
    az_step_deg: float = 0.1728
    max_range: float = 120.0
    mount_z: float = 1.73
    noise_std: float = 0.02

    def beam_dirs(self) -> np.ndarray:
        el = np.radians(np.linspace(self.elev_max_deg, self.elev_min_deg, self.n_beams))
        az = np.radians(np.arange(0, 360, self.az_step_deg))
        ee, aa = np.meshgrid(el, az, indexing="ij")
        return np.stack([np.cos(ee) * np.cos(aa), np.cos(ee) * np.sin(aa), np.sin(ee)], -1).reshape(-1, 3)

    def scan(self, scene: Scene, pose: np.ndarray, rng: np.random.Generator):
        """One revolution at vehicle ``pose (4,4)`` -> ``(points (M,3) sensor frame, reflectance (M,))``."""
        d = self.beam_dirs()
        R = pose[:3, :3]
        org = pose[:3, 3] + R @ np.array([0.0, 0.0, self.mount_z])
        dirs = d @ R.T
        t, cos, mat = scene.cast(np.broadcast_to(org, dirs.shape), dirs)
        keep, r = _returns(rng, t, cos, mat, self.max_range, self.noise_std, remission_range=50.0)
        pts = d[keep] * r[keep, None]
        refl = np.clip(_ALBEDO[np.clip(mat[keep], 0, None)] * (0.4 + 0.6 * cos[keep])
                       + rng.normal(0, 0.05, size=int(keep.sum())), 0, 1)
        return pts.astype(np.float32), refl.astype(np.float32)
