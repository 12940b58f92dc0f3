"""Vehicle trajectories along a world's route: lane offset, speed profile, terrain-following pose."""
from __future__ import annotations

import dataclasses

import numpy as np

from featnet_jax.sim.world import World


@dataclasses.dataclass
class Drive:
    """Sampled vehicle poses of one traversal.

    ``times (n,)`` s; ``s (n,)`` distance along the route, m; ``poses (n, 4, 4)`` vehicle frame
    (x forward, y left, z up, origin on the road surface) -> world; ``speed (n,)`` m/s.
    """
    times: np.ndarray
    s: np.ndarray
    poses: np.ndarray
    speed: np.ndarray


def route_arclength(world: World) -> np.ndarray:
    """Cumulative arclength ``(n,)`` of the route samples, m."""
    xy = world.route.xy
    return np.r_[0, np.cumsum(np.linalg.norm(np.diff(xy, axis=0), axis=1))]


def _rot(yaw, pitch, roll):
    cy, sy, cp, sp, cr, sr = np.cos(yaw), np.sin(yaw), np.cos(pitch), np.sin(pitch), np.cos(roll), np.sin(roll)
    Rz = np.stack([np.stack([cy, -sy, 0 * cy], -1), np.stack([sy, cy, 0 * cy], -1),
                   np.stack([0 * cy, 0 * cy, 1 + 0 * cy], -1)], -2)
    Ry = np.stack([np.stack([cp, 0 * cp, sp], -1), np.stack([0 * cp, 1 + 0 * cp, 0 * cp], -1),
                   np.stack([-sp, 0 * cp, cp], -1)], -2)
    Rx = np.stack([np.stack([1 + 0 * cr, 0 * cr, 0 * cr], -1), np.stack([0 * cr, cr, -sr], -1),
                   np.stack([0 * cr, sr, cr], -1)], -2)
    return Rz @ Ry @ Rx


def make_drive(world: World, rng: np.random.Generator, s_start: float, s_end: float, rate_hz: float,
               speed_range=(4.0, 11.0), lane_offset: float | None = None) -> Drive:
    """Drive the route from ``s_start`` to ``s_end`` (m), sampled at ``rate_hz``.

    A traversal differs from the others by its lane offset (with slow drift), mean speed and
    speed fluctuation, and small body pitch/roll oscillations.
    """
    sarc = route_arclength(world)
    road = world.route
    hw = road.half_width
    off0 = rng.uniform(-(hw - 2.5), hw - 2.5) if lane_offset is None else lane_offset
    v0 = rng.uniform(*speed_range)
    ph = rng.uniform(0, 2 * np.pi, size=4)
    period = rng.uniform(20, 60, size=2)
    dt = 1.0 / rate_hz
    n_max = int((s_end - s_start) / (0.5 * speed_range[0]) * rate_hz) + 10
    t = np.arange(n_max) * dt
    v = np.clip(v0 * (1 + 0.25 * np.sin(2 * np.pi * t / period[0] + ph[0])), 1.5, None)
    s = s_start + np.r_[0, np.cumsum(v[:-1] * dt)]
    n = int(np.searchsorted(s, s_end))
    t, s, v = t[:n], s[:n], v[:n]
    off = np.clip(off0 + 0.4 * np.sin(2 * np.pi * s / (period[1] * 5) + ph[1]), -(hw - 2.0), hw - 2.0)
    cx = np.interp(s, sarc, road.xy[:, 0])
    cy = np.interp(s, sarc, road.xy[:, 1])
    lx = np.interp(s, sarc, road.left[:, 0])
    ly = np.interp(s, sarc, road.left[:, 1])
    xy = np.c_[cx + off * lx, cy + off * ly]
    d = np.gradient(xy, axis=0)
    yaw = np.unwrap(np.arctan2(d[:, 1], d[:, 0]))
    fwd = np.c_[np.cos(yaw), np.sin(yaw)]
    lft = np.c_[-fwd[:, 1], fwd[:, 0]]
    h = world.terrain.height
    z = h(xy)
    pitch = -np.arctan((h(xy + 1.5 * fwd) - h(xy - 1.5 * fwd)) / 3.0) + np.radians(0.3) * np.sin(t * 2.1 + ph[2])
    roll = np.arctan((h(xy + 0.8 * lft) - h(xy - 0.8 * lft)) / 1.6) + np.radians(0.3) * np.sin(t * 1.7 + ph[3])
    poses = np.tile(np.eye(4), (n, 1, 1))
    poses[:, :3, :3] = _rot(yaw, pitch, roll)
    poses[:, :3, 3] = np.c_[xy, z]
    return Drive(t, s, poses, v)
