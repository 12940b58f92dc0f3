"""Tests of the simulator's sensors (featnet_jax/sim/sensors.py, featnet_jax/sim/sensor_models/):
beam patterns, mounting, determinism by seed, range limits, noise and dropout."""
from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from featnet_jax.sim import objects, sensors
from featnet_jax.sim.sensor_models import SENSORS
from featnet_jax.sim.sensor_models.rosette import Rosette
from featnet_jax.sim.sensor_models.terrestrial import Terrestrial
from featnet_jax.sim.sensors import Mount, cast_scan, remount

#: Datasheet vertical fields (top, bottom elevation, deg) and channels of the spinning sensors.
SPINNING = {"vlp16": (15.0, -15.0, 16), "hdl32e": (10.67, -30.67, 32), "hdl64e": (2.0, -24.9, 64),
            "os1_64": (22.5, -22.5, 64), "os1_128": (22.5, -22.5, 128), "os0_128": (45.0, -45.0, 128)}


def _elevations(d):
    return np.degrees(np.arcsin(np.clip(d[:, 2], -1, 1)))


def _room(half=5.0, floor=0.0, height=6.0):
    """Closed box room: floor at ``floor``, walls ``half`` m from the origin (x and y)."""
    mb = objects.MeshBuilder()
    t = 0.3
    slab = np.array([[-half - t, -half - t], [half + t, -half - t], [half + t, half + t], [-half - t, half + t]])
    objects.prism(mb, slab, floor - t, floor)  # floor
    objects.prism(mb, slab, floor + height, floor + height + t)  # ceiling
    for q in ([[half, -half], [half + t, -half], [half + t, half], [half, half]],
              [[-half - t, -half], [-half, -half], [-half, half], [-half - t, half]],
              [[-half, half], [half, half], [half, half + t], [-half, half + t]],
              [[-half, -half - t], [half, -half - t], [half, -half], [-half, -half]]):
        objects.prism(mb, np.array(q), floor, floor + height)
    return sensors.Scene({"structure": mb.arrays()})


def _wall(x=5.0):
    """One large wall facing the origin at distance ``x`` m along +x."""
    mb = objects.MeshBuilder()
    objects.prism(mb, np.array([[x, -50], [x + 0.5, -50], [x + 0.5, 50], [x, 50]]), -50, 50)
    return sensors.Scene({"structure": mb.arrays()})


def test_registry_follows_the_protocol():
    rng = np.random.default_rng(0)
    for name, s in SENSORS.items():
        if isinstance(s, Terrestrial):
            s = dataclasses.replace(s, step_deg=2.0)
        d = s.pattern(rng)
        assert d.ndim == 2 and d.shape[1] == 3 and len(d) > 100, name
        np.testing.assert_allclose(np.linalg.norm(d, axis=1), 1.0, atol=1e-9, err_msg=name)
        assert 0 < s.min_range < s.max_range and s.noise_std > 0 and 0 <= s.dropout < 1, name
        assert isinstance(s.mount, Mount)


@pytest.mark.parametrize("name", sorted(SPINNING))
def test_spinning_beam_pattern(name):
    top, bottom, channels = SPINNING[name]
    s = SENSORS[name]
    d = s.pattern(np.random.default_rng(0))
    el = np.unique(np.round(_elevations(d), 6))
    assert len(el) == channels
    assert abs(el.max() - top) < 1e-3 and abs(el.min() - bottom) < 1e-3
    np.testing.assert_allclose(np.diff(el), (top - bottom) / (channels - 1), atol=1e-5)  # uniform
    az = np.sort(np.degrees(np.arctan2(d[:, 1], d[:, 0])) % 360)
    gaps = np.diff(az)
    columns = 1 + int((gaps > s.az_step_deg / 2).sum())
    assert columns == int(np.ceil(360 / s.az_step_deg - 1e-9)) and len(d) == channels * columns
    assert gaps.max() < s.az_step_deg + 1e-6 and 360 - az.max() < s.az_step_deg + 1e-6  # a revolution


def test_pushbroom_pattern_mounted_is_its_beams():
    pb = SENSORS["sick_lms151"]
    d = pb.pattern(np.random.default_rng(0))
    assert len(d) == 541 and np.allclose(d[:, 0], 0.0)  # the sensor's y-z plane
    np.testing.assert_allclose(d @ pb.mount.rotation().T, pb.beam_dirs(), atol=1e-12)


def _coverage(d, cell_deg=0.5):
    """Share of the 38.4 deg disc's ``cell_deg`` cells that a ray falls in."""
    th = np.degrees(np.arccos(np.clip(d[:, 0], -1, 1)))
    yz = d[:, 1:] / np.maximum(np.linalg.norm(d[:, 1:], axis=1, keepdims=True), 1e-12) * th[:, None]
    cells = np.unique(np.floor(yz / cell_deg).astype(int), axis=0)
    return len(cells) / (np.pi * 19.2 ** 2 / cell_deg ** 2)


def test_rosette_field_and_integration():
    r = SENSORS["livox_mid40"]
    short = r.pattern(np.random.default_rng(0))
    long = dataclasses.replace(r, integration_s=1.0).pattern(np.random.default_rng(0))
    for d in (short, long):
        th = np.degrees(np.arccos(np.clip(d[:, 0], -1, 1)))
        assert th.max() <= 38.4 / 2 + 1e-6 and th.max() > 38.4 / 2 - 0.05  # circular 38.4 deg field
    assert len(short) == 10_000 and len(long) == 100_000
    n_short = len(np.unique(np.round(short, 5), axis=0))
    n_long = len(np.unique(np.round(long, 5), axis=0))
    assert n_long > 5 * n_short  # non-repetitive: new directions all the time
    c_short, c_long = _coverage(short), _coverage(long)
    assert c_short < 0.6 and c_long > 0.9 and c_long > 2 * c_short


