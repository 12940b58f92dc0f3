"""Tests of the scene catalogue (featnet_jax/sim/scenes/): every kind builds, is deterministic by
seed, has its materials, puts its poses in free space on the ground, and its layout facts
(ceiling heights, corridor width) hold in the ray-cast geometry; a VLP-16 scan of each has a
plausible ground share. Tiny sizes: each scene builds in well under a second."""
from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from featnet_jax.sim import objects, world
from featnet_jax.sim.scenes import (SCENES, SceneLayout, material_shares, merge_meshes,
                                    mesh_digest, scene_of)
from featnet_jax.sim.scenes.base import GridGround, densify, path_poses, waves
from featnet_jax.sim.sensor_models import SENSORS
from featnet_jax.sim.sensors import MATERIALS, cast_scan

#: The catalogue's kinds at test sizes.
TINY = {
    "street": dataclasses.replace(SCENES["street"], route_length=40.0, margin=20.0),
    "indoor_hall": dataclasses.replace(SCENES["indoor_hall"], length=20.0, width=18.0),
    "corridor": dataclasses.replace(SCENES["corridor"], length=14.0, junctions=1),
    "parking_garage": dataclasses.replace(SCENES["parking_garage"], length=30.0, modules=1),
    "forest_path": dataclasses.replace(SCENES["forest_path"], length=25.0, reach=12.0),
    "campus_square": dataclasses.replace(SCENES["campus_square"], building_distance=(20.0, 30.0),
                                         buildings=(2, 3), furnished=15.0),
}
INDOOR = ("indoor_hall", "corridor", "parking_garage")
#: Materials of every layout's static meshes, and those a visit's transients must add.
STATIC = {"street": {"ground", "structure", "trunks"}, "indoor_hall": {"ground", "structure"},
          "corridor": {"ground", "structure"}, "parking_garage": {"ground", "structure"},
          "forest_path": {"ground", "trunks"}, "campus_square": {"ground", "structure", "trunks"}}
VISIT = {"street": {"vegetation", "transient"}, "indoor_hall": set(),
         "corridor": {"transient"}, "parking_garage": {"transient"},
         "forest_path": {"vegetation"}, "campus_square": {"vegetation", "transient"}}
#: Loose bounds of the ground share of one VLP-16 scan (the floor indoors; a street's is higher).
GROUND_SHARE = {"street": (0.1, 0.8), "indoor_hall": (0.02, 0.45), "corridor": (0.0, 0.15),
                "parking_garage": (0.02, 0.45), "forest_path": (0.1, 0.8),
                "campus_square": (0.1, 0.8)}
#: Nothing static lies within this distance of a pose's body (0.5-1.5 m above the ground), m:
#: more than half the widest column (0.6 m) or wall.
BODY_CLEARANCE = 0.35
BODY_HEIGHTS = (0.5, 1.0, 1.5)

UP, DOWN = np.array([0.0, 0.0, 1.0]), np.array([0.0, 0.0, -1.0])


@pytest.fixture(scope="module")
def layouts() -> dict[str, SceneLayout]:
    return {name: kind.build(3) for name, kind in TINY.items()}


def _cast(scene, origins, direction):
    origins = np.atleast_2d(origins).astype(np.float64)
    return scene.cast(origins, np.broadcast_to(direction, origins.shape).astype(np.float64))


def _free(scene, xyz: np.ndarray, ground_tol: float = 1e-3) -> np.ndarray:
    """``(n,)`` whether each place ``xyz (n, 3)`` is free for a platform: the ground
    (material) right below it, nothing static within :data:`BODY_CLEARANCE` of its body."""
    t, _, mat = _cast(scene, xyz + [0.0, 0.0, 1.0], DOWN)
    on_ground = (np.abs(t - 1.0) < ground_tol) & (mat == MATERIALS["ground"])
    body = np.stack([xyz + [0.0, 0.0, h] for h in BODY_HEIGHTS], 1).reshape(-1, 3)
    clearance = scene.scene.compute_distance(body.astype(np.float32)).numpy()
    return on_ground & (clearance.reshape(len(xyz), -1).min(1) > BODY_CLEARANCE)


def test_registry_follows_the_protocol():
    assert set(SCENES) == {"street", "indoor_hall", "corridor", "parking_garage", "forest_path",
                           "campus_square"}
    for name, kind in SCENES.items():
        assert kind.name == name and callable(kind.build)
        assert dataclasses.is_dataclass(kind)


