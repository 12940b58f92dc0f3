"""Procedural, seeded street worlds as triangle meshes (for Open3D ``RaycastingScene``).

A world is a route (the street the vehicle drives, with curves and angled turns at
intersections), side streets branching at the junctions, gently sloping terrain, kerbs and
sidewalks, building blocks (urban terraces with gaps, suburban detached houses with front
gardens), open/park stretches, street furniture and vegetation. Static geometry is built once;
:meth:`World.traversal_meshes` adds what changes between drives (parked vehicles, pedestrians,
re-sampled foliage).
"""
from __future__ import annotations

import dataclasses

import numpy as np
from scipy.spatial import cKDTree

from featnet_jax.sim import objects as ob

ZONES = ("urban", "suburban", "park")
CURB = 0.14  # kerb height, metres


@dataclasses.dataclass
class Terrain:
    """Smooth ground height ``z = f(x, y)``: a sum of long-wavelength waves (slopes of a few %)."""
    k: np.ndarray      # (m, 2) wave vectors, rad/m
    a: np.ndarray      # (m,) amplitudes, m
    phi: np.ndarray    # (m,) phases

    def height(self, xy: np.ndarray) -> np.ndarray:
        xy = np.asarray(xy, dtype=np.float64).reshape(-1, 2)
        return (np.sin(xy @ self.k.T + self.phi) * self.a).sum(axis=1)

    @staticmethod
    def random(rng: np.random.Generator, max_slope: float = 0.04) -> "Terrain":
        m = 3
        lam = rng.uniform(150, 500, size=m)
        ang = rng.uniform(0, 2 * np.pi, size=m)
        k = np.c_[np.cos(ang), np.sin(ang)] * (2 * np.pi / lam)[:, None]
        a = rng.uniform(0.2, 1.0, size=m) * max_slope / m * lam / (2 * np.pi)
        return Terrain(k, a, rng.uniform(0, 2 * np.pi, size=m))


@dataclasses.dataclass
class Road:
    """A street centreline ``xy (n, 2)`` sampled every ~1 m, half width ``half_width`` (m)."""
    xy: np.ndarray
    half_width: float
    sidewalk: float
    zone: np.ndarray  # (n,) int index into ZONES

    @property
    def tangent(self) -> np.ndarray:
        d = np.gradient(self.xy, axis=0)
        return d / np.maximum(np.linalg.norm(d, axis=1, keepdims=True), 1e-9)

    @property
    def left(self) -> np.ndarray:
        t = self.tangent
        return np.c_[-t[:, 1], t[:, 0]]


@dataclasses.dataclass
class World:
    """Static world: meshes ``{name: (vertices, triangles)}``, the route, recipes for transients."""
    seed: int
    terrain: Terrain
    route: Road
    roads: list
    static: dict
    foliage: list       # recipes (kind, seed, args) re-sampled per traversal
    parking: np.ndarray  # (P, 4): x, y, yaw, z of parking slots
    walkway: np.ndarray  # (W, 3): sidewalk points for pedestrians

    def traversal_meshes(self, rng: np.random.Generator, occupancy: float | None = None) -> dict:
        """Transient geometry of one drive: parked cars/vans, pedestrians, re-sampled foliage."""
        veg = ob.MeshBuilder()
        dummy = ob.MeshBuilder()
        jitter = rng.uniform(0.85, 1.15)
        for kind, seed, args in self.foliage:
            srng = np.random.default_rng(seed)
            lrng = np.random.default_rng([seed, int(rng.integers(1 << 31))])
            if kind == "tree":
                ob.tree(dummy, veg, srng, args[0], args[1] * jitter ** 0.2, leaf_rng=lrng)
            elif kind == "bush":
                c, r, d = args
                ob.leaves(veg, lrng, c, np.asarray(r) * jitter ** 0.3, d)
            elif kind == "hedge":
                p0, p1, z0, h = args
                ob.hedge(veg, lrng, p0, p1, z0, h * jitter ** 0.2)
        cars = ob.MeshBuilder()
        occ = rng.uniform(0.45, 0.95) if occupancy is None else occupancy
        for x, y, yaw, z in self.parking:
            if rng.random() < occ:
                dy = rng.uniform(-0.6, 0.6)
                c = np.array([x + dy * np.cos(yaw), y + dy * np.sin(yaw)])
                ob.car(cars, rng, c, z, yaw + rng.normal(0, 0.03), van=rng.random() < 0.15)
        if len(self.walkway):
            n = int(rng.poisson(len(self.walkway) / 80))
            for i in rng.choice(len(self.walkway), size=min(n, len(self.walkway)), replace=False):
                ob.pedestrian(cars, rng, self.walkway[i])
        return {"vegetation": veg.arrays(), "transient": cars.arrays()}


