"""A footpath through a forest: uneven terrain (slopes of up to ~10 % and bumps of decimetres,
smoothed along the trodden path), dense trunks of broadleaves, conifers and saplings, canopies,
shrubs and ferns, fallen logs and stumps; no buildings.

Frame: the path meanders from the origin, the forest is modelled within ``reach`` m of it.
Canopies and undergrowth are re-sampled every visit (``Clutter.foliage``, as the streets'
foliage); hikers stand beside the path.
"""
from __future__ import annotations

import dataclasses

import numpy as np

from featnet_jax.sim import objects as ob
from featnet_jax.sim.scenes.base import (Clutter, Foliage, GridGround, PathIndex, SceneLayout,
                                         densify, waves)

#: Stream of the kind's generator (``default_rng([seed, STREAM])``).
STREAM = 104
#: Terrain: long waves (100-300 m, slopes up to ~10 %) and bumps (4-15 m, 0.05-0.2 m), m.
LONG_WAVES = ((100.0, 300.0), (0.3, 1.5))
BUMPS = ((4.0, 15.0), (0.05, 0.2))
#: The path is a trodden track: bumps fade out within this distance of its edge, m.
PATH_SMOOTHING = 1.5
#: Ground grid step, m.
CELL = 0.5
#: Stems per m^2 of the grown trees (managed temperate forests: 300-1,000 stems per hectare)
#: and of saplings; shrubs and ferns per m^2; fallen logs and stumps per m^2.
STEM_DENSITY = 0.06
SAPLING_DENSITY = 0.03
SHRUB_DENSITY = 0.03
DEBRIS_DENSITY = 0.006
#: Trunks, shrubs and logs keep this far from the path's edge, m.
PATH_MARGIN = 0.5
#: Path width range, m; lateral room of the poses: half the width less this, m.
PATH_WIDTH = (1.2, 2.5)
CLEARANCE = 0.4


@dataclasses.dataclass(frozen=True)
class ForestPath:
    """Sizes (m): path ``length``, forest modelled within ``reach`` of the path, path width
    drawn from ``path_width``; ``stem_density`` trees per m^2."""
    name: str = "forest_path"
    length: float = 150.0
    reach: float = 40.0
    path_width: tuple = PATH_WIDTH
    stem_density: float = STEM_DENSITY

    def build(self, seed: int) -> SceneLayout:
        rng = np.random.default_rng([seed, STREAM])
        path = _meander(rng, float(self.length))
        half = float(rng.uniform(*self.path_width)) / 2
        lo, hi = path.min(0) - self.reach, path.max(0) + self.reach
        hills = waves(rng, 3, *LONG_WAVES)
        bumps = waves(rng, 6, *BUMPS)
        track = PathIndex(path)

        def height(xy):
            d = track.distance(xy)
            fade = np.clip((d - half) / PATH_SMOOTHING, 0.0, 1.0)
            return hills(xy) + bumps(xy) * fade

        ground = GridGround.sample(height, lo, hi, CELL)
        near = lambda p: track.distance(p) <= self.reach  # noqa: E731
        trunks = ob.MeshBuilder()
        foliage: list = []
        area = float(np.prod(hi - lo))

        def spots(density, margin):
            n = int(rng.poisson(density * area))
            p = rng.uniform(lo, hi, size=(n, 2))
            d = track.distance(p)
            return p[(d > half + PATH_MARGIN + margin) & (d <= self.reach)]

        stems = spots(self.stem_density, 0.4)
        for p in stems:
            _tree(trunks, foliage, rng, np.r_[p, ground(p[None])[0]])
        for p in spots(SAPLING_DENSITY, 1.0):
            z = ground(p[None])[0]
            hs = rng.uniform(1.5, 4.0)
            ob.cylinder(trunks, [p[0], p[1], z - 0.1], rng.uniform(0.02, 0.06), hs, 6)
            r = rng.uniform(0.5, 1.2)
            foliage.append(Foliage(int(rng.integers(1 << 30)), (p[0], p[1], z + hs - r * 0.3),
                                   (r, r, r * 1.2), float(rng.uniform(8, 20)), 0.15))
        for p in spots(SHRUB_DENSITY, 1.2):
            z = ground(p[None])[0]
            r = rng.uniform(0.3, 1.2)
            fern = rng.random() < 0.4
            rz = r * (0.4 if fern else 0.8)
            foliage.append(Foliage(int(rng.integers(1 << 30)), (p[0], p[1], z + rz * 0.8),
                                   (r, r, rz), float(rng.uniform(15, 30)), 0.15))
        for p in spots(DEBRIS_DENSITY, 5.0):
            _debris(trunks, rng, p, ground)
        standing = []
        for s in rng.uniform(0.0, len(path) - 1, size=max(2, int(self.length / 25))):
            k = int(s)
            t = path[min(k + 1, len(path) - 1)] - path[max(k - 1, 0)]
            t /= max(np.linalg.norm(t), 1e-9)
            q = path[k] + (half + 0.3) * rng.choice([-1, 1]) * np.array([-t[1], t[0]])
            standing.append((q[0], q[1], ground(q[None])[0]))
        return SceneLayout(
            kind=self.name, seed=seed,
            static={"ground": ground.mesh(near), "trunks": trunks.arrays()},
            path=path, half_width=max(0.0, half - CLEARANCE), ground=ground,
            clutter=Clutter(standing=np.array(standing).reshape(-1, 3), people=(0.0, 0.5),
                            foliage=tuple(foliage)),
            facts={"length": float(self.length), "path_width": 2 * half, "reach": float(self.reach),
                   "stems": float(len(stems)), "stem_density": float(self.stem_density)})