@pytest.mark.parametrize("name", sorted(TINY))
def test_deterministic_by_seed(name, layouts):
    a, b = layouts[name], TINY[name].build(3)
    assert a.kind == name and a.seed == 3
    assert mesh_digest(a.static) == mesh_digest(b.static)
    np.testing.assert_array_equal(a.path, b.path)
    assert dict(a.facts) == dict(b.facts)
    np.testing.assert_array_equal(a.poses(np.random.default_rng(5), 4, 2.0),
                                  b.poses(np.random.default_rng(5), 4, 2.0))
    assert (mesh_digest(a.transients(np.random.default_rng(6)))
            == mesh_digest(b.transients(np.random.default_rng(6))))
    assert mesh_digest(TINY[name].build(4).static) != mesh_digest(a.static)


def test_street_is_the_world_unchanged(layouts):
    w = world.build_world(3, 40.0, 20.0)
    lay = layouts["street"]
    assert mesh_digest(lay.static) == mesh_digest(w.static)
    assert (mesh_digest(lay.transients(np.random.default_rng(1)))
            == mesh_digest(w.traversal_meshes(np.random.default_rng(1))))
    assert 38.0 <= lay.path_length <= 40.0


@pytest.mark.parametrize("name", sorted(TINY))
def test_materials(name, layouts):
    lay = layouts[name]
    static = {m for m, (_, t) in lay.static.items() if len(t)}
    assert static == STATIC[name]
    visit = {m for m, (_, t) in lay.transients(np.random.default_rng(0)).items() if len(t)}
    assert VISIT[name] <= visit <= set(MATERIALS)


@pytest.mark.parametrize("name", sorted(TINY))
def test_poses_stand_on_the_ground_in_free_space(name, layouts):
    lay = layouts[name]
    spacing = 2.0
    poses = lay.poses(np.random.default_rng(11), 6, spacing)
    assert poses.shape == (6, 4, 4)
    R = poses[:, :3, :3]
    np.testing.assert_allclose(R @ R.transpose(0, 2, 1), np.broadcast_to(np.eye(3), R.shape),
                               atol=1e-12)
    np.testing.assert_allclose(R[:, 2, 2], 1.0)  # level platform
    step = np.linalg.norm(np.diff(poses[:, :2, 3], axis=0), axis=1)
    assert (step > 0.5 * spacing).all() and (step < spacing + 0.5).all()
    scene = scene_of(lay)
    xyz = poses[:, :3, 3]
    assert _free(scene, xyz, ground_tol=0.05 if name == "street" else 1e-3).all()
    a, b = xyz[:-1] + [0, 0, 1.0], xyz[1:] + [0, 0, 1.0]  # the next pose is in sight: walkable
    t, _, _ = scene.cast(a, (b - a) / np.linalg.norm(b - a, axis=1, keepdims=True))
    assert (t > np.linalg.norm(b - a, axis=1)).all()


def test_free_space_check_catches_columns_and_walls(layouts):
    """The check of the poses fails for places inside a hall's columns or a corridor's walls."""
    hall = layouts["indoor_hall"].facts
    columns = np.array([[(i + 0.5) * hall["column_spacing_x"], (j + 0.5) * hall["column_spacing_y"],
                         0.0] for i in range(2) for j in range(2)])
    assert not _free(scene_of(layouts["indoor_hall"]), columns).any()
    w = layouts["corridor"].facts["corridor_width"]
    walls = np.array([[3.0, s * (w / 2 + 0.07), 0.0] for s in (-1, 1)])
    assert not _free(scene_of(layouts["corridor"]), walls).any()
    assert _free(scene_of(layouts["corridor"]), np.array([[3.0, 0.0, 0.0]])).all()


@pytest.mark.parametrize("name", INDOOR)
def test_ceiling_above_every_pose(name, layouts):
    lay = layouts[name]
    top, band = lay.facts["ceiling_z"], lay.facts["ceiling_band"]
    poses = lay.poses(np.random.default_rng(2), 8, 1.5)
    t, _, mat = _cast(scene_of(lay), poses[:, :3, 3] + [0.0, 0.0, 0.3], UP)
    z = poses[:, 2, 3] + 0.3 + t
    assert (mat == MATERIALS["structure"]).all()
    assert (z >= top - band - 1e-3).all() and (z <= top + 1e-3).all()
    assert abs(z.max() - top) < 1e-3  # the slab itself where nothing hangs


def test_garage_ceiling_is_low(layouts):
    facts = layouts["parking_garage"].facts
    assert 2.3 <= facts["ceiling_z"] <= 2.7 and facts["ceiling_band"] < 0.5
    assert 2.3 <= SCENES["parking_garage"].build(0).facts["ceiling_z"] <= 2.7


