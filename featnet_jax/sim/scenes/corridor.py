"""An office floor: a straight corridor 2-3 m wide with rooms on both sides (a door each, desks,
chairs, cabinets, windows in the outer walls), side corridors at junctions leading to the
outer walls, a suspended ceiling with flush lights, wall clutter (radiators, notice boards,
extinguishers, benches) no deeper than :data:`CLUTTER_DEPTH`.

Frame: the corridor runs along x from 0 to ``length``, its walls' faces at ``y = +-width / 2``;
floor at z = 0. The path is the corridor's centre line. Between visits chairs and boxes move
and doors open or close (closed doors are transient panels in the door openings).
"""
from __future__ import annotations

import dataclasses

import numpy as np

from featnet_jax.sim import objects as ob
from featnet_jax.sim.scenes.base import (PERSON_RADIUS, Clutter, Movable, SceneLayout, densify,
                                          flat_ground)

#: Stream of the kind's generator (``default_rng([seed, STREAM])``).
STREAM = 102
#: Partition wall (drywall) and outer wall thickness, m; floor / ceiling slab, m.
WALL = 0.15
OUTER_WALL = 0.3
SLAB = 0.3
#: Door openings: 0.9-1.0 m wide, ``objects.DOOR_HEIGHT`` (2.1 m) high.
DOOR_WIDTH = (0.9, 1.0)
#: Nothing fixed to the corridor walls sticks out further than this, m, or rises above 2.0 m.
CLUTTER_DEPTH = 0.35
CLUTTER_TOP = 2.0
#: Flush ceiling lights hang this far below the ceiling, m (the ceiling band).
CEILING_BAND = 0.05
#: The poses keep this much room to the wall clutter, m.
CLEARANCE = 0.4
#: Junctions are at least this far apart and from the corridor's ends, m.
JUNCTION_GAP = 6.0


@dataclasses.dataclass(frozen=True)
class Corridor:
    """Sizes (m): corridor ``length``, width / ceiling height / room depth / room width drawn
    from the ranges, up to ``junctions`` side corridors."""
    name: str = "corridor"
    length: float = 40.0
    width: tuple = (2.0, 3.0)
    height: tuple = (2.6, 3.2)
    room_depth: tuple = (4.0, 6.0)
    room_width: tuple = (3.0, 6.0)
    junctions: int = 2

    def build(self, seed: int) -> SceneLayout:
        rng = np.random.default_rng([seed, STREAM])
        L = float(self.length)
        w, h, D = (float(rng.uniform(*r)) for r in (self.width, self.height, self.room_depth))
        if L < 2 * JUNCTION_GAP:
            raise ValueError(f"{self.name}: length {L:g} m is below {2 * JUNCTION_GAP:g} m")
        floor, st = ob.MeshBuilder(), ob.MeshBuilder()
        reach = w / 2 + WALL + D + OUTER_WALL
        ob.box(floor, [L / 2, 0.0, -SLAB / 2], [L + 2 * OUTER_WALL, 2 * reach, SLAB])
        ob.box(st, [L / 2, 0.0, h + SLAB / 2], [L + 2 * OUTER_WALL, 2 * reach, SLAB])
        for x in np.arange(1.5, L - 1.0, rng.uniform(2.5, 4.0)):  # flush lights
            ob.box(st, [x, 0.0, h - CEILING_BAND / 2], [1.2, 0.6, CEILING_BAND])
        junctions = _junctions(rng, L, w, self.junctions)
        movables: list = []
        for side in (-1.0, 1.0):
            gaps = [(x - w / 2 - WALL, x + w / 2 + WALL) for x, s in junctions if s == side]
            _side(st, movables, rng, L, w, h, D, side, gaps)
        for x in (-OUTER_WALL / 2, L + OUTER_WALL / 2):  # end walls, a fire door at the corridor
            door = rng.random() < 0.5
            ob.wall_with_openings(st, (x, -reach), (x, reach), -SLAB, h,
                                  [(reach - 0.5, reach + 0.5, 0.0, ob.DOOR_HEIGHT)] if door else [],
                                  OUTER_WALL)
        _wall_clutter(st, rng, L, w, [x for x, _ in junctions])
        standing = [(x, s * (w / 2 - PERSON_RADIUS), 0.0)  # against the walls
                    for x in rng.uniform(1.0, L - 1.0, size=4) for s in (-1, 1)]
        half = max(0.0, w / 2 - CLUTTER_DEPTH - CLEARANCE)
        return SceneLayout(
            kind=self.name, seed=seed, static={"ground": floor.arrays(), "structure": st.arrays()},
            path=densify(np.array([(0.8, 0.0), (L - 0.8, 0.0)])), half_width=half,
            ground=flat_ground(0.0),
            clutter=Clutter(standing=np.array(standing), people=(0.0, 0.4),
                            movables=tuple(movables), presence=0.9, shift=0.3, turn_deg=40.0,
                            closed_doors=(0.2, 0.8)),
            facts={"length": L, "corridor_width": w, "ceiling_z": h, "ceiling_band": CEILING_BAND,
                   "room_depth": D, "door_height": ob.DOOR_HEIGHT, "clutter_top": CLUTTER_TOP,
                   "junctions": float(len(junctions))})


