"""The scene catalogue's contract: a :class:`SceneKind` builds a seeded :class:`SceneLayout`
(static meshes, a walkable or drivable path, the recipes of what changes between visits); the
layout gives platform poses along its path and each visit's transient meshes.

Meshes are ``{material: (vertices (V, 3) float32, triangles (T, 3) uint32)}`` with the names of
:data:`~featnet_jax.sim.sensors.MATERIALS`; metres, world frame, z up. A platform pose
``(4, 4)`` maps the platform frame (x forward, y left, z up, origin on the ground) to the world;
the sensor's mount adds its height (:func:`~featnet_jax.sim.sensors.cast_scan`).
"""
from __future__ import annotations

import dataclasses
import hashlib
from typing import Callable, Mapping, NamedTuple, Protocol

import numpy as np
from scipy.spatial import cKDTree

from featnet_jax.sim import objects as ob
from featnet_jax.sim.sensors import MATERIALS, Scene

Meshes = dict  # {material name: (vertices (V, 3) float32, triangles (T, 3) uint32)}

#: Sampling of the path polylines, m.
PATH_STEP = 0.5
#: Heading noise of a platform about the path direction (a walker or driver does not follow the
#: path exactly), deg, and the per-pose lateral wobble, m.
YAW_JITTER_DEG = 3.0
LATERAL_JITTER = 0.05
#: Half the length of path over which a pose's heading is averaged (rounds the corners), m.
TANGENT_WINDOW = 0.5
#: People: radius 0.2-0.3 m, height 1.5-1.9 m (``objects.pedestrian``).
PERSON_RADIUS = 0.3


class Transients(Protocol):
    """What changes between two visits of a scene: ``meshes(rng) -> Meshes`` (parked cars,
    people, furniture moved, foliage re-sampled), all randomness from ``rng``."""

    def meshes(self, rng: np.random.Generator) -> Meshes: ...


@dataclasses.dataclass(frozen=True, eq=False)
class SceneLayout:
    """One seeded scene.

    Attributes:
      kind: the :class:`SceneKind` name.
      seed: the seed it was built from (same seed, same layout).
      static: meshes that every visit sees.
      path: ``(P, 2)`` float64 xy of the path's centre line, m, every ~:data:`PATH_STEP` m.
      half_width: the poses' lateral room about the path, m (their clearance is kept).
      ground: ``xy (N, 2) -> z (N,)`` m, the height of the walked / driven surface.
      clutter: the :class:`Transients` of a visit.
      facts: the layout's measures (``ceiling_z`` m, ``ceiling_band`` m: depth of what hangs from
        the ceiling, ``corridor_width`` m, ...), per kind.
    """
    kind: str
    seed: int
    static: Meshes
    path: np.ndarray
    half_width: float
    ground: Callable[[np.ndarray], np.ndarray]
    clutter: Transients
    facts: Mapping[str, float]

    @property
    def path_length(self) -> float:
        """Length of :attr:`path`, m."""
        return float(np.linalg.norm(np.diff(self.path, axis=0), axis=1).sum())

    def poses(self, rng: np.random.Generator, n: int, spacing_m: float) -> np.ndarray:
        """``(n, 4, 4)`` platform poses ``spacing_m`` m apart along the path
        (:func:`path_poses`)."""
        return path_poses(self.path, self.ground, rng, n, spacing_m, self.half_width, self.kind)

    def transients(self, rng: np.random.Generator) -> Meshes:
        """One visit's transient meshes (``clutter.meshes(rng)``)."""
        return self.clutter.meshes(rng)

    def meshes(self, transients: Meshes | None = None) -> Meshes:
        """The static meshes with ``transients`` merged in (:func:`merge_meshes`)."""
        return merge_meshes(self.static, transients or {})


class SceneKind(Protocol):
    """A kind of scene of the catalogue (``SCENES``): ``name`` and ``build(seed) ->
    SceneLayout``, deterministic by seed. Kinds are frozen dataclasses; change a size with
    ``dataclasses.replace``."""
    name: str

    def build(self, seed: int) -> SceneLayout: ...


