"""A campus square: an open, gently sloping paved square ringed by a few large buildings 20-60 m
from its centre, with a fountain, trees in planters, benches, lamp posts, bins, bollards, bike
racks and low walls; between visits people, bicycles and café chairs and tables move.

Frame: the square's centre is the origin. The path is a closed walk around the fountain.
"""
from __future__ import annotations

import dataclasses

import numpy as np

from featnet_jax.sim import objects as ob
from featnet_jax.sim.scenes.base import (Clutter, Foliage, GridGround, Movable, OccupancyGrid,
                                         PathIndex, SceneLayout, densify, waves)

#: Stream of the kind's generator (``default_rng([seed, STREAM])``).
STREAM = 105
#: Ground: gentle slopes (waves of 150-400 m, 0.2-1 m) and a 1 cm roughness, on a 1 m grid.
SLOPES = ((150.0, 400.0), (0.2, 1.0))
ROUGHNESS = 0.01
CELL = 1.0
#: The ground reaches this far past the farthest building's back, m.
GROUND_MARGIN = 10.0
#: Building footprint: facade width and depth ranges, m.
BUILDING_WIDTH = (15.0, 40.0)
BUILDING_DEPTH = (10.0, 20.0)
#: The walk circles the centre at this radius range, m, its lateral room, m.
WALK_RADIUS = (7.0, 13.0)
HALF_WIDTH = 1.0
#: Furniture keeps this far from the walk's centre line, m (plus its own radius).
WALK_CLEARANCE = 1.8
#: Fountain: basin radius range, m.
FOUNTAIN_RADIUS = (2.0, 4.0)


@dataclasses.dataclass(frozen=True)
class CampusSquare:
    """Sizes (m): buildings' facades at ``building_distance`` from the centre (count drawn from
    ``buildings``), furniture scattered within ``furnished`` of the centre."""
    name: str = "campus_square"
    building_distance: tuple = (20.0, 60.0)
    buildings: tuple = (4, 7)
    furnished: float = 30.0

    def build(self, seed: int) -> SceneLayout:
        rng = np.random.default_rng([seed, STREAM])
        path = _walk(rng)
        walk = PathIndex(path)
        far = self.building_distance[1] + BUILDING_DEPTH[1] + GROUND_MARGIN
        slope = waves(rng, 2, *SLOPES)
        grid = GridGround.sample(slope, (-far, -far), (far, far), CELL)
        grid = GridGround(grid.lo, grid.cell, grid.z + rng.normal(0.0, ROUGHNESS, grid.z.shape))
        occ = OccupancyGrid((-far, -far), (far, far), 0.5)
        st, trunks = ob.MeshBuilder(), ob.MeshBuilder()
        nearest = _buildings(st, rng, occ, grid, self.building_distance, self.buildings)
        r_f = float(rng.uniform(*FOUNTAIN_RADIUS))
        r_f = min(r_f, float(walk.distance(np.zeros((1, 2)))[0]) - WALK_CLEARANCE - 0.5)
        z0 = float(grid(np.zeros((1, 2)))[0])
        ob.cylinder(st, [0.0, 0.0, z0 - 0.2], r_f, 0.65, 16)             # basin
        ob.cylinder(st, [0.0, 0.0, z0], r_f * 0.3, 1.6, 12)              # column
        ob.cylinder(st, [0.0, 0.0, z0 + 1.6], r_f * 0.5, 0.15, 12)       # upper bowl
        occ.mark((0.0, 0.0), r_f)
        foliage, movables, standing = [], [], []
        inner = min(self.furnished, nearest - 3.0)
        for _ in range(int(rng.integers(25, 45))):
            _furniture(st, trunks, foliage, movables, rng, occ, grid, walk, inner)
        for _ in range(int(rng.integers(2, 5))):  # café terraces
            p = _free_spot(rng, occ, walk, inner, 2.0)
            if p is not None:
                z = float(grid(p[None])[0])
                for q in p + rng.uniform(-1.5, 1.5, size=(int(rng.integers(1, 4)), 2)):
                    movables.append(Movable("table", tuple(q), z, float(rng.uniform(0, np.pi)),
                                            (0.8, 0.8, 0.74)))
                    for a in rng.uniform(0, 2 * np.pi, size=2):
                        c = q + 0.7 * np.array([np.cos(a), np.sin(a)])
                        movables.append(Movable("chair", tuple(c), z, float(a + np.pi)))
        for _ in range(int(rng.integers(3, 8))):  # parked bicycles
            p = _free_spot(rng, occ, walk, inner, 1.0)
            if p is not None:
                movables.append(Movable("box", tuple(p), float(grid(p[None])[0]),
                                        float(rng.uniform(0, np.pi)), (1.75, 0.5, 1.0)))
        for _ in range(int(rng.integers(10, 25))):
            p = _free_spot(rng, occ, walk, nearest - 1.0, 0.4)
            if p is not None:
                standing.append((p[0], p[1], float(grid(p[None])[0])))
        return SceneLayout(
            kind=self.name, seed=seed,
            static={"ground": grid.mesh(), "structure": st.arrays(), "trunks": trunks.arrays()},
            path=path, half_width=HALF_WIDTH, ground=grid,
            clutter=Clutter(standing=np.array(standing).reshape(-1, 3), people=(0.2, 0.8),
                            movables=tuple(movables), presence=0.7, shift=0.5, turn_deg=30.0,
                            foliage=tuple(foliage)),
            facts={"nearest_building": nearest, "fountain_radius": r_f,
                   "walk_length": float(np.linalg.norm(np.diff(path, axis=0), axis=1).sum())})


