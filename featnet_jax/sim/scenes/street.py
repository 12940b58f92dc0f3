"""The streets of today as one kind of the catalogue: ``world.build_world`` and its route,
unchanged (the ``make_synthetic`` presets build the same worlds)."""
from __future__ import annotations

import dataclasses

import numpy as np

from featnet_jax.sim import world as wd
from featnet_jax.sim.scenes.base import Meshes, SceneLayout, arclength

#: Lateral room of a drive, as ``trajectory.make_drive``: the lane offset stays this far inside
#: the kerbs, m.
LANE_MARGIN = 2.5


@dataclasses.dataclass(frozen=True, eq=False)
class _WorldTransients:
    """A drive's transients: ``World.traversal_meshes`` (parked cars and vans, pedestrians,
    re-sampled foliage)."""
    world: wd.World

    def meshes(self, rng: np.random.Generator) -> Meshes:
        return self.world.traversal_meshes(rng)


@dataclasses.dataclass(frozen=True)
class Street:
    """Urban, suburban and park stretches along a drive route (``sim/world.py``).

    Attributes:
      route_length: the drivable stretch, m (the path); ``margin``: world built beyond both of
        its ends, m (``world.build_world``'s margin).
    """
    name: str = "street"
    route_length: float = 200.0
    margin: float = 60.0

    def build(self, seed: int) -> SceneLayout:
        w = wd.build_world(seed, self.route_length, self.margin)
        s = arclength(w.route.xy)
        inner = (s >= self.margin) & (s <= self.margin + self.route_length)
        return SceneLayout(
            kind=self.name, seed=seed, static=dict(w.static), path=w.route.xy[inner].copy(),
            half_width=max(0.0, w.route.half_width - LANE_MARGIN), ground=w.terrain.height,
            clutter=_WorldTransients(w),
            facts={"route_length": self.route_length, "road_half_width": w.route.half_width})
