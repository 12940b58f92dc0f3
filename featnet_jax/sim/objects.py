"""Triangle-mesh primitives and procedural objects of the simulated streets.

Every function appends triangles to a :class:`MeshBuilder` (vertices ``(V, 3)`` float, metres,
world frame, z up; triangles ``(T, 3)`` int). Objects are gravity aligned and rotated only about
z (``yaw``, radians). Randomness only from the ``np.random.Generator`` passed in.
"""
from __future__ import annotations

import numpy as np

_BOX_TRIS = np.array([
    [0, 1, 2], [0, 2, 3],  # bottom
    [4, 6, 5], [4, 7, 6],  # top
    [0, 4, 5], [0, 5, 1],
    [1, 5, 6], [1, 6, 2],
    [2, 6, 7], [2, 7, 3],
    [3, 7, 4], [3, 4, 0],
], dtype=np.int64)


class MeshBuilder:
    """Accumulates triangles; :meth:`arrays` returns ``(vertices (V,3) float32, tris (T,3) uint32)``."""

    def __init__(self) -> None:
        self._v: list[np.ndarray] = []
        self._t: list[np.ndarray] = []
        self._n = 0

    def add(self, verts: np.ndarray, tris: np.ndarray) -> None:
        verts = np.asarray(verts, dtype=np.float64).reshape(-1, 3)
        self._v.append(verts)
        self._t.append(np.asarray(tris, dtype=np.int64) + self._n)
        self._n += len(verts)

    @property
    def num_triangles(self) -> int:
        return int(sum(len(t) for t in self._t))

    def arrays(self) -> tuple[np.ndarray, np.ndarray]:
        if not self._v:
            return np.zeros((0, 3), np.float32), np.zeros((0, 3), np.uint32)
        return (np.concatenate(self._v).astype(np.float32),
                np.concatenate(self._t).astype(np.uint32))


def prism(mb: MeshBuilder, quad_xy: np.ndarray, zbot, ztop) -> None:
    """Vertical prism over a quadrilateral ``quad_xy (4, 2)``; ``zbot``/``ztop`` scalars or ``(4,)``."""
    q = np.asarray(quad_xy, dtype=np.float64)
    zb = np.broadcast_to(np.asarray(zbot, dtype=np.float64), (4,))
    zt = np.broadcast_to(np.asarray(ztop, dtype=np.float64), (4,))
    v = np.concatenate([np.c_[q, zb], np.c_[q, zt]])
    mb.add(v, _BOX_TRIS)


def frustum(mb: MeshBuilder, quad_bot: np.ndarray, quad_top: np.ndarray, zbot: float, ztop: float) -> None:
    """Solid between a bottom quadrilateral at ``zbot`` and a top one at ``ztop`` (slanted sides)."""
    v = np.concatenate([np.c_[np.asarray(quad_bot, float), np.full(4, zbot)],
                        np.c_[np.asarray(quad_top, float), np.full(4, ztop)]])
    mb.add(v, _BOX_TRIS)


def frame_box(mb: MeshBuilder, origin, tangent, normal, u0, u1, v0, v1, z0, z1) -> None:
    """Box ``[u0,u1] x [v0,v1] x [z0,z1]`` in a local frame ``p = origin + u*tangent + v*normal``."""
    o = np.asarray(origin, dtype=np.float64)[:2]
    t = np.asarray(tangent, dtype=np.float64)[:2]
    n = np.asarray(normal, dtype=np.float64)[:2]
    q = np.array([o + u0 * t + v0 * n, o + u1 * t + v0 * n, o + u1 * t + v1 * n, o + u0 * t + v1 * n])
    prism(mb, q, z0, z1)


def box(mb: MeshBuilder, center, size, yaw: float = 0.0) -> None:
    """Box centred at ``center (3,)`` with ``size (lx, ly, lz)`` rotated by ``yaw`` about z."""
    c = np.asarray(center, dtype=np.float64)
    lx, ly, lz = size
    t = np.array([np.cos(yaw), np.sin(yaw)])
    n = np.array([-t[1], t[0]])
    frame_box(mb, c[:2], t, n, -lx / 2, lx / 2, -ly / 2, ly / 2, c[2] - lz / 2, c[2] + lz / 2)


