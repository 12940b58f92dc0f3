"""A large indoor hall (warehouse, factory, sports or exhibition hall): a grid of columns, roof
beams, lights and a duct under the roof, pallet racking and floor storage between the column
rows, a mezzanine along one long wall with stairs, dock and personnel doors and high windows.

Frame: the floor is ``[0, length] x [0, width]`` at z = 0; the column rows run along x. The
path is a serpentine through the aisles midway between the column rows, joined by cross aisles
near the end walls; the mezzanine covers the last column row, outside the path.
"""
from __future__ import annotations

import dataclasses

import numpy as np

from featnet_jax.sim import objects as ob
from featnet_jax.sim.scenes.base import (Clutter, Movable, SceneLayout, densify, flat_ground)

#: Stream of the kind's generator (``default_rng([seed, STREAM])``).
STREAM = 101
#: Slab and wall thickness, m.
SLAB = 0.3
WALL = 0.3
#: Smallest column spacing, m: an aisle between back-to-back racks keeps 1.9 m each side.
MIN_SPACING = 6.0
#: Side of the square columns, m (steel / concrete columns of halls: 0.3-0.6 m).
COLUMN_SIDE = (0.4, 0.6)
#: Depth of roof beams, lights and duct below the roof (the ceiling band), m.
BEAM_DEPTH = (0.6, 0.9)
CEILING_BAND = 1.0
#: Back-to-back pallet racking: 1.1 m deep frames, beams every 1.5 m, up to 6 m high.
RACK_HALF_DEPTH = 1.1
RACK_HEIGHT = (3.0, 6.0)
#: Mezzanine deck height, m, and its railing height, m.
MEZZANINE_Z = (3.0, 3.6)
RAILING = 1.1
#: Lateral room of the poses in the aisles, m.
HALF_WIDTH = 0.6


@dataclasses.dataclass(frozen=True)
class IndoorHall:
    """Sizes of the hall (m): ``length`` x ``width`` floor, ceiling height and column spacing
    drawn from the ranges."""
    name: str = "indoor_hall"
    length: float = 50.0
    width: float = 30.0
    height: tuple = (6.0, 10.0)
    column_spacing: tuple = (6.0, 10.0)

    def build(self, seed: int) -> SceneLayout:
        rng = np.random.default_rng([seed, STREAM])
        L, W = float(self.length), float(self.width)
        H = float(rng.uniform(*self.height))
        nx = max(2, int(L / rng.uniform(*self.column_spacing)))
        ny = max(3, int(W / rng.uniform(*self.column_spacing)))
        sx, sy = L / nx, W / ny
        if min(sx, sy) < MIN_SPACING:
            raise ValueError(f"{self.name}: a {L:g} x {W:g} m hall leaves column bays of "
                             f"{sx:.1f} x {sy:.1f} m, below {MIN_SPACING} m (at least 2 x 3 bays)")
        c = float(rng.uniform(*COLUMN_SIDE))
        floor, st = ob.MeshBuilder(), ob.MeshBuilder()
        ob.box(floor, [L / 2, W / 2, -SLAB / 2], [L + 2 * WALL, W + 2 * WALL, SLAB])
        ob.box(st, [L / 2, W / 2, H + SLAB / 2], [L + 2 * WALL, W + 2 * WALL, SLAB])
        _walls(st, rng, L, W, H, sx, sy, nx, ny)
        xs = (np.arange(nx) + 0.5) * sx
        ys = (np.arange(ny) + 0.5) * sy
        for x in xs:
            for y in ys:
                ob.box(st, [x, y, H / 2], [c, c, H])
        bd = float(rng.uniform(*BEAM_DEPTH))
        for x in xs:  # roof beams across the hall, on the column lines
            ob.box(st, [x, W / 2, H - bd / 2], [0.3, W, bd])
        for j in range(1, ny):  # lights over the aisles
            for x in np.arange(sx / 2, L, sx):
                ob.box(st, [x, j * sy, H - CEILING_BAND + 0.15], [1.2, 0.3, 0.15])
                rod = CEILING_BAND - 0.3
                ob.box(st, [x, j * sy, H - rod / 2], [0.02, 0.02, rod])
        ob.box(st, [L / 2, ys[0], H - 0.75], [L, 0.6, 0.5])  # duct over the first column row
        movables: list = []
        for j in range(ny - 1):  # racks or floor storage between the columns of each row
            for i in range(nx - 1):
                x0, x1 = xs[i] + c / 2 + 0.1, xs[i + 1] - c / 2 - 0.1
                if rng.random() < 0.7:
                    h = float(rng.uniform(RACK_HEIGHT[0], min(RACK_HEIGHT[1], H - 1.5)))
                    for side in (-1.0, 1.0):
                        y0 = ys[j] if side > 0 else ys[j] - RACK_HALF_DEPTH
                        ob.rack(st, rng, [x0, y0, 0.0], 0.0, x1 - x0, RACK_HALF_DEPTH - 0.05, h)
                else:
                    _floor_storage(st, movables, rng, x0, x1, ys[j] - RACK_HALF_DEPTH,
                                   ys[j] + RACK_HALF_DEPTH)
        zm = _mezzanine(st, movables, rng, L, W, H, ys[-1] - c / 2, sx)
        aisles = [j * sy for j in range(1, ny)]
        xa = (0.5 * sx - c / 2) / 2  # midway between the end wall and the end columns
        xb = L - xa
        way = []
        for k, y in enumerate(aisles):
            way += [(xa, y), (xb, y)] if k % 2 == 0 else [(xb, y), (xa, y)]
        path = densify(np.array(way))
        standing = [(x, y + side * (HALF_WIDTH + 0.9), 0.0) for y in aisles
                    for x in rng.uniform(sx, L - sx, size=3) for side in (-1, 1)]
        return SceneLayout(
            kind=self.name, seed=seed, static={"ground": floor.arrays(), "structure": st.arrays()},
            path=path, half_width=HALF_WIDTH, ground=flat_ground(0.0),
            clutter=Clutter(standing=np.array(standing), people=(0.05, 0.3),
                            movables=tuple(movables), shift=0.15),
            facts={"length": L, "width": W, "ceiling_z": H, "ceiling_band": CEILING_BAND,
                   "column_side": c, "column_spacing_x": sx, "column_spacing_y": sy,
                   "mezzanine_z": zm})