def _meander(rng: np.random.Generator, length: float) -> np.ndarray:
    """``(P, 2)`` path from the origin: heading a sum of slow random turns (curvature radii of
    tens of metres), every :data:`~featnet_jax.sim.scenes.base.PATH_STEP` m."""
    s = np.arange(0.0, length + 1e-9, 0.5)
    lam = rng.uniform(30.0, 120.0, size=3)
    amp = rng.uniform(0.2, 0.6, size=3)
    heading = rng.uniform(0, 2 * np.pi) + (amp * np.sin(2 * np.pi * s[:, None] / lam
                                                        + rng.uniform(0, 2 * np.pi, 3))).sum(1)
    step = np.c_[np.cos(heading), np.sin(heading)] * 0.5
    return densify(np.r_[np.zeros((1, 2)), np.cumsum(step[:-1], axis=0)])


def _tree(trunks, foliage, rng, base) -> None:
    """A grown broadleaf (trunk to 4-10 m, an ellipsoid crown) or conifer (trunk to the top,
    tiers of narrowing crowns from 2.5-5 m up)."""
    x, y, z = base
    if rng.random() < 0.5:
        r = rng.uniform(0.12, 0.35)
        h = rng.uniform(4.0, 10.0)
        ob.cylinder(trunks, [x, y, z - 0.2], r, h + 1.5, 8)
        rh, rv = rng.uniform(2.0, 4.5), rng.uniform(2.0, 4.0)
        foliage.append(Foliage(int(rng.integers(1 << 30)), (x, y, z + h + rv * 0.7),
                               (rh, rh * rng.uniform(0.8, 1.2), rv), float(rng.uniform(2.0, 5.0))))
    else:
        r = rng.uniform(0.1, 0.3)
        top = rng.uniform(12.0, 22.0)
        ob.cylinder(trunks, [x, y, z - 0.2], r, top, 8)
        z0 = rng.uniform(2.5, 5.0)
        tiers = int(rng.integers(3, 6))
        for k in range(tiers):
            zc = z0 + (top - z0) * (k + 0.5) / tiers
            rh = rng.uniform(1.5, 3.0) * (1.0 - 0.7 * k / tiers)
            foliage.append(Foliage(int(rng.integers(1 << 30)), (x, y, z + zc),
                                   (rh, rh, (top - z0) / tiers * 0.6), float(rng.uniform(3.0, 6.0)),
                                   0.2))


def _debris(trunks, rng, p, ground) -> None:
    """A fallen log lying on the terrain (3-10 m) or a stump."""
    if rng.random() < 0.6:
        a = rng.uniform(0, np.pi)
        half = rng.uniform(1.5, 5.0) * np.array([np.cos(a), np.sin(a)])
        r = rng.uniform(0.1, 0.3)
        ends = np.array([p - half, p + half])
        z = ground(ends)
        ob.log(trunks, np.r_[ends[0], z[0] + r * 0.7], np.r_[ends[1], z[1] + r * 0.7], r)
    else:
        ob.cylinder(trunks, [p[0], p[1], ground(p[None])[0] - 0.1], rng.uniform(0.2, 0.45),
                    rng.uniform(0.3, 0.8), 8)