def _junctions(rng, L, w, count) -> list:
    """``[(x, side)]`` of side corridors, at least :data:`JUNCTION_GAP` m apart and from the
    ends."""
    out: list = []
    for _ in range(count * 10):
        if len(out) == count:
            break
        x = float(rng.uniform(JUNCTION_GAP, L - JUNCTION_GAP))
        if all(abs(x - xo) >= JUNCTION_GAP for xo, _ in out):
            out.append((x, float(rng.choice([-1.0, 1.0]))))
    return sorted(out)


def _side(mb, movables, rng, L, w, h, D, side, gaps) -> None:
    """One side of the corridor: its wall with doors and junction gaps, rooms (partitions,
    windows, furniture) and the side corridors' ends."""
    y_wall = side * (w / 2 + WALL / 2)
    y_room0, y_room1 = side * (w / 2 + WALL), side * (w / 2 + WALL + D)
    y_outer = side * (w / 2 + WALL + D + OUTER_WALL / 2)
    openings = [(a + OUTER_WALL, b + OUTER_WALL, 0.0, h) for a, b in gaps]
    windows = []
    bounds = [0.0]
    for a, b in gaps:
        bounds += [a, b]
    bounds.append(L)
    for a, b in zip(bounds[::2], bounds[1::2]):  # stretches between junctions, cut into rooms
        x = a
        while b - x > 2.0:
            r = float(rng.uniform(3.0, 6.0))
            x1 = b if b - (x + r) < 2.0 else x + r
            dw = float(rng.uniform(*DOOR_WIDTH))
            u = float(rng.uniform(x + 0.3, x1 - 0.3 - dw))
            openings.append((u + OUTER_WALL, u + dw + OUTER_WALL, 0.0, ob.DOOR_HEIGHT))
            movables.append(Movable("door", (u + dw / 2, y_wall), 0.0, 0.0, (dw, 0.04, 2.05)))
            if x1 < b:
                ob.wall(mb, (x1, y_room0), (x1, y_room1), 0.0, h, WALL)
            n_win = int(rng.integers(1, 3))
            for k in range(n_win):
                ww = float(rng.uniform(0.6, 1.0)) * ((x1 - x) / (n_win + 1) - 0.3)
                uc = x + (x1 - x) * (k + 1) / (n_win + 1)
                windows.append((uc - ww / 2 + OUTER_WALL, uc + ww / 2 + OUTER_WALL, 0.9, 2.2))
            _furnish(mb, movables, rng, x, x1, y_room0, y_room1, side)
            x = x1
    for a, b in gaps:  # the side corridor ends in a window or a door in the outer wall
        sill = 0.0 if rng.random() < 0.5 else 0.9
        windows.append((a + WALL + OUTER_WALL, b - WALL + OUTER_WALL, sill, 2.2))
        for x in (a + WALL / 2, b - WALL / 2):
            ob.wall(mb, (x, side * w / 2), (x, y_room1), 0.0, h, WALL)
    ob.wall_with_openings(mb, (-OUTER_WALL, y_wall), (L + OUTER_WALL, y_wall), -SLAB, h,
                          openings, WALL)
    ob.wall_with_openings(mb, (-OUTER_WALL, y_outer), (L + OUTER_WALL, y_outer), -SLAB, h,
                          windows, OUTER_WALL)