# --------------------------------------------------------------------------- route


def _arc(p, h, length, turn, step=1.0):
    n = max(2, int(np.ceil(length / step)))
    hs = h + turn * np.arange(1, n + 1) / n
    ds = length / n
    pts = p + np.cumsum(np.c_[np.cos(hs), np.sin(hs)] * ds, axis=0)
    return pts, hs[-1]


def make_route(rng: np.random.Generator, length: float):
    """Route centreline (sampled every 1 m), junction records ``(xy, heading_in, heading_out)``."""
    p = np.zeros(2)
    h = rng.uniform(0, 2 * np.pi)
    pts = [p[None]]
    zones = [0]
    junctions = []
    total = 0.0
    zone = int(rng.choice(3, p=[0.65, 0.25, 0.1]))
    while total < length:
        seg = rng.uniform(50, 150)
        turn = rng.uniform(-0.7, 0.7) if rng.random() < 0.35 else rng.normal(0, 0.03)
        q, h = _arc(p, h, seg, turn)
        pts.append(q)
        zones += [zone] * len(q)
        p = q[-1]
        total += seg
        if total >= length:
            break
        # junction
        h_in = h
        if rng.random() < 0.55:
            delta = rng.choice([-1, 1]) * rng.uniform(np.radians(30), np.radians(95))
        else:
            delta = rng.normal(0, 0.05)
        R = rng.uniform(9, 16)
        apex = p + np.array([np.cos(h), np.sin(h)]) * R * np.tan(abs(delta) / 2)
        q, h = _arc(p, h, R * abs(delta) + 1e-3, delta)
        pts.append(q)
        zones += [zone] * len(q)
        p = q[-1]
        total += R * abs(delta)
        junctions.append((apex, h_in, h))
        if rng.random() < 0.6:
            zone = int(rng.choice(3, p=[0.65, 0.25, 0.1]))
    xy = np.concatenate(pts)
    # resample to 1 m
    s = np.r_[0, np.cumsum(np.linalg.norm(np.diff(xy, axis=0), axis=1))]
    si = np.arange(0, s[-1], 1.0)
    xy = np.c_[np.interp(si, s, xy[:, 0]), np.interp(si, s, xy[:, 1])]
    z = np.asarray(zones)[np.searchsorted(s, si).clip(0, len(zones) - 1)]
    return xy, z, junctions


# --------------------------------------------------------------------------- occupancy


class _Occupancy:
    """1 m grid marking cells taken by roads and buildings."""

    def __init__(self, lo, hi, cell=1.0):
        self.lo = np.asarray(lo) - 5
        self.cell = cell
        self.shape = tuple(((np.asarray(hi) + 5 - self.lo) / cell).astype(int) + 1)
        self.grid = np.zeros(self.shape, bool)

    def _idx(self, xy):
        ij = np.floor((xy - self.lo) / self.cell).astype(int)
        ok = (ij[:, 0] >= 0) & (ij[:, 1] >= 0) & (ij[:, 0] < self.shape[0]) & (ij[:, 1] < self.shape[1])
        return ij, ok

    def free(self, xy) -> bool:
        ij, ok = self._idx(xy)
        if not ok.all():
            return False
        return not self.grid[ij[:, 0], ij[:, 1]].any()

    def mark(self, xy):
        ij, ok = self._idx(xy)
        self.grid[ij[ok, 0], ij[ok, 1]] = True