def _tube_faces(sides: int) -> np.ndarray:
    """Triangles ``(4 * sides, 3)`` of a closed tube whose vertices are two rings of ``sides``
    (bottom ``0..sides-1``, top ``sides..2*sides-1``) and the two cap centres (``2*sides``,
    ``2*sides + 1``)."""
    i = np.arange(sides)
    j = (i + 1) % sides
    side = np.concatenate([np.c_[i, j, j + sides], np.c_[i, j + sides, i + sides]])
    caps = np.concatenate([np.c_[np.full(sides, 2 * sides), j, i],
                           np.c_[np.full(sides, 2 * sides + 1), i + sides, j + sides]])
    return np.concatenate([side, caps])


def cylinder(mb: MeshBuilder, base, radius: float, height: float, sides: int = 8) -> None:
    """Vertical cylinder (``sides``-gon) standing on ``base (3,)``."""
    b = np.asarray(base, dtype=np.float64)
    a = np.arange(sides) * 2 * np.pi / sides
    ring = np.c_[b[0] + radius * np.cos(a), b[1] + radius * np.sin(a)]
    v = np.concatenate([np.c_[ring, np.full(sides, b[2])], np.c_[ring, np.full(sides, b[2] + height)],
                        [[b[0], b[1], b[2]], [b[0], b[1], b[2] + height]]])
    mb.add(v, _tube_faces(sides))


def leaves(mb: MeshBuilder, rng: np.random.Generator, center, radii, density: float,
           leaf_size: float = 0.25, shape: str = "ellipsoid") -> None:
    """Porous foliage: random small triangles filling an ellipsoid (or box) of semi-axes ``radii``.

    ``density``: leaves per cubic metre. Rays pass through the gaps, as through real canopies.
    """
    c = np.asarray(center, dtype=np.float64)
    r = np.asarray(radii, dtype=np.float64)
    vol = (4.0 / 3.0 * np.pi if shape == "ellipsoid" else 8.0) * float(np.prod(r))
    n = max(1, int(density * vol))
    if shape == "ellipsoid":
        d = rng.normal(size=(n, 3))
        d /= np.linalg.norm(d, axis=1, keepdims=True)
        p = d * rng.uniform(0, 1, size=(n, 1)) ** (1 / 3)
    else:
        p = rng.uniform(-1, 1, size=(n, 3))
    centres = c + p * r
    e = rng.normal(size=(n, 3, 3))
    e /= np.linalg.norm(e, axis=2, keepdims=True)
    v = centres[:, None, :] + leaf_size * rng.uniform(0.5, 1.0, size=(n, 1, 1)) * e
    mb.add(v.reshape(-1, 3), np.arange(3 * n).reshape(n, 3))


def gable_roof(mb: MeshBuilder, origin, tangent, normal, width, depth, z0, rise) -> None:
    """Gabled roof over ``[0,width] x [0,depth]`` (local frame), eaves at ``z0``, ridge along u."""
    o = np.asarray(origin, dtype=np.float64)[:2]
    t = np.asarray(tangent, dtype=np.float64)[:2]
    n = np.asarray(normal, dtype=np.float64)[:2]
    ov = 0.4  # eaves overhang

    def p(u, v, z):
        xy = o + u * t + v * n
        return [xy[0], xy[1], z]

    v = np.array([p(-ov, -ov, z0), p(width + ov, -ov, z0), p(width + ov, depth + ov, z0),
                  p(-ov, depth + ov, z0), p(-ov, depth / 2, z0 + rise), p(width + ov, depth / 2, z0 + rise)])
    tris = np.array([[0, 1, 5], [0, 5, 4], [3, 4, 5], [3, 5, 2], [0, 4, 3], [1, 2, 5], [0, 3, 2], [0, 2, 1]])
    mb.add(v, tris)


# --------------------------------------------------------------------------- buildings