def test_terrestrial_panorama():
    t = Terrestrial(step_deg=1.0)
    d = t.pattern()
    el = _elevations(d)
    assert abs(el.min() - (90 - 300 / 2)) < 1e-6 and abs(el.max() - 90) < 1e-6  # 300 deg vertical
    az = np.degrees(np.arctan2(d[:, 1], d[:, 0])) % 360
    assert len(np.unique(np.round(az[np.abs(el) < 80], 6))) == 360  # 360 deg horizontal
    assert len(np.unique(np.round(el, 6))) == 151
    # rays of ~1 deg fill the panorama: every direction above -59 deg has a ray within 1 deg
    probe = np.random.default_rng(1).normal(size=(2000, 3))
    probe /= np.linalg.norm(probe, axis=1, keepdims=True)
    probe = probe[_elevations(probe) > -59]
    assert np.degrees(np.arccos(np.clip((probe @ d.T).max(1), -1, 1))).max() < 1.0


def test_mount_tilt_rotates_the_pattern():
    d = SENSORS["vlp16"].pattern(None)
    az = np.degrees(np.arctan2(d[:, 1], d[:, 0]))
    for mount, a, shift in ((Mount(pitch_deg=10.0), 0.0, 10.0), (Mount(pitch_deg=10.0), 180.0, -10.0),
                            (Mount(roll_deg=-6.0), 90.0, -6.0), (Mount(roll_deg=-6.0), -90.0, 6.0)):
        w = d @ mount.rotation().T
        col = np.abs((az - a + 180) % 360 - 180) < 1e-6
        assert col.sum() == 16
        np.testing.assert_allclose(_elevations(w[col]), _elevations(d[col]) + shift, atol=1e-6)
    s = remount(SENSORS["vlp16"], Mount((0.0, 0.0, 1.5), pitch_deg=10.0, roll_deg=-6.0))
    assert s.mount == Mount((0.0, 0.0, 1.5), 10.0, -6.0)
    with pytest.raises(ValueError, match="z axis"):
        remount(SENSORS["vlp16"], Mount((1.0, 0.0, 1.5)))
    with pytest.raises(ValueError, match="mount_z"):
        remount(SENSORS["sick_lms151"], Mount((0.0, 0.0, 1.5)))
    # ray-cast from 1.5 m, tilted: the floor's returns lie at z = 0 in the world
    scan = cast_scan(s, _room(), np.eye(4), np.random.default_rng(0))
    assert abs(scan.origin[2] - 1.5) < 1e-12
    wp = scan.world_points()
    floor = (np.abs(wp[:, :2]).max(1) < 4.5) & (wp[:, 2] < 1.0)  # away from the walls (5 m)
    assert floor.sum() > 500 and np.abs(wp[floor, 2]).max() < 0.2


def test_random_mount_ranges():
    ms = [Mount.random(np.random.default_rng(i)) for i in range(200)]
    h = np.array([m.height for m in ms])
    tilt = np.array([[m.pitch_deg, m.roll_deg] for m in ms])
    assert h.min() >= 1.2 and h.max() <= 2.5 and h.max() - h.min() > 1.0
    assert np.abs(tilt).max() <= 10.0 and np.abs(tilt).max() > 8.0
    assert Mount.random(np.random.default_rng(3)) == Mount.random(np.random.default_rng(3))


@pytest.mark.parametrize("name", ["vlp16", "livox_mid40"])
def test_same_seed_same_scan(name):
    s = SENSORS[name]
    scene = _room()
    pose = np.eye(4)
    a, b, c = (cast_scan(s, scene, pose, np.random.default_rng(k)).points for k in (7, 7, 8))
    np.testing.assert_array_equal(a, b)
    assert a.shape != c.shape or not np.array_equal(a, c)
    if name == "livox_mid40":  # the pattern itself follows the seed
        p = [s.pattern(np.random.default_rng(k)) for k in (7, 7, 8)]
        np.testing.assert_array_equal(p[0], p[1])
        assert not np.allclose(p[0], p[2])


def test_spinning_scan_is_cast_scan():
    s = SENSORS["hdl32e"]
    scene = _room()
    pose = np.eye(4)
    pose[:3, 3] = [0.5, -1.0, 0.2]
    pts, refl = s.scan(scene, pose, np.random.default_rng(4))
    ref = cast_scan(s, scene, pose, np.random.default_rng(4))
    np.testing.assert_array_equal(pts, ref.points.astype(np.float32))
    assert len(refl) == len(pts) and ((refl >= 0) & (refl <= 1)).all()


def test_range_limits_noise_and_dropout():
    scene = _wall(5.0)  # the rosette looks along +x at a wall 5 m away (strong returns)
    base = Rosette(mount_z=0.0, dropout=0.2)
    rng = np.random.default_rng(0)
    scan = cast_scan(base, scene, np.eye(4), rng)
    kept = len(scan.points) / 10_000
    assert abs(kept - 0.8) < 0.02  # the dropout rate
    x = scan.world_points()[:, 0]
    assert abs(np.mean(x) - 5.0) < 0.005 and abs(np.std(x) - base.noise_std) < 0.2 * base.noise_std
    r = np.linalg.norm(scan.points, axis=1)
    assert r.min() > base.min_range and r.max() < base.max_range
    assert len(cast_scan(dataclasses.replace(base, max_range=4.9), scene, np.eye(4), rng).points) == 0
    assert len(cast_scan(dataclasses.replace(base, min_range=5.4), scene, np.eye(4), rng).points) == 0
    none_lost = cast_scan(dataclasses.replace(base, dropout=0.0), scene, np.eye(4), rng)
    assert len(none_lost.points) == 10_000