def _rect_samples(o, t, n, u0, u1, v0, v1, step=0.7):
    u = np.arange(u0, u1 + 1e-6, step)
    v = np.arange(v0, v1 + 1e-6, step)
    uu, vv = np.meshgrid(u, v, indexing="ij")
    return o + uu.reshape(-1, 1) * t + vv.reshape(-1, 1) * n


# --------------------------------------------------------------------------- world


def build_world(seed: int, route_length: float, margin: float = 60.0) -> World:
    """Build the static world for ``seed``; the drivable route is ``route_length`` m plus margins."""
    rng = np.random.default_rng([seed, 1])
    terrain = Terrain.random(rng)
    xy, zone, junctions = make_route(rng, route_length + 2 * margin)
    hw = float(rng.uniform(4.0, 6.5))
    route = Road(xy, hw, float(rng.uniform(2.0, 4.0)), zone)
    roads = [route]
    for apex, h_in, h_out in junctions:
        zj = zone[np.argmin(np.linalg.norm(xy - apex, axis=1))]
        dirs = []
        if abs(h_out - h_in) > 0.3:
            dirs.append(h_in)                     # straight on (not taken)
            if rng.random() < 0.5:
                dirs.append(h_out + np.pi)        # other arm of the street turned into
        else:
            for sgn in (-1, 1):
                if rng.random() < 0.7:
                    dirs.append(h_in + sgn * (np.pi / 2 + rng.uniform(-0.45, 0.45)))
        for d in dirs:
            L = rng.uniform(45, 80)
            pts, _ = _arc(apex, d, L, rng.normal(0, 0.05))
            pts = np.r_[apex[None], pts]
            roads.append(Road(pts, float(rng.uniform(3.5, 5.5)), float(rng.uniform(1.5, 3.0)),
                              np.full(len(pts), zj)))
    allxy = np.concatenate([r.xy for r in roads])
    occ = _Occupancy(allxy.min(0) - 60, allxy.max(0) + 60)
    road_trees = [cKDTree(r.xy) for r in roads]
    for r in roads:
        for k in range(len(r.xy)):
            rad = r.half_width + r.sidewalk + 0.5
            g = np.mgrid[-rad:rad + 0.1:0.7, -rad:rad + 0.1:0.7].reshape(2, -1).T
            g = g[np.linalg.norm(g, axis=1) <= rad]
            occ.mark(r.xy[k] + g)

    structure = ob.MeshBuilder()
    trunks = ob.MeshBuilder()
    foliage: list = []
    parking: list = []
    walkway: list = []
    ground_z = lambda p: float(terrain.height(np.asarray(p)[None, :2])[0])  # noqa: E731

    def on_other_road(p, ri, extra=0.0):
        for j, tr in enumerate(road_trees):
            if j == ri:
                continue
            d, _ = tr.query(p)
            if d < roads[j].half_width + extra:
                return True
        return False

    # ---- kerbs / sidewalks, parking, furniture, buildings along every road side
    for ri, r in enumerate(roads):
        t, nl = r.tangent, r.left
        n = len(r.xy)
        step = 2
        for side in (-1, 1):
            nrm = nl * side
            for k in range(0, n - step, step):
                a, b = k, k + step
                q = np.array([r.xy[a] + nrm[a] * r.half_width, r.xy[a] + nrm[a] * (r.half_width + r.sidewalk),
                              r.xy[b] + nrm[b] * (r.half_width + r.sidewalk), r.xy[b] + nrm[b] * r.half_width])
                mid = q.mean(0)
                if on_other_road(mid, ri, 0.3) or on_other_road(q[0], ri, 0.0):
                    continue
                zc = terrain.height(q)
                ob.prism(structure, q, zc - 0.3, zc + CURB)
            # parking slots next to the kerb
            if rng.random() < 0.7:
                for k in range(5, n - 5, 6):
                    p = r.xy[k] + nrm[k] * (r.half_width - 1.1)
                    if on_other_road(p, ri, 3.0) or zone_name(r.zone[k]) == "park" and rng.random() < 0.7:
                        continue
                    yaw = np.arctan2(t[k, 1], t[k, 0])
                    parking.append([p[0], p[1], yaw, ground_z(p)])
            _populate_side(rng, r, ri, side, nrm, t, terrain, occ, structure, trunks, foliage, walkway,
                           on_other_road)
    static = {"ground": _ground_mesh(rng, terrain, allxy), "structure": structure.arrays(),
              "trunks": trunks.arrays()}
    return World(seed, terrain, route, roads, static, foliage,
                 np.asarray(parking, dtype=np.float64).reshape(-1, 4),
                 np.asarray(walkway, dtype=np.float64).reshape(-1, 3))