def _walk(rng) -> np.ndarray:
    """A closed walk: a wobbly circle of radius in :data:`WALK_RADIUS` about the centre."""
    k = 12
    a = 2 * np.pi * np.arange(k) / k + rng.uniform(0, 2 * np.pi)
    r = rng.uniform(*WALK_RADIUS, size=k)
    r = (r + np.roll(r, 1) + np.roll(r, -1)) / 3
    way = np.c_[r * np.cos(a), r * np.sin(a)]
    return densify(np.r_[way, way[:1]])


def _buildings(mb, rng, occ, grid, distance, count) -> float:
    """Buildings around the square, facades towards the centre, no overlaps; returns the
    nearest facade's distance, m."""
    n = int(rng.integers(count[0], count[1] + 1))
    nearest = np.inf
    placed = 0
    for _ in range(n * 5):
        if placed == n:
            break
        a = rng.uniform(0, 2 * np.pi)
        d = float(rng.uniform(*distance))
        w, dep = float(rng.uniform(*BUILDING_WIDTH)), float(rng.uniform(*BUILDING_DEPTH))
        out = np.array([np.cos(a), np.sin(a)])      # the building extends away from the centre
        t = np.array([-out[1], out[0]])
        o = d * out - t * w / 2
        samples = [o + t * u + out * v for u in np.linspace(0, w, 9)
                   for v in np.linspace(0, dep, 5)]
        if not all(occ.free(p, 2.0) for p in samples):
            continue
        for p in samples:  # discs covering the footprint
            occ.mark(p, np.hypot(w / 8, dep / 4) / 2 + 1.0)
        zs = grid(np.array(samples))
        ob.building(mb, rng, o, t, out, w, dep, float(zs.min()) - 0.5, float(zs.max()) + 0.05,
                    "urban")
        nearest = min(nearest, d)
        placed += 1
    return float(nearest if np.isfinite(nearest) else distance[1])


def _free_spot(rng, occ, walk, reach, radius, tries: int = 20):
    """A random xy within ``reach`` m of the centre, ``radius`` m clear of what is placed and
    :data:`WALK_CLEARANCE` plus ``radius`` m from the walk; None after ``tries``."""
    for _ in range(tries):
        p = rng.uniform(-reach, reach, size=2)
        if np.linalg.norm(p) > reach:
            continue
        if walk.distance(p[None])[0] < WALK_CLEARANCE + radius:
            continue
        if occ.free(p, radius):
            return p
    return None


def _furniture(st, trunks, foliage, movables, rng, occ, grid, walk, reach) -> None:
    """One piece of square furniture at a free spot: a tree in a planter, a bench, a lamp post,
    a bin, a row of bollards, a bike rack or a low wall."""
    u = rng.random()
    radius = 1.6 if u < 0.3 else 1.0
    p = _free_spot(rng, occ, walk, reach, radius)
    if p is None:
        return
    occ.mark(p, radius)
    z = float(grid(p[None])[0])
    yaw = float(rng.uniform(0, 2 * np.pi))
    base = np.r_[p, z]
    if u < 0.3:    # tree in a raised planter
        ob.box(st, base + [0, 0, 0.2], [2.4, 2.4, 0.6], yaw)
        h = rng.uniform(3.0, 4.5)
        ob.cylinder(trunks, base + [0, 0, 0.4], rng.uniform(0.12, 0.25), h, 8)
        rh, rv = rng.uniform(1.8, 3.5), rng.uniform(1.5, 3.0)
        foliage.append(Foliage(int(rng.integers(1 << 30)), (p[0], p[1], z + 0.4 + h + rv * 0.6),
                               (rh, rh, rv), float(rng.uniform(3.0, 8.0))))
    elif u < 0.5:
        ob.bench(st, base, yaw)
    elif u < 0.65:
        ob.lamp_post(st, rng, base, yaw)
    elif u < 0.75:
        ob.bin_(st, rng, base, yaw)
    elif u < 0.85:
        t = np.array([np.cos(yaw), np.sin(yaw)])
        for k in range(-2, 3):
            ob.bollard(st, np.r_[p + 0.4 * k * t, z])
    elif u < 0.93:  # bike rack: hoops as thin frames
        ob.fence(st, p - 0.8 * np.array([np.cos(yaw), np.sin(yaw)]),
                 p + 0.8 * np.array([np.cos(yaw), np.sin(yaw)]), z, 0.8, post_step=0.4)
    else:           # low wall / seating edge
        t = np.array([np.cos(yaw), np.sin(yaw)])
        ob.wall(st, p - 0.9 * t, p + 0.9 * t, z, rng.uniform(0.4, 0.7), 0.4)