def _furnish(mb, movables, rng, x0, x1, y0, y1, side) -> None:
    """Desks, chairs (moved between visits), cabinets along the partitions, boxes."""
    depth = abs(y1 - y0)
    inward = side  # +y rooms extend to +y
    yc = (y0 + y1) / 2
    if rng.random() < 0.3 and x1 - x0 > 3.5:  # meeting room
        ob.desk(mb, [(x0 + x1) / 2, yc, 0.0], 0.0, (min(3.0, x1 - x0 - 1.6), 1.2, 0.74))
        for dx in np.arange(-1.0, 1.01, 0.8):
            for s in (-1, 1):
                movables.append(Movable("chair", ((x0 + x1) / 2 + dx, yc + s * 1.0), 0.0,
                                        float(-s * np.pi / 2)))
    else:
        for k in range(int((x1 - x0 - 0.4) // 1.8)):
            xd = x0 + 0.3 + 0.9 + 1.8 * k
            yd = y1 - inward * 0.5  # desks against the outer wall
            ob.desk(mb, [xd, yd, 0.0], 0.0, (1.6, 0.8, 0.74))
            movables.append(Movable("chair", (xd, yd - inward * 0.8), 0.0,
                                    float(np.pi / 2 * inward)))
    if depth > 2.5:
        for x in (x0 + 0.3, x1 - 0.3):  # cabinets and shelves along the partitions
            if rng.random() < 0.6:
                hc = float(rng.uniform(0.8, 2.0))
                ob.box(mb, [x + (0.1 if x < (x0 + x1) / 2 else -0.1), yc, hc / 2], [0.45, 1.2, hc])
    if rng.random() < 0.5:
        s = tuple(rng.uniform([0.3, 0.3, 0.3], [0.7, 0.7, 0.6]))
        movables.append(Movable("box", (float(rng.uniform(x0 + 0.5, x1 - 0.5)), yc), 0.0,
                                float(rng.uniform(0, np.pi)), s))


def _wall_clutter(mb, rng, L, w, junction_x) -> None:
    """Radiators, notice boards, extinguishers and benches on the corridor walls, none deeper
    than :data:`CLUTTER_DEPTH` or above :data:`CLUTTER_TOP`, none across a junction."""
    for side in (-1.0, 1.0):
        x = float(rng.uniform(0.5, 3.0))
        while x < L - 1.5:
            if all(abs(x - xj) > w / 2 + 1.5 for xj in junction_x):
                face = side * w / 2
                u = rng.random()
                if u < 0.3:    # radiator
                    ob.box(mb, [x + 0.5, face - side * 0.06, 0.45], [1.0, 0.1, 0.6])
                elif u < 0.55:  # notice board
                    ob.box(mb, [x + 0.6, face - side * 0.015, 1.5], [1.2, 0.03, 0.9])
                elif u < 0.7:   # extinguisher
                    ob.cylinder(mb, [x, face - side * 0.12, 0.6], 0.09, 0.55, 8)
                elif u < 0.85:  # bench
                    d = CLUTTER_DEPTH - 0.02
                    ob.box(mb, [x + 0.8, face - side * d / 2, 0.44], [1.6, d, 0.05])
                    ob.box(mb, [x + 0.8, face - side * d / 2, 0.21], [1.4, d - 0.1, 0.42])
            x += float(rng.uniform(2.0, 5.0))