def zone_name(z) -> str:
    return ZONES[int(z)]


def _populate_side(rng, r, ri, side, nrm, t, terrain, occ, structure, trunks, foliage, walkway,
                   on_other_road) -> None:
    n = len(r.xy)
    kerb = r.half_width
    edge = r.half_width + r.sidewalk
    hz = lambda p: float(terrain.height(np.asarray(p, dtype=np.float64)[None, :2])[0])  # noqa: E731
    # street furniture on the sidewalk
    k = int(rng.integers(3, 20))
    lamp_every = rng.uniform(22, 40)
    while k < n - 2:
        z = zone_name(r.zone[k])
        p = r.xy[k] + nrm[k] * (kerb + rng.uniform(0.4, 0.8))
        if not on_other_road(p, ri, 1.0):
            base = np.r_[p, hz(p) + CURB]
            yaw_road = np.arctan2(-nrm[k, 1], -nrm[k, 0])
            yaw_t = np.arctan2(t[k, 1], t[k, 0])
            u = rng.random()
            if u < 0.45:
                ob.lamp_post(structure, rng, base, yaw_road)
            elif u < 0.6:
                ob.sign_post(structure, rng, base, yaw_t)
            elif u < 0.7:
                ob.bin_(structure, rng, base, yaw_t)
            elif u < 0.75 and z == "urban":
                pb = r.xy[k] + nrm[k] * (edge - 1.6)
                ob.shelter(structure, rng, np.r_[pb, hz(pb) + CURB], yaw_t if side > 0 else yaw_t + np.pi)
            elif u < 0.85:
                for j in range(int(rng.integers(2, 6))):
                    pj = p + t[k] * 1.5 * j
                    ob.bollard(structure, np.r_[pj, hz(pj) + CURB])
            elif u < 0.9:
                pb = r.xy[k] + nrm[k] * (edge - 0.6)
                ob.bench(structure, np.r_[pb, hz(pb) + CURB], yaw_t)
            elif r.sidewalk > 2.2:
                s = int(rng.integers(1 << 30))
                ob.tree(trunks, ob.MeshBuilder(), np.random.default_rng(s), base, 0.8)
                foliage.append(("tree", s, (base, 0.8)))
        walkway.append(np.r_[r.xy[k] + nrm[k] * (kerb + 0.5 * r.sidewalk), hz(r.xy[k]) + CURB])
        k += int(max(4, rng.normal(lamp_every / 2, 4)))
    # street trees
    if rng.random() < 0.55 and r.sidewalk > 2.2:
        for k in range(int(rng.integers(2, 10)), n - 2, int(rng.uniform(8, 16))):
            p = r.xy[k] + nrm[k] * (kerb + 1.0)
            if on_other_road(p, ri, 1.5):
                continue
            s = int(rng.integers(1 << 30))
            base = np.r_[p, hz(p) + CURB]
            ob.tree(trunks, ob.MeshBuilder(), np.random.default_rng(s), base, 1.0)
            foliage.append(("tree", s, (base, 1.0)))
    # lots along the side
    u = float(rng.uniform(0, 5))
    while u < n - 4:
        k = int(u)
        z = zone_name(r.zone[k])
        if z == "urban":
            gap = 0.0 if rng.random() < 0.75 else rng.uniform(1.0, 6.0)
            width, depth, setb = rng.uniform(7, 28), rng.uniform(9, 20), rng.uniform(0.0, 0.6)
        elif z == "suburban":
            gap = rng.uniform(2.0, 7.0)
            width, depth, setb = rng.uniform(7, 14), rng.uniform(7, 12), rng.uniform(2.0, 6.0)
        else:
            gap = rng.uniform(5.0, 20.0)
            width = rng.uniform(10, 25)
            depth, setb = 0.0, 0.0
        u += gap
        k0 = int(u)
        k1 = int(min(n - 1, u + width))
        if k1 - k0 < 4:
            break
        km = (k0 + k1) // 2
        tt = r.xy[k1] - r.xy[k0]
        w = float(np.linalg.norm(tt))
        tt = tt / max(w, 1e-9)
        nn = np.array([-tt[1], tt[0]])
        if np.dot(nn, nrm[km]) < 0:
            nn = -nn
        # front line: offset of the sidewalk edge (max over the lot, handles curves)
        offs = [np.dot(r.xy[j] + nrm[j] * edge - r.xy[k0], nn) for j in range(k0, k1 + 1)]
        front = r.xy[k0] + nn * max(offs)
        if z == "park":
            _park_lot(rng, front, tt, nn, w, terrain, occ, structure, trunks, foliage)
            u = k1
            continue
        o = front + nn * setb
        samples = _rect_samples(o, tt, nn, 0.3, w - 0.3, 0.3, depth - 0.3)
        if not occ.free(samples):
            u = k0 + 3
            continue
        occ.mark(samples)
        zs = terrain.height(_rect_samples(o, tt, nn, 0, w, 0, depth, step=2.0))
        style = "urban" if z == "urban" else "suburban"
        ob.building(structure, rng, o, tt, nn, w, depth, float(zs.min()) - 0.5, float(zs.max()) + 0.05, style)
        # front garden boundary
        if z == "suburban":
            zf = hz(front)
            kind = rng.random()
            pa, pb = front + nn * 0.3, front + tt * w + nn * 0.3
            if kind < 0.35:
                s = int(rng.integers(1 << 30))
                h = rng.uniform(0.8, 1.8)
                foliage.append(("hedge", s, (pa, pb, zf, h)))
            elif kind < 0.6:
                ob.fence(structure, pa, pb, zf, rng.uniform(0.8, 1.5))
            elif kind < 0.8:
                ob.wall(structure, pa, pb, zf, rng.uniform(0.5, 1.8))
            if rng.random() < 0.6:
                p = front + tt * rng.uniform(1, w - 1) + nn * rng.uniform(1.5, max(1.6, setb - 1))
                s = int(rng.integers(1 << 30))
                base = np.r_[p, hz(p)]
                ob.tree(trunks, ob.MeshBuilder(), np.random.default_rng(s), base, rng.uniform(0.7, 1.1))
                foliage.append(("tree", s, (base, 1.0)))
            for _ in range(int(rng.integers(0, 3))):
                p = front + tt * rng.uniform(1, w - 1) + nn * rng.uniform(1.0, max(1.1, setb - 0.5))
                r_ = [rng.uniform(0.4, 1.2)] * 2 + [rng.uniform(0.4, 1.0)]
                foliage.append(("bush", int(rng.integers(1 << 30)), (np.r_[p, hz(p) + r_[2] * 0.8], r_, 20.0)))
        u = k1