def test_corridor_width_between_the_walls(layouts):
    """Above the doors and the wall clutter the corridor walls are ``corridor_width`` apart at
    every pose but the junctions."""
    lay = layouts["corridor"]
    w, h = lay.facts["corridor_width"], lay.facts["ceiling_z"]
    assert 2.0 <= w <= 3.0
    z = (objects.DOOR_HEIGHT + h) / 2
    assert lay.facts["clutter_top"] < objects.DOOR_HEIGHT < z < h - lay.facts["ceiling_band"]
    poses = lay.poses(np.random.default_rng(4), 10, 1.2)
    origins = np.c_[poses[:, :2, 3], np.full(len(poses), z)]
    scene = scene_of(lay)
    left, _, _ = _cast(scene, origins, np.array([0.0, 1.0, 0.0]))
    right, _, _ = _cast(scene, origins, np.array([0.0, -1.0, 0.0]))
    across = left + right
    assert (across >= w - 1e-3).all()
    assert np.mean(np.abs(across - w) < 1e-3) >= 0.5


@pytest.mark.parametrize("name", sorted(TINY))
def test_vlp16_scan_ground_share(name, layouts):
    lay = layouts[name]
    rng = np.random.default_rng(8)
    scene = scene_of(lay, lay.transients(rng))
    shares, counts = [], []
    for pose in lay.poses(rng, 2, 3.0):
        scan = cast_scan(SENSORS["vlp16"], scene, pose, rng)
        shares.append(material_shares(scan.material))
        counts.append(len(scan.points))
    ground = float(np.mean([s["ground"] for s in shares]))
    print(f"{name}: {np.mean(counts):.0f} points, ground share {ground:.2f}")
    lo, hi = GROUND_SHARE[name]
    assert lo <= ground <= hi
    assert min(counts) > (15000 if name in INDOOR else 5000)
    if name == "forest_path":
        assert np.mean([s["trunks"] + s["vegetation"] for s in shares]) > 0.2


def test_path_poses_follow_a_straight_path():
    path = densify(np.array([[0.0, 0.0], [30.0, 0.0]]))
    rng = np.random.default_rng(0)
    poses = path_poses(path, lambda xy: 0.5 + 0.1 * np.asarray(xy)[:, 0], rng, 5, 3.0)
    np.testing.assert_allclose(np.abs(np.diff(poses[:, 0, 3])), 3.0, atol=1e-9)
    np.testing.assert_allclose(poses[:, 1, 3], 0.0)  # no lateral room
    np.testing.assert_allclose(poses[:, 2, 3], 0.5 + 0.1 * poses[:, 0, 3])
    heading = np.arctan2(poses[:, 1, 0], poses[:, 0, 0])
    forward = np.sign(np.diff(poses[:, 0, 3]))[0]
    ref = 0.0 if forward > 0 else np.pi
    assert (np.abs(np.angle(np.exp(1j * (heading - ref)))) < np.radians(15)).all()
    with pytest.raises(ValueError, match="need 60.0 m of path"):
        path_poses(path, lambda xy: np.zeros(len(xy)), rng, 21, 3.0)


def test_grid_ground_interpolates_its_mesh():
    from featnet_jax.sim.sensors import Scene

    rng = np.random.default_rng(1)
    grid = GridGround.sample(waves(rng, 4, (2.0, 6.0), (0.1, 0.5)), (-5, -5), (5, 5), 0.7)
    scene = Scene({"ground": grid.mesh()})
    xy = rng.uniform(-4.5, 4.5, size=(200, 2))
    t, _, _ = _cast(scene, np.c_[xy, np.full(len(xy), 10.0)], DOWN)
    np.testing.assert_allclose(grid(xy), 10.0 - t, atol=1e-4)


def test_merge_meshes_keeps_every_triangle():
    a, b = objects.MeshBuilder(), objects.MeshBuilder()
    objects.box(a, [0, 0, 0], [1, 1, 1])
    objects.cylinder(b, [3, 0, 0], 0.5, 2.0)
    objects.box(b, [0, 5, 0], [2, 1, 1])
    va, ta = a.arrays()
    vb, tb = b.arrays()
    merged = merge_meshes({"structure": (va, ta)}, {"structure": (vb, tb), "ground": (va, ta)})
    v, t = merged["structure"]
    np.testing.assert_array_equal(v[t], np.concatenate([va[ta], vb[tb]]))
    np.testing.assert_array_equal(merged["ground"][0][merged["ground"][1]], va[ta])
    with pytest.raises(KeyError, match="not one of"):
        merge_meshes({"glass": (va, ta)})