def scene_of(layout: SceneLayout, transients: Meshes | None = None) -> Scene:
    """The ray-casting :class:`~featnet_jax.sim.sensors.Scene` of ``layout`` (static meshes plus
    a visit's ``transients``, e.g. ``layout.transients(rng)``)."""
    return Scene(layout.meshes(transients))


def merge_meshes(*parts: Meshes) -> Meshes:
    """Concatenate meshes by material; ``KeyError`` for a name not in ``MATERIALS``."""
    out: dict = {}
    for meshes in parts:
        for name, (v, t) in meshes.items():
            if name not in MATERIALS:
                raise KeyError(f"material {name!r} is not one of {sorted(MATERIALS)}")
            out.setdefault(name, []).append((np.asarray(v, np.float32), np.asarray(t, np.int64)))
    merged = {}
    for name, items in out.items():
        offsets = np.cumsum([0] + [len(v) for v, _ in items[:-1]])
        merged[name] = (np.concatenate([v for v, _ in items]).reshape(-1, 3),
                        np.concatenate([t + o for (_, t), o in zip(items, offsets)])
                        .reshape(-1, 3).astype(np.uint32))
    return merged


def mesh_digest(meshes: Meshes) -> str:
    """SHA-256 of the meshes' bytes, by sorted material name (same seed, same digest)."""
    h = hashlib.sha256()
    for name in sorted(meshes):
        v, t = meshes[name]
        h.update(name.encode())
        h.update(np.ascontiguousarray(v, np.float32).tobytes())
        h.update(np.ascontiguousarray(t, np.uint32).tobytes())
    return h.hexdigest()


def material_shares(material: np.ndarray) -> dict[str, float]:
    """Share of the returns ``material (M,)`` (indices of ``MATERIALS``) per material name."""
    m = np.asarray(material)
    return {name: float((m == i).mean()) if len(m) else 0.0 for name, i in MATERIALS.items()}


# --------------------------------------------------------------------------- paths and poses


def densify(waypoints: np.ndarray, step: float = PATH_STEP) -> np.ndarray:
    """``(P, 2)`` points every ``<= step`` m along the polyline through ``waypoints (K, 2)``."""
    w = np.asarray(waypoints, dtype=np.float64)
    out = [w[:1]]
    for a, b in zip(w[:-1], w[1:]):
        k = max(1, int(np.ceil(np.linalg.norm(b - a) / step)))
        out.append(a + (b - a) * (np.arange(1, k + 1) / k)[:, None])
    return np.concatenate(out)


def arclength(path: np.ndarray) -> np.ndarray:
    """Cumulative length ``(P,)`` m along ``path (P, 2)``."""
    return np.r_[0.0, np.cumsum(np.linalg.norm(np.diff(path, axis=0), axis=1))]


def _at(path: np.ndarray, s_path: np.ndarray, s: np.ndarray) -> np.ndarray:
    return np.c_[np.interp(s, s_path, path[:, 0]), np.interp(s, s_path, path[:, 1])]


def path_poses(path: np.ndarray, ground: Callable, rng: np.random.Generator, n: int,
               spacing_m: float, half_width: float = 0.0, name: str = "scene") -> np.ndarray:
    """``(n, 4, 4)`` platform poses along ``path (P, 2)``, ``spacing_m`` m apart.

    A visit starts at a random place, walks the path either way, keeps one lateral offset within
    ``+-half_width`` m (with :data:`LATERAL_JITTER` wobble, clipped to it) and heads along the path
    (:data:`YAW_JITTER_DEG` noise); the platform is level, ``z = ground(xy)``. ``ValueError``
    when ``n`` poses ``spacing_m`` apart do not fit on the path.
    """
    if n < 1 or spacing_m < 0:
        raise ValueError(f"{name}: need n >= 1 poses and spacing_m >= 0, got {n}, {spacing_m}")
    s_path = arclength(path)
    span = (n - 1) * spacing_m
    if span > s_path[-1]:
        raise ValueError(f"{name}: {n} poses {spacing_m} m apart need {span:.1f} m of path, "
                         f"the path has {s_path[-1]:.1f} m")
    s = rng.uniform(0.0, s_path[-1] - span) + spacing_m * np.arange(n)
    backwards = rng.random() < 0.5
    if backwards:
        s = s[::-1]
    ahead = _at(path, s_path, np.minimum(s + TANGENT_WINDOW, s_path[-1]))
    behind = _at(path, s_path, np.maximum(s - TANGENT_WINDOW, 0.0))
    t = ahead - behind
    t /= np.maximum(np.linalg.norm(t, axis=1, keepdims=True), 1e-9)
    if backwards:
        t = -t
    normal = np.c_[-t[:, 1], t[:, 0]]
    offset = rng.uniform(-half_width, half_width) + rng.normal(0.0, LATERAL_JITTER, size=n)
    xy = _at(path, s_path, s) + np.clip(offset, -half_width, half_width)[:, None] * normal
    yaw = np.arctan2(t[:, 1], t[:, 0]) + np.radians(YAW_JITTER_DEG) * rng.normal(size=n)
    poses = np.tile(np.eye(4), (n, 1, 1))
    c, s_ = np.cos(yaw), np.sin(yaw)
    poses[:, 0, 0], poses[:, 0, 1], poses[:, 1, 0], poses[:, 1, 1] = c, -s_, s_, c
    poses[:, :2, 3] = xy
    poses[:, 2, 3] = ground(xy)
    return poses


