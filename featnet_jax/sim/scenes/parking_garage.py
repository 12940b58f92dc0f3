"""An underground or multi-storey car park level: a low ceiling slab (2.3-2.7 m clear) with
down-stand beams, pipes and lights, a regular grid of columns between back-to-back stalls,
driving aisles, a ramp up through an opening in the slab, perimeter walls with vents, wheel
stops; parked cars change between visits.

Frame: the level is ``[0, length] x [0, width]`` at z = 0; ``modules`` double-loaded aisles run
along x (stall row, aisle, stall row), the ramp lies in a strip along the far long wall. The
path is a serpentine through the aisles, joined by the end aisles.
"""
from __future__ import annotations

import dataclasses

import numpy as np

from featnet_jax.sim import objects as ob
from featnet_jax.sim.scenes.base import Clutter, SceneLayout, densify, flat_ground

#: Stream of the kind's generator (``default_rng([seed, STREAM])``).
STREAM = 103
#: Slab and wall thickness, m.
SLAB = 0.3
WALL = 0.3
#: Stall depth, m, stall width range, m, stalls between two columns (European car park design:
#: 2.4-2.7 x 5.0 m stalls, 6-7 m aisles, columns every 3 stalls).
STALL_DEPTH = 5.0
STALL_WIDTH = (2.4, 2.7)
STALLS_PER_BAY = 3
AISLE_WIDTH = (6.0, 7.0)
#: Width of the driving aisles at both ends (no stalls, no columns), m.
END_AISLE = 6.5
COLUMN_SIDE = (0.4, 0.6)
#: Down-stand beams, pipes and lights hang within this band under the slab, m.
BEAM_DEPTH = 0.3
CEILING_BAND = 0.4
#: Ramp: width, m, and slope (car park ramps: 12-16 %).
RAMP_WIDTH = 3.6
RAMP_SLOPE = (0.12, 0.16)
#: Parapet of the level above, m; low wall between the last stalls and the ramp, m.
PARAPET = 1.1
RAMP_WALL = 1.0
#: Lateral room of the poses in the aisles, m.
HALF_WIDTH = 1.0