def _walls(mb, rng, L, W, H, sx, sy, nx, ny) -> None:
    """Four walls: dock doors (3-4 m x 4-5 m) and a personnel door in the long walls, a gate in
    each end wall, high window strips."""
    def openings(spacing, bays, docks):
        out = []
        doors = rng.choice(bays, size=min(docks, bays), replace=False)
        for k in doors:
            u = (k + 0.5) * spacing
            w = rng.uniform(3.0, 4.0)
            out.append((u - w / 2, u + w / 2, 0.0, rng.uniform(4.0, min(5.0, H - 1.0))))
        for k in sorted(set(range(bays)) - set(doors.tolist())):
            if rng.random() < 0.4:  # high windows
                u = (k + 0.5) * spacing
                out.append((u - spacing / 3, u + spacing / 3, H - 2.0, H - 0.8))
        return out

    h = WALL / 2
    ob.wall_with_openings(mb, (-WALL, -h), (L + WALL, -h), -SLAB, H,
                          _shift(openings(sx, nx, int(rng.integers(1, 4))), WALL), WALL)
    ob.wall_with_openings(mb, (-WALL, W + h), (L + WALL, W + h), -SLAB, H,
                          _shift(openings(sx, nx, 1), WALL), WALL)
    for x in (-h, L + h):
        ob.wall_with_openings(mb, (x, 0.0), (x, W), -SLAB, H, openings(sy, ny - 1, 1), WALL)


def _shift(openings, du):
    return [(a + du, b + du, zb, zt) for a, b, zb, zt in openings]


def _floor_storage(mb, movables, rng, x0, x1, y0, y1) -> None:
    """Pallet stacks (static) and loose crates (moved between visits) in a bay."""
    for x in np.arange(x0 + 0.7, x1 - 0.6, 1.4):
        if rng.random() < 0.6:
            h = rng.uniform(0.5, 2.5)
            ob.box(mb, [x, (y0 + y1) / 2, h / 2], [1.2, y1 - y0 - 0.2, h])
        elif rng.random() < 0.6:
            s = tuple(rng.uniform([0.5, 0.5, 0.4], [1.2, 1.2, 1.2]))
            movables.append(Movable("box", (x, (y0 + y1) / 2), 0.0,
                                    float(rng.uniform(0, np.pi)), s))


def _mezzanine(mb, movables, rng, L, W, H, y_edge, sx) -> float:
    """Deck over ``y >= y_edge`` at 3-3.6 m, railing, stairs along its edge, offices and racks
    under it, crates on it; returns the deck height."""
    zm = float(rng.uniform(*MEZZANINE_Z))
    ob.box(mb, [L / 2, (y_edge + W) / 2, zm - SLAB / 2], [L, W - y_edge, SLAB])
    run = zm / 0.18 * 0.28
    x_stair = None
    if L - sx - run - 1.0 > sx:
        x_stair = float(rng.uniform(sx, L - sx - run - 1.0))
        ob.stairs(mb, [x_stair, y_edge, 0.0], 0.0, 1.2, zm)
    for x0, x1 in ((0.0, x_stair), (x_stair + run, L)) if x_stair is not None else ((0.0, L),):
        ob.fence(mb, (x0, y_edge + 0.05), (x1, y_edge + 0.05), zm, RAILING, post_step=1.5)
    x = float(rng.uniform(0.5, 3.0))
    while x < L - 3.0:  # offices and racks under the deck, along the wall
        w = rng.uniform(3.0, 6.0)
        if rng.random() < 0.5:
            ob.box(mb, [x + w / 2, W - 2.0, 1.3], [w, 3.6, 2.6])
        else:
            ob.rack(mb, rng, [x, W - 1.0, 0.0], 0.0, w, 0.9, zm - 0.5)
        x += w + rng.uniform(0.5, 3.0)
    for _ in range(int(rng.integers(2, 6))):
        s = tuple(rng.uniform([0.6, 0.6, 0.5], [1.5, 1.5, 1.4]))
        movables.append(Movable("box", (float(rng.uniform(1.0, L - 1.0)),
                                        float(rng.uniform(y_edge + 1.5, W - 1.0))), zm,
                                float(rng.uniform(0, np.pi)), s))
    return zm