class PathIndex:
    """Distances to the polyline ``path (P, 2)``, from its samples densified to 0.1 m (at most
    5 cm too long); build once, query often."""

    def __init__(self, path: np.ndarray):
        self.tree = cKDTree(densify(path, 0.1))

    def distance(self, points: np.ndarray) -> np.ndarray:
        """Distance ``(N,)`` m in xy from ``points (N, >=2)`` to the path."""
        d, _ = self.tree.query(np.asarray(points, dtype=np.float64).reshape(len(points), -1)[:, :2])
        return d


def distance_to_path(points: np.ndarray, path: np.ndarray) -> np.ndarray:
    """Distance ``(N,)`` m in xy from ``points (N, >=2)`` to the polyline ``path (P, 2)``
    (:class:`PathIndex`)."""
    return PathIndex(path).distance(points)


# --------------------------------------------------------------------------- ground


def flat_ground(z: float = 0.0) -> Callable[[np.ndarray], np.ndarray]:
    """``xy (N, 2) -> (N,)`` the constant height ``z`` (indoor floors)."""
    return lambda xy: np.full(len(np.asarray(xy).reshape(-1, 2)), float(z))


@dataclasses.dataclass(frozen=True, eq=False)
class GridGround:
    """A height field on a square grid, triangulated along each cell's ``(i, j) - (i+1, j+1)``
    diagonal; calling it interpolates exactly that triangulation (poses stand on the mesh).

    Attributes:
      lo: ``(2,)`` xy of vertex ``(0, 0)``, m; cell: grid step, m; z: ``(nx, ny)`` heights, m.
    """
    lo: np.ndarray
    cell: float
    z: np.ndarray

    def __call__(self, xy: np.ndarray) -> np.ndarray:
        q = (np.asarray(xy, dtype=np.float64).reshape(-1, 2) - self.lo) / self.cell
        nx, ny = self.z.shape
        i = np.clip(np.floor(q[:, 0]).astype(int), 0, nx - 2)
        j = np.clip(np.floor(q[:, 1]).astype(int), 0, ny - 2)
        fx, fy = q[:, 0] - i, q[:, 1] - j
        za, zb = self.z[i, j], self.z[i + 1, j]
        zc, zd = self.z[i + 1, j + 1], self.z[i, j + 1]
        lower = fx >= fy  # triangle (a, b, c), else (a, c, d)
        return np.where(lower, za + fx * (zb - za) + fy * (zc - zb),
                        za + fy * (zd - za) + fx * (zc - zd))

    def mesh(self, keep: Callable[[np.ndarray], np.ndarray] | None = None
             ) -> tuple[np.ndarray, np.ndarray]:
        """``(vertices (V, 3) float32, triangles (T, 3) uint32)``; ``keep(cell centres (C, 2)) ->
        (C,) bool`` drops cells (e.g. far from the path)."""
        nx, ny = self.z.shape
        gx, gy = np.meshgrid(self.lo[0] + self.cell * np.arange(nx),
                             self.lo[1] + self.cell * np.arange(ny), indexing="ij")
        v = np.c_[gx.ravel(), gy.ravel(), self.z.ravel()]
        idx = np.arange(nx * ny).reshape(nx, ny)
        a, b = idx[:-1, :-1].ravel(), idx[1:, :-1].ravel()
        c, d = idx[1:, 1:].ravel(), idx[:-1, 1:].ravel()
        if keep is not None:
            ok = keep((v[a, :2] + v[c, :2]) / 2)
            a, b, c, d = a[ok], b[ok], c[ok], d[ok]
        tris = np.concatenate([np.c_[a, b, c], np.c_[a, c, d]])
        return v.astype(np.float32), tris.astype(np.uint32)

    @staticmethod
    def sample(height: Callable[[np.ndarray], np.ndarray], lo, hi, cell: float) -> "GridGround":
        """The grid over ``[lo, hi]`` (xy, m) with ``z = height(xy)`` at its vertices."""
        lo = np.asarray(lo, dtype=np.float64)
        n = np.ceil((np.asarray(hi, dtype=np.float64) - lo) / cell).astype(int) + 1
        gx, gy = np.meshgrid(lo[0] + cell * np.arange(n[0]), lo[1] + cell * np.arange(n[1]),
                             indexing="ij")
        z = height(np.c_[gx.ravel(), gy.ravel()]).reshape(gx.shape)
        return GridGround(lo, float(cell), z)