@dataclasses.dataclass(frozen=True)
class ParkingGarage:
    """Sizes: the level's ``length`` (m) along the aisles, ``modules`` double-loaded aisles
    (the width follows), clear ``ceiling`` height range (m)."""
    name: str = "parking_garage"
    length: float = 60.0
    modules: int = 2
    ceiling: tuple = (2.3, 2.7)

    def build(self, seed: int) -> SceneLayout:
        rng = np.random.default_rng([seed, STREAM])
        L = float(self.length)
        h = float(rng.uniform(*self.ceiling))
        a = float(rng.uniform(*AISLE_WIDTH))
        sw = float(rng.uniform(*STALL_WIDTH))
        module = 2 * STALL_DEPTH + a
        bay = STALLS_PER_BAY * sw
        nb = int((L - 2 * END_AISLE) // bay)
        if nb < 1 or self.modules < 1:
            raise ValueError(f"{self.name}: length {L:g} m and {self.modules} modules leave no bay "
                             f"of {bay:.1f} m between the {END_AISLE} m end aisles")
        e = (L - nb * bay) / 2  # end aisles, equal
        y_ramp = self.modules * module          # low wall between the last stalls and the ramp
        W = y_ramp + WALL + RAMP_WIDTH
        c = float(rng.uniform(*COLUMN_SIDE))
        floor, st = ob.MeshBuilder(), ob.MeshBuilder()
        ob.box(floor, [L / 2, W / 2, -SLAB / 2], [L + 2 * WALL, W + 2 * WALL, SLAB])
        top = h + SLAB
        slope = max(float(rng.uniform(*RAMP_SLOPE)), top / (L - e - 1.0))
        run = top / slope
        x_open = e + 0.3 * run  # the slab is open over the upper 70 % of the ramp
        _slab(st, L, W, y_ramp + WALL, x_open, e + run, h)
        ramp = np.array([[e, y_ramp + WALL], [e + run, y_ramp + WALL], [e + run, W], [e, W]])
        ob.prism(floor, ramp, np.array([0, top, top, 0]) - SLAB, np.array([0, top, top, 0]))
        ob.wall(st, (0.0, y_ramp + WALL / 2), (L, y_ramp + WALL / 2), 0.0, RAMP_WALL, WALL)
        _perimeter(st, rng, L, W, h, e, bay, nb)
        xs = e + bay * np.arange(nb + 1)
        lines = module * np.arange(self.modules + 1)   # column lines (backs of the stall rows)
        for y in lines:
            for x in xs:
                ob.box(st, [x, min(max(y, c / 2), y_ramp - c / 2), h / 2], [c, c, h])
        for x in xs:  # down-stand beams across the level on the column lines
            ob.box(st, [x, y_ramp / 2, h - BEAM_DEPTH / 2], [0.4, y_ramp, BEAM_DEPTH])
        parking, standing = [], []
        aisles = []
        for m in range(self.modules):
            y0 = m * module
            ya = y0 + STALL_DEPTH + a / 2
            aisles.append(ya)
            for x in np.arange(e + 3.0, L - e, 6.0):  # lights over the aisle
                ob.box(st, [x, ya, h - 0.05], [1.2, 0.15, 0.1])
            for yp in (y0 + 1.0, y0 + module - 1.0):  # pipes over the stalls
                ob.log(st, (0.0, yp, h - 0.2), (L, yp, h - 0.2), 0.08)
            for row, (yb, yaw) in enumerate(((y0, -np.pi / 2), (y0 + module, np.pi / 2))):
                inward = 1.0 if row == 0 else -1.0   # from the stall's back towards the aisle
                for k in range(nb * STALLS_PER_BAY):
                    x = e + (k + 0.5) * sw
                    ob.box(st, [x, yb + inward * 0.6, 0.05], [1.6, 0.15, 0.1])  # wheel stop
                    parking.append((x, yb + inward * (STALL_DEPTH / 2 + 0.2), yaw, 0.0))
                for x in rng.uniform(e, L - e, size=2):
                    standing.append((x, yb + inward * (STALL_DEPTH + 0.4), 0.0))
        xa = e / 2
        way = []
        for k, y in enumerate(aisles):
            way += [(xa, y), (L - xa, y)] if k % 2 == 0 else [(L - xa, y), (xa, y)]
        return SceneLayout(
            kind=self.name, seed=seed, static={"ground": floor.arrays(), "structure": st.arrays()},
            path=densify(np.array(way)), half_width=HALF_WIDTH, ground=flat_ground(0.0),
            clutter=Clutter(parking=np.array(parking, dtype=np.float64).reshape(-1, 4),
                            occupancy=(0.3, 0.95), van_share=0.0,
                            standing=np.array(standing).reshape(-1, 3), people=(0.0, 0.3)),
            facts={"length": L, "width": W, "ceiling_z": h, "ceiling_band": CEILING_BAND,
                   "aisle_width": a, "stall_width": sw, "column_spacing": bay, "column_side": c,
                   "ramp_slope": slope, "end_aisle": e})


def _slab(mb, L, W, y_strip, x_open0, x_open1, h) -> None:
    """The ceiling slab over ``[0, L] x [0, W]`` at ``h``, open over ``[x_open0, x_open1] x
    [y_strip, W]`` (the ramp), with the upper level's parapets."""
    t = WALL
    z = h + SLAB / 2
    ob.box(mb, [L / 2, y_strip / 2, z], [L + 2 * t, y_strip + 2 * t, SLAB])
    s = W - y_strip
    ob.box(mb, [x_open0 / 2 - t / 2, y_strip + s / 2, z], [x_open0 + t, s + 2 * t, SLAB])
    ob.box(mb, [(x_open1 + L + t) / 2, y_strip + s / 2, z], [L + t - x_open1, s + 2 * t, SLAB])
    zt = h + SLAB
    corners = [(-t / 2, -t / 2), (L + t / 2, -t / 2), (L + t / 2, W + t / 2), (-t / 2, W + t / 2)]
    for p0, p1 in zip(corners, corners[1:] + corners[:1]):
        ob.wall(mb, p0, p1, zt + 0.3, PARAPET, t)
    ob.wall(mb, (x_open0, y_strip - t / 2), (x_open1, y_strip - t / 2), zt + 0.3, PARAPET, t)


def _perimeter(mb, rng, L, W, h, e, bay, nb) -> None:
    """Perimeter walls with vents (0.6 m high under the slab) in some bays and the vehicle
    entrance of the ramp strip's end wall."""
    t = WALL

    def vents(offset):
        out = []
        for k in range(nb):
            if rng.random() < 0.4:
                u = offset + e + (k + 0.5) * bay
                out.append((u - bay / 3, u + bay / 3, h - 0.8, h - 0.2))
        return out

    ob.wall_with_openings(mb, (-t, -t / 2), (L + t, -t / 2), -SLAB, h, vents(t), t)
    ob.wall_with_openings(mb, (-t, W + t / 2), (L + t, W + t / 2), -SLAB, h, vents(t), t)
    door = float(rng.uniform(1.0, W - 2.0))   # a personnel door in one end wall
    ob.wall_with_openings(mb, (-t / 2, 0.0), (-t / 2, W), -SLAB, h,
                          [(door, door + 1.0, 0.0, ob.DOOR_HEIGHT)], t)
    ob.wall_with_openings(mb, (L + t / 2, 0.0), (L + t / 2, W), -SLAB, h, (), t)
