"""The simulator's scene catalogue: ``SCENES`` maps a name to a :class:`SceneKind` (frozen
dataclasses; change a size with ``dataclasses.replace``). ``kind.build(seed)`` gives a
:class:`SceneLayout`: ``layout.poses(rng, n, spacing_m)``, ``layout.transients(rng)``,
``scene_of(layout, transients)`` for ``sensors.cast_scan``. The ``make_synthetic`` presets do
not use it (their streets are ``world.build_world``, which ``street`` wraps unchanged)."""
from __future__ import annotations

from featnet_jax.sim.scenes.base import (Clutter, Foliage, Meshes, Movable, SceneKind,
                                         SceneLayout, Transients, material_shares, merge_meshes,
                                         mesh_digest, scene_of)
from featnet_jax.sim.scenes.campus_square import CampusSquare
from featnet_jax.sim.scenes.corridor import Corridor
from featnet_jax.sim.scenes.forest_path import ForestPath
from featnet_jax.sim.scenes.indoor_hall import IndoorHall
from featnet_jax.sim.scenes.parking_garage import ParkingGarage
from featnet_jax.sim.scenes.street import Street

SCENES: dict[str, SceneKind] = {
    "street": Street(),
    "indoor_hall": IndoorHall(),
    "corridor": Corridor(),
    "parking_garage": ParkingGarage(),
    "forest_path": ForestPath(),
    "campus_square": CampusSquare(),
}

__all__ = ["SCENES", "SceneKind", "SceneLayout", "Transients", "Clutter", "Movable", "Foliage",
           "Meshes", "scene_of", "merge_meshes", "mesh_digest", "material_shares",
           "Street", "IndoorHall", "Corridor", "ParkingGarage", "ForestPath", "CampusSquare"]