def waves(rng: np.random.Generator, count: int, wavelength: tuple, amplitude: tuple
          ) -> Callable[[np.ndarray], np.ndarray]:
    """A random smooth height field ``xy (N, 2) -> (N,)`` m: ``count`` plane waves, wavelengths
    and amplitudes uniform in the ``(lo, hi)`` ranges given (m)."""
    lam = rng.uniform(*wavelength, size=count)
    ang = rng.uniform(0.0, 2 * np.pi, size=count)
    k = np.c_[np.cos(ang), np.sin(ang)] * (2 * np.pi / lam)[:, None]
    a = rng.uniform(*amplitude, size=count)
    phi = rng.uniform(0.0, 2 * np.pi, size=count)
    return lambda xy: (np.sin(np.asarray(xy, dtype=np.float64).reshape(-1, 2) @ k.T + phi)
                       * a).sum(axis=1)


# --------------------------------------------------------------------------- clutter


class Movable(NamedTuple):
    """A piece of furniture or goods that may be moved between visits: ``kind`` (``"box"``,
    ``"chair"``, ``"table"``, ``"door"``), ``xy (2,)`` centre and ``z`` floor height, m,
    ``yaw`` rad, ``size (3,)`` m (``box`` / ``table`` / ``door``)."""
    kind: str
    xy: tuple
    z: float
    yaw: float
    size: tuple = (1.0, 1.0, 1.0)


class Foliage(NamedTuple):
    """A porous blob of leaves re-sampled every visit (``objects.leaves``): ``seed``,
    ``centre (3,)`` m, ``radii (3,)`` m, ``density`` leaves per m^3, ``leaf_size`` m."""
    seed: int
    centre: tuple
    radii: tuple
    density: float
    leaf_size: float = 0.25