def building(mb: MeshBuilder, rng: np.random.Generator, origin, tangent, normal, width: float,
             depth: float, z_base: float, z_ground: float, style: str) -> None:
    """A building whose front facade is the plane ``v = 0`` of the local frame, facing ``-normal``.

    Facade structure: window recesses (a grid of pillars and spandrels in front of the body),
    doors, shop fronts, ledges, balconies, arcades, setbacks, cornices/parapets or gabled roofs.
    ``z_base``: bottom (below the lowest ground under the footprint); ``z_ground``: street level.
    """
    urban = style == "urban"
    floor_h = rng.uniform(3.0, 4.0)
    floors = int(rng.integers(2, 6) if urban else rng.integers(1, 4))
    height = floors * floor_h + (rng.uniform(0.3, 1.2) if urban else 0.3)
    fb = lambda *a: frame_box(mb, origin, tangent, normal, *a)  # noqa: E731
    rec = rng.uniform(0.15, 0.4)  # window recess depth
    setback = urban and floors >= 4 and rng.random() < 0.3
    z_top_low = z_ground + (floors - 2) * floor_h if setback else z_ground + height
    # main body, recessed behind the facade grid
    fb(0, width, rec, depth, z_base, z_top_low)
    _facade(mb, rng, origin, tangent, normal, 0.0, width, 0.0, rec, z_ground, z_top_low, floor_h,
            shop=urban and rng.random() < 0.5, arcade=urban and rng.random() < 0.12)
    if setback:
        sb = rng.uniform(1.5, 4.0)
        fb(0, width, sb + rec, depth, z_top_low, z_ground + height)
        _facade(mb, rng, origin, tangent, normal, 0.0, width, sb, sb + rec, z_top_low, z_ground + height,
                floor_h, shop=False, arcade=False, first_floor=floors - 2)
        fb(0, width, -0.1, sb, z_top_low, z_top_low + 1.0)  # terrace parapet
    z_roof = z_ground + height
    if urban or rng.random() < 0.3:
        c = rng.uniform(0.2, 0.6)
        fb(-0.1, width + 0.1, -c, rec + 0.3, z_roof - 0.4, z_roof)  # cornice
        if rng.random() < 0.6:
            ph = rng.uniform(0.5, 1.1)
            fb(0, width, rec, rec + 0.3, z_roof, z_roof + ph)
            fb(0, width, depth - 0.3, depth, z_roof, z_roof + ph)
            fb(0, 0.3, rec, depth, z_roof, z_roof + ph)
            fb(width - 0.3, width, rec, depth, z_roof, z_roof + ph)
    else:
        gable_roof(mb, origin, tangent, normal, width, depth, z_roof, rng.uniform(1.5, 3.5))
    # balconies
    if floors >= 2 and rng.random() < (0.35 if urban else 0.15):
        bd = rng.uniform(0.8, 1.6)
        solid = rng.random() < 0.5
        every = int(rng.integers(1, 3))
        col = rng.uniform(2.0, 4.0)
        ncol = max(1, int(width // col))
        for f in range(1, floors - (2 if setback else 0)):
            z = z_ground + f * floor_h
            for k in range(0, ncol, every):
                u0 = k * col + 0.3
                u1 = min(width - 0.3, u0 + col - 0.6)
                if u1 <= u0:
                    continue
                fb(u0, u1, -bd, 0, z - 0.15, z)
                if solid:
                    fb(u0, u1, -bd, -bd + 0.08, z, z + 1.0)
                else:
                    fb(u0, u1, -bd, -bd + 0.06, z + 0.9, z + 1.0)
                    for ub in np.arange(u0, u1, 0.6):
                        fb(ub, ub + 0.05, -bd, -bd + 0.05, z, z + 0.9)
    # ledges along floor lines
    if rng.random() < 0.5:
        lw = rng.uniform(0.1, 0.35)
        for f in range(1, floors):
            z = z_ground + f * floor_h
            if setback and z > z_top_low - 0.1:
                break
            fb(0, width, -lw, 0, z - 0.2, z)


def _facade(mb, rng, origin, tangent, normal, u0, u1, v0, v1, z0, z1, floor_h, shop, arcade,
            first_floor=0) -> None:
    """Pillars and spandrels in the slab ``v in [v0, v1]`` leaving window and door holes."""
    fb = lambda *a: frame_box(mb, origin, tangent, normal, *a)  # noqa: E731
    width = u1 - u0
    win_w = rng.uniform(0.9, 1.8)
    pil_w = rng.uniform(0.4, 1.4)
    pitch = win_w + pil_w
    ncol = max(1, int((width - pil_w) // pitch))
    margin = (width - ncol * pitch + pil_w) / 2
    sill = rng.uniform(0.7, 1.0)
    win_h = rng.uniform(1.3, min(2.2, floor_h - sill - 0.3))
    n_floors = max(1, int(round((z1 - z0) / floor_h)))
    zg = z0 + floor_h if first_floor == 0 else z0  # upper floors start
    # ground floor
    if first_floor == 0:
        if arcade:
            ad = rng.uniform(1.5, 3.0)
            fb(u0, u1, v1, v1 + ad, z0, zg)  # recessed ground floor wall (shadowed)
            for k in range(ncol + 1):
                uc = u0 + margin + k * pitch - pil_w / 2
                fb(uc, uc + 0.5, v0 - ad * 0 , v0 + 0.5, z0, zg)
            fb(u0, u1, v0, v1, zg - 0.6, zg)
        elif shop:
            # large shop windows with thin mullions, a fascia sign, recessed door
            fb(u0, u1, v0, v1, zg - 0.8, zg)
            fb(u0, u1, v0 - 0.15, v0, zg - 0.7, zg - 0.2)  # fascia
            for uc in np.arange(u0, u1, rng.uniform(1.5, 3.0)):
                fb(uc, uc + 0.25, v0, v1, z0, zg - 0.8)
            fb(u0, u1, v0, v1, z0, z0 + 0.4)
        else:
            door_k = int(rng.integers(0, ncol + 1))
            for k in range(ncol + 1):
                uc = u0 + margin + k * pitch - pil_w
                fb(max(u0, uc), min(u1, uc + pil_w), v0, v1, z0, zg)
            for k in range(ncol):
                ua = u0 + margin + k * pitch
                if k == door_k % ncol:
                    fb(ua, ua + win_w, v0, v1, z0 + 2.3, zg)  # door hole below
                else:
                    fb(ua, ua + win_w, v0, v1, z0, z0 + sill)
                    fb(ua, ua + win_w, v0, v1, z0 + sill + win_h, zg)
            fb(u0, u0 + margin - pil_w, v0, v1, z0, zg)
            fb(u1 - (margin - pil_w), u1, v0, v1, z0, zg)
    # upper floors: full-height pillars and spandrels
    if z1 - zg > 0.5:
        for k in range(ncol + 1):
            uc = u0 + margin + k * pitch - pil_w
            fb(max(u0, uc), min(u1, uc + pil_w), v0, v1, zg, z1)
        fb(u0, u0 + max(0.0, margin - pil_w), v0, v1, zg, z1)
        fb(u1 - max(0.0, margin - pil_w), u1, v0, v1, zg, z1)
        nf = max(1, int(round((z1 - zg) / floor_h)))
        for f in range(nf):
            z = zg + f * floor_h
            fb(u0, u1, v0, v1, z, z + sill)
            fb(u0, u1, v0, v1, min(z1, z + sill + win_h), min(z1, z + floor_h))
        del n_floors


# --------------------------------------------------------------------------- street furniture


def lamp_post(mb, rng, base, toward_road_yaw) -> None:
    h = rng.uniform(5.0, 9.0)
    cylinder(mb, base, rng.uniform(0.07, 0.14), h, 6)
    t = np.array([np.cos(toward_road_yaw), np.sin(toward_road_yaw)])
    arm = rng.uniform(0.5, 2.0)
    c = np.asarray(base, dtype=np.float64)
    box(mb, [c[0] + t[0] * arm / 2, c[1] + t[1] * arm / 2, c[2] + h - 0.1], [arm, 0.1, 0.1], toward_road_yaw)
    box(mb, [c[0] + t[0] * arm, c[1] + t[1] * arm, c[2] + h - 0.25], [0.6, 0.3, 0.2], toward_road_yaw)


def sign_post(mb, rng, base, yaw) -> None:
    h = rng.uniform(2.0, 3.2)
    cylinder(mb, base, 0.04, h, 6)
    c = np.asarray(base, dtype=np.float64)
    w = rng.uniform(0.4, 1.0)
    box(mb, [c[0], c[1], c[2] + h - w / 2], [w, 0.04, w * rng.uniform(0.6, 1.2)], yaw + np.pi / 2)


def bin_(mb, rng, base, yaw) -> None:
    c = np.asarray(base, dtype=np.float64)
    if rng.random() < 0.5:
        cylinder(mb, c, 0.3, rng.uniform(0.8, 1.1), 8)
    else:
        box(mb, [c[0], c[1], c[2] + 0.6], [rng.uniform(0.6, 1.3), 0.8, 1.2], yaw)


def bollard(mb, base) -> None:
    cylinder(mb, base, 0.08, 0.9, 6)


def bench(mb, base, yaw) -> None:
    c = np.asarray(base, dtype=np.float64)
    box(mb, [c[0], c[1], c[2] + 0.45], [1.8, 0.45, 0.06], yaw)
    t = np.array([-np.sin(yaw), np.cos(yaw)])
    box(mb, [c[0] + 0.22 * t[0], c[1] + 0.22 * t[1], c[2] + 0.75], [1.8, 0.05, 0.4], yaw)
    for s in (-0.8, 0.8):
        box(mb, [c[0] + s * np.cos(yaw), c[1] + s * np.sin(yaw), c[2] + 0.22], [0.06, 0.45, 0.44], yaw)


def shelter(mb, rng, base, yaw) -> None:
    """Bus shelter: roof, back and side panels, posts; ``yaw`` along the kerb."""
    c = np.asarray(base, dtype=np.float64)
    L, D, H = rng.uniform(3, 5), rng.uniform(1.2, 1.8), 2.5
    t = np.array([np.cos(yaw), np.sin(yaw)])
    n = np.array([-t[1], t[0]])
    o = c[:2] - t * L / 2
    frame_box(mb, o, t, n, -0.1, L + 0.1, -0.1, D + 0.1, c[2] + H, c[2] + H + 0.12)
    frame_box(mb, o, t, n, 0, L, D - 0.05, D, c[2] + 0.1, c[2] + H)
    frame_box(mb, o, t, n, 0, 0.05, 0.3, D, c[2] + 0.1, c[2] + H)
    frame_box(mb, o, t, n, L - 0.05, L, 0.3, D, c[2] + 0.1, c[2] + H)
    frame_box(mb, o, t, n, 0.5, L - 0.5, D - 0.5, D - 0.1, c[2] + 0.4, c[2] + 0.5)


def tree(mb_trunk, mb_leaves, rng, base, scale: float = 1.0, leaf_rng=None) -> None:
    """Trunk (cylinder) + a porous canopy of leaves; ``leaf_rng`` re-samples only the foliage."""
    c = np.asarray(base, dtype=np.float64)
    trunk_h = rng.uniform(1.8, 3.5) * scale
    cylinder(mb_trunk, c, rng.uniform(0.12, 0.3) * scale, trunk_h + 1.0, 8)
    rh = rng.uniform(1.8, 4.0) * scale
    rv = rng.uniform(1.5, 3.5) * scale
    density = rng.uniform(3.0, 10.0)
    leaves(mb_leaves, leaf_rng if leaf_rng is not None else rng, [c[0], c[1], c[2] + trunk_h + rv * 0.8],
           [rh, rh * rng.uniform(0.8, 1.2), rv], density)


def car(mb, rng, center_xy, z_ground, yaw, van: bool = False) -> None:
    """Parked car or van: wheels, body, cabin (approximate boxes)."""
    c = np.asarray(center_xy, dtype=np.float64)
    if van:
        L, W, H = rng.uniform(4.8, 6.0), rng.uniform(1.9, 2.1), rng.uniform(2.0, 2.6)
    else:
        L, W, H = rng.uniform(3.7, 4.8), rng.uniform(1.65, 1.9), rng.uniform(1.35, 1.6)
    t = np.array([np.cos(yaw), np.sin(yaw)])
    n = np.array([-t[1], t[0]])
    o = c - t * L / 2 - n * W / 2
    fb = lambda *a: frame_box(mb, o, t, n, *a)  # noqa: E731
    z = z_ground
    for u in (0.5, L - 1.2):
        for v in (0.0, W - 0.25):
            fb(u + 0.05, u + 0.65, v, v + 0.25, z, z + 0.62)
    if van:
        fb(0.05, L, 0.02, W - 0.02, z + 0.35, z + 0.9)
        fb(0.9, L, 0.02, W - 0.02, z + 0.9, z + H)
        fb(0.05, 0.9, 0.1, W - 0.1, z + 0.9, z + H - 0.5)
    else:
        fb(0, L, 0, W, z + 0.3, z + 0.95)
        loc = lambda u, v: o + u * t + v * n  # noqa: E731
        bot = np.array([loc(L * 0.22, 0.1), loc(L * 0.8, 0.1), loc(L * 0.8, W - 0.1), loc(L * 0.22, W - 0.1)])
        top = np.array([loc(L * 0.33, 0.25), loc(L * 0.62, 0.25), loc(L * 0.62, W - 0.25), loc(L * 0.33, W - 0.25)])
        frustum(mb, bot, top, z + 0.95, z + H)


def pedestrian(mb, rng, base) -> None:
    cylinder(mb, base, rng.uniform(0.2, 0.3), rng.uniform(1.5, 1.9), 6)


def _segment(p0, p1, min_length: float):
    """xy segment -> (start (2,), unit direction t, left normal n, length L), or None if shorter
    than ``min_length`` metres."""
    p0 = np.asarray(p0, dtype=np.float64)[:2]
    d = np.asarray(p1, dtype=np.float64)[:2] - p0
    L = float(np.linalg.norm(d))
    if L < min_length:
        return None
    t = d / L
    return p0, t, np.array([-t[1], t[0]]), L


def fence(mb, p0, p1, z0, height: float, post_step: float = 2.0) -> None:
    """Posts and two rails from ``p0`` to ``p1`` (xy) standing at ``z0``."""
    seg = _segment(p0, p1, min_length=0.5)
    if seg is None:
        return
    p0, t, n, L = seg
    for u in np.arange(0, L + 1e-6, post_step):
        frame_box(mb, p0, t, n, u - 0.04, u + 0.04, -0.04, 0.04, z0, z0 + height)
    for zr in (0.35 * height, 0.9 * height):
        frame_box(mb, p0, t, n, 0, L, -0.02, 0.02, z0 + zr - 0.05, z0 + zr + 0.05)


def wall(mb, p0, p1, z0, height: float, thickness: float = 0.3) -> None:
    """A solid wall from ``p0`` to ``p1`` (xy) standing at ``z0`` (footing 0.3 m below)."""
    seg = _segment(p0, p1, min_length=0.3)
    if seg is None:
        return
    p0, t, n, L = seg
    frame_box(mb, p0, t, n, 0, L, -thickness / 2, thickness / 2, z0 - 0.3, z0 + height)


def hedge(mb_leaves, rng, p0, p1, z0, height: float, width: float = 0.8, density: float = 25.0) -> None:
    p0 = np.asarray(p0, dtype=np.float64)[:2]
    p1 = np.asarray(p1, dtype=np.float64)[:2]
    d = p1 - p0
    L = float(np.linalg.norm(d))
    if L < 0.5:
        return
    t = d / L
    n = np.array([-t[1], t[0]])
    # split into ~4 m pieces (axis-aligned boxes of leaves, rotated)
    for u in np.arange(0, L, 4.0):
        l = min(4.0, L - u)
        m = MeshBuilder()
        leaves(m, rng, [0, 0, 0], [l / 2, width / 2, height / 2], density, 0.2, shape="box")
        v, tr = m.arrays()
        v = v.astype(np.float64)
        xy = p0 + (u + l / 2) * t
        R = np.array([[t[0], n[0]], [t[1], n[1]]])
        w = np.c_[v[:, :2] @ R.T + xy, v[:, 2] + z0 + height / 2]
        mb_leaves.add(w, tr.astype(np.int64))


# --------------------------------------------------------------------------- scene catalogue
# Indoor, garage and forest objects of ``sim/scenes/`` (the street objects above are unchanged).

#: Door leaves and their frames: 0.9-1.0 m wide, 2.1 m high (common interior door size).
DOOR_HEIGHT = 2.1


def wall_with_openings(mb: MeshBuilder, p0, p1, z0: float, z1: float, openings=(),
                       thickness: float = 0.2) -> None:
    """A wall from ``p0`` to ``p1`` (xy, centre line) between heights ``z0`` and ``z1`` with
    rectangular holes (doors, windows, gates).

    ``openings``: ``(u0, u1, zb, zt)`` tuples, metres along the wall from ``p0`` and heights of
    the hole's sill and lintel; holes must not overlap. The wall is pieces of boxes: full height
    between the holes, below the sill and above the lintel of each hole.
    """
    seg = _segment(p0, p1, min_length=0.05)
    if seg is None:
        return
    p0, t, n, L = seg
    h = thickness / 2
    u = 0.0
    for u0, u1, zb, zt in sorted((max(0.0, a), min(L, b), zb, zt) for a, b, zb, zt in openings):
        if u1 <= u0:
            continue
        if u0 > u:
            frame_box(mb, p0, t, n, u, u0, -h, h, z0, z1)
        if zb > z0:
            frame_box(mb, p0, t, n, u0, u1, -h, h, z0, zb)
        if zt < z1:
            frame_box(mb, p0, t, n, u0, u1, -h, h, zt, z1)
        u = max(u, u1)
    if u < L:
        frame_box(mb, p0, t, n, u, L, -h, h, z0, z1)


def rack(mb: MeshBuilder, rng: np.random.Generator, origin, yaw: float, length: float,
         depth: float, height: float, bay: float = 2.7, level: float = 1.5,
         fill: float = 0.7) -> None:
    """Pallet racking: the box ``[0, length] x [0, depth] x [z, z + height]`` of the frame whose
    corner is ``origin (3,)`` (xy, floor z), ``length`` along ``yaw``, ``depth`` to its left.

    Uprights every ``bay`` m (front and back), beams and decks every ``level`` m, goods (boxes)
    on a share ``fill`` of the bay levels, including the floor level.
    """
    o = np.asarray(origin, dtype=np.float64)
    t = np.array([np.cos(yaw), np.sin(yaw)])
    n = np.array([-t[1], t[0]])
    z = float(o[2])
    fb = lambda *a: frame_box(mb, o[:2], t, n, *a)  # noqa: E731
    nb = max(1, int(round(length / bay)))
    b = length / nb
    for k in range(nb + 1):
        u = min(max(k * b, 0.05), length - 0.05)
        for v in (0.05, depth - 0.05):
            fb(u - 0.05, u + 0.05, v - 0.05, v + 0.05, z, z + height)
    levels = np.arange(level, height - 0.3, level)
    for zl in levels:
        fb(0, length, 0, 0.08, z + zl - 0.12, z + zl)                 # front beam
        fb(0, length, depth - 0.08, depth, z + zl - 0.12, z + zl)     # back beam
        fb(0, length, 0.08, depth - 0.08, z + zl - 0.03, z + zl)      # deck
    for k in range(nb):
        for zl in np.r_[0.0, levels]:
            if rng.random() >= fill:
                continue
            top = min(level - 0.2, height - zl - 0.1)
            if top < 0.3:
                continue
            w, d = b * rng.uniform(0.6, 0.9), depth * rng.uniform(0.7, 0.95)
            h = rng.uniform(0.3, top)
            uc = k * b + b / 2 + rng.uniform(-1, 1) * (b - w) / 2 * 0.8
            fb(uc - w / 2, uc + w / 2, (depth - d) / 2, (depth + d) / 2, z + zl, z + zl + h)


def desk(mb: MeshBuilder, base, yaw: float, size=(1.6, 0.8, 0.75)) -> None:
    """Desk or table standing on ``base (3,)`` (its centre on the floor): top, four legs."""
    c = np.asarray(base, dtype=np.float64)
    lx, ly, lz = size
    box(mb, [c[0], c[1], c[2] + lz - 0.015], [lx, ly, 0.03], yaw)
    t = np.array([np.cos(yaw), np.sin(yaw)])
    n = np.array([-t[1], t[0]])
    for su in (-1, 1):
        for sv in (-1, 1):
            p = c[:2] + su * (lx / 2 - 0.06) * t + sv * (ly / 2 - 0.06) * n
            box(mb, [p[0], p[1], c[2] + (lz - 0.03) / 2], [0.05, 0.05, lz - 0.03], yaw)


def chair(mb: MeshBuilder, base, yaw: float) -> None:
    """Office chair on ``base (3,)`` facing ``yaw``: seat, backrest, central column, foot."""
    c = np.asarray(base, dtype=np.float64)
    t = np.array([np.cos(yaw), np.sin(yaw)])
    box(mb, [c[0], c[1], c[2] + 0.47], [0.48, 0.48, 0.06], yaw)
    b = c[:2] - 0.22 * t
    box(mb, [b[0], b[1], c[2] + 0.75], [0.05, 0.46, 0.5], yaw)
    cylinder(mb, [c[0], c[1], c[2] + 0.06], 0.03, 0.38, 6)
    box(mb, [c[0], c[1], c[2] + 0.03], [0.6, 0.6, 0.06], yaw + np.pi / 4)


def log(mb: MeshBuilder, p0, p1, radius: float, sides: int = 8) -> None:
    """A fallen trunk or a pipe: a ``sides``-gon tube from ``p0 (3,)`` to ``p1 (3,)`` with caps."""
    a = np.asarray(p0, dtype=np.float64)
    b = np.asarray(p1, dtype=np.float64)
    axis = b - a
    L = float(np.linalg.norm(axis))
    if L < 1e-6:
        return
    axis /= L
    helper = np.array([0.0, 0.0, 1.0]) if abs(axis[2]) < 0.9 else np.array([1.0, 0.0, 0.0])
    e1 = np.cross(axis, helper)
    e1 /= np.linalg.norm(e1)
    e2 = np.cross(axis, e1)
    ang = np.arange(sides) * 2 * np.pi / sides
    ring = radius * (np.cos(ang)[:, None] * e1 + np.sin(ang)[:, None] * e2)
    v = np.concatenate([a + ring, b + ring, [a, b]])
    mb.add(v, _tube_faces(sides))


def stairs(mb: MeshBuilder, origin, yaw: float, width: float, rise_total: float,
           rise: float = 0.18, tread: float = 0.28) -> None:
    """A straight flight of solid steps climbing along ``yaw`` from ``origin (3,)`` (xy of the
    first step's front left corner, floor z) to ``rise_total`` m up, ``width`` m to the right;
    ``rise`` / ``tread`` m a step (a comfortable 0.18 / 0.28 m)."""
    o = np.asarray(origin, dtype=np.float64)
    t = np.array([np.cos(yaw), np.sin(yaw)])
    n = np.array([t[1], -t[0]])  # to the right
    steps = max(1, int(np.ceil(rise_total / rise)))
    for k in range(steps):
        frame_box(mb, o[:2], t, n, k * tread, (k + 1) * tread, 0.0, width,
                  o[2] - 0.05, o[2] + min(rise_total, (k + 1) * rise))