def _park_lot(rng, front, tt, nn, w, terrain, occ, structure, trunks, foliage) -> None:
    hz = lambda p: float(terrain.height(np.asarray(p, dtype=np.float64)[None, :2])[0])  # noqa: E731
    zf = hz(front)
    kind = rng.random()
    pa, pb = front + nn * 0.3, front + tt * w + nn * 0.3
    if kind < 0.3:
        foliage.append(("hedge", int(rng.integers(1 << 30)), (pa, pb, zf, rng.uniform(1.0, 2.2))))
    elif kind < 0.55:
        ob.fence(structure, pa, pb, zf, rng.uniform(1.0, 2.0), post_step=rng.uniform(1.5, 3.0))
    elif kind < 0.7:
        ob.wall(structure, pa, pb, zf, rng.uniform(0.6, 2.5))
    for _ in range(int(rng.poisson(w * 30 / 120))):
        p = front + tt * rng.uniform(0, w) + nn * rng.uniform(2, 30)
        if not occ.free(p[None]):
            continue
        s = int(rng.integers(1 << 30))
        base = np.r_[p, hz(p)]
        sc = rng.uniform(0.8, 1.5)
        ob.tree(trunks, ob.MeshBuilder(), np.random.default_rng(s), base, sc)
        foliage.append(("tree", s, (base, sc)))
    for _ in range(int(rng.poisson(w / 8))):
        p = front + tt * rng.uniform(0, w) + nn * rng.uniform(1, 20)
        if not occ.free(p[None]):
            continue
        r_ = [rng.uniform(0.5, 1.5)] * 2 + [rng.uniform(0.4, 1.2)]
        foliage.append(("bush", int(rng.integers(1 << 30)), (np.r_[p, hz(p) + r_[2] * 0.7], r_, 15.0)))
    if rng.random() < 0.4:  # distant building across the park
        d = rng.uniform(20, 35)
        o = front + nn * d
        dep = rng.uniform(10, 18)
        samples = _rect_samples(o, tt, nn, 0.3, w - 0.3, 0.3, dep - 0.3)
        if occ.free(samples):
            occ.mark(samples)
            zs = terrain.height(_rect_samples(o, tt, nn, 0, w, 0, dep, step=2.0))
            ob.building(structure, rng, o, tt, nn, w, dep, float(zs.min()) - 0.5, float(zs.max()) + 0.05, "urban")


