"""A seeded procedural street seen from two places: small, fast test clouds with known geometry.

Test data only (the library's demo pair is the simulator's, :mod:`featnet_jax.sim.demo`).
"""
from __future__ import annotations

import numpy as np

from featnet_jax.geometry import make_transform, quat_to_matrix


def street_pair(seed: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """A small procedural street (ground, kerbs, facades with recesses, poles, cars, trees) seen
    from two positions 6 m apart, sampled independently with 2 cm noise and 0.2 m voxels.

    Returns ``(cloud 1 (N1, 3) float32, cloud 2 (N2, 3) float32, T (4, 4) mapping cloud 2 into
    cloud 1)``, each cloud in its own randomly yawed frame, metres.
    """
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