@dataclasses.dataclass(frozen=True, eq=False)
class Clutter:
    """The generic :class:`Transients`: what of a scene changes between visits.

    Attributes:
      parking: ``(P, 4)`` slots ``x, y, yaw, z`` for cars, a visit fills a share uniform in
        ``occupancy``; ``van_share`` of them vans.
      standing: ``(W, 3)`` places people may stand (off the path), each taken with
        probability uniform in ``people``.
      movables: pieces present with probability ``presence``, each shifted up to ``shift`` m
        and turned up to ``turn_deg`` deg.
      closed_doors: ``"door"`` movables (panels in door openings) are never moved; a visit
        closes a share uniform in ``closed_doors`` of them.
      foliage: leaves re-sampled every visit ("vegetation").
    """
    parking: np.ndarray = dataclasses.field(default_factory=lambda: np.zeros((0, 4)))
    occupancy: tuple = (0.45, 0.95)
    van_share: float = 0.0
    standing: np.ndarray = dataclasses.field(default_factory=lambda: np.zeros((0, 3)))
    people: tuple = (0.05, 0.3)
    movables: tuple = ()
    presence: float = 0.85
    shift: float = 0.3
    turn_deg: float = 15.0
    closed_doors: tuple = (0.2, 0.8)
    foliage: tuple = ()

    def meshes(self, rng: np.random.Generator) -> Meshes:
        """``{"vegetation": ..., "transient": ...}`` of one visit."""
        veg, moved = ob.MeshBuilder(), ob.MeshBuilder()
        visit = int(rng.integers(1 << 31))
        for f in self.foliage:
            ob.leaves(veg, np.random.default_rng([f.seed, visit]), f.centre, f.radii, f.density,
                      f.leaf_size)
        occ = rng.uniform(*self.occupancy)
        for x, y, yaw, z in self.parking:
            if rng.random() < occ:
                ob.car(moved, rng, (x, y), z, yaw + rng.normal(0.0, 0.03),
                       van=bool(rng.random() < self.van_share))
        share = rng.uniform(*self.people)
        for p in self.standing:
            if rng.random() < share:
                ob.pedestrian(moved, rng, p)
        closed = rng.uniform(*self.closed_doors)
        for m in self.movables:
            if m.kind == "door":
                if rng.random() < closed:
                    _movable(moved, m)
                continue
            if rng.random() >= self.presence:
                continue
            xy = np.asarray(m.xy, dtype=np.float64) + rng.uniform(-self.shift, self.shift, 2)
            yaw = m.yaw + np.radians(self.turn_deg) * rng.uniform(-1.0, 1.0)
            _movable(moved, m._replace(xy=tuple(xy), yaw=float(yaw)))
        return {"vegetation": veg.arrays(), "transient": moved.arrays()}


def _movable(mb: ob.MeshBuilder, m: Movable) -> None:
    base = np.r_[m.xy, m.z]
    if m.kind == "chair":
        ob.chair(mb, base, m.yaw)
    elif m.kind == "table":
        ob.desk(mb, base, m.yaw, m.size)
    elif m.kind in ("box", "door"):
        ob.box(mb, base + [0.0, 0.0, m.size[2] / 2], m.size, m.yaw)
    else:
        raise ValueError(f"unknown movable kind {m.kind!r}")


class OccupancyGrid:
    """A 2D grid (``cell`` m) of the floor taken by placed objects, for placing more without
    overlaps; ``padding`` m is added around what is marked."""

    def __init__(self, lo, hi, cell: float = 0.25):
        self.lo = np.asarray(lo, dtype=np.float64)
        self.cell = float(cell)
        shape = np.ceil((np.asarray(hi, dtype=np.float64) - self.lo) / cell).astype(int) + 1
        self.grid = np.zeros(tuple(shape), bool)

    def _cells(self, xy: np.ndarray, radius: float) -> tuple[np.ndarray, np.ndarray]:
        r = int(np.ceil(radius / self.cell))
        c = np.floor((np.asarray(xy, dtype=np.float64)[:2] - self.lo) / self.cell).astype(int)
        i = np.arange(c[0] - r, c[0] + r + 1)
        j = np.arange(c[1] - r, c[1] + r + 1)
        ii, jj = np.meshgrid(i, j, indexing="ij")
        centre = self.lo + (np.c_[ii.ravel(), jj.ravel()] + 0.5) * self.cell
        inside = np.linalg.norm(centre - np.asarray(xy)[:2], axis=1) <= radius + self.cell * 0.71
        return ii.ravel()[inside], jj.ravel()[inside]

    def free(self, xy, radius: float) -> bool:
        """Whether the disc ``(xy, radius)`` lies on the grid and touches no marked cell."""
        i, j = self._cells(xy, radius)
        if (i < 0).any() or (j < 0).any() or (i >= self.grid.shape[0]).any() \
                or (j >= self.grid.shape[1]).any():
            return False
        return not self.grid[i, j].any()

    def mark(self, xy, radius: float) -> None:
        i, j = self._cells(xy, radius)
        ok = (i >= 0) & (j >= 0) & (i < self.grid.shape[0]) & (j < self.grid.shape[1])
        self.grid[i[ok], j[ok]] = True