def _ground_mesh(rng, terrain: Terrain, road_xy: np.ndarray, cell: float = 1.0, reach: float = 70.0):
    """Terrain grid (``cell`` m) within ``reach`` of any road, with cm-level roughness."""
    lo = road_xy.min(0) - reach
    hi = road_xy.max(0) + reach
    nx = int((hi[0] - lo[0]) / cell) + 1
    ny = int((hi[1] - lo[1]) / cell) + 1
    gx, gy = np.meshgrid(lo[0] + cell * np.arange(nx), lo[1] + cell * np.arange(ny), indexing="ij")
    xy = np.c_[gx.ravel(), gy.ravel()]
    z = terrain.height(xy) + rng.normal(0, 0.01, size=len(xy))
    v = np.c_[xy, z]
    idx = np.arange(nx * ny).reshape(nx, ny)
    a, b, c, d = idx[:-1, :-1].ravel(), idx[1:, :-1].ravel(), idx[1:, 1:].ravel(), idx[:-1, 1:].ravel()
    centre = (xy[a] + xy[c]) / 2
    dist, _ = cKDTree(road_xy[::2]).query(centre, distance_upper_bound=reach)
    keep = np.isfinite(dist)
    tris = np.concatenate([np.c_[a, b, c][keep], np.c_[a, c, d][keep]])
    return v.astype(np.float32), tris.astype(np.uint32)
