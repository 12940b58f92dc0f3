"""featnet_jax.levelling (a tilted cloud's levelling rotation) and its use by preparation and the
pipeline: tilts of synthetic scenes recovered against the known rotation, the floor chosen over
a ceiling, no plane -> "none", the gravity vector exact, the transform composed back into the
caller's frames, and the real Oxford pair left as it is under the default ``level="auto"``."""
from __future__ import annotations

import json
import os
import subprocess
import sys
import warnings

import numpy as np
import pytest

from _cli import CACHE, EXAMPLE, REPO, random_variables
from _street import street_pair

from featnet_jax import levelling as lv
from featnet_jax import pipeline
from featnet_jax.config import RansacConfig
from featnet_jax.errors import UserError
from featnet_jax.evaluation.metrics import is_success
from featnet_jax.geometry import make_transform, rotation_z, rre_deg, rte
from featnet_jax.preparation import (AUTO_MIN_TILT_DEG, Preparation, from_local, load_points,
                                     prepare, to_local)

#: Tolerance of a recovered tilt, degrees (the issue's bound).
TILT_TOLERANCE_DEG = 0.5
#: Horizontal axes the scenes are tilted about (their angle from x, degrees).
AXES_DEG = (0.0, 60.0, 135.0, 250.0)


def axis_rotation(axis, angle_deg: float) -> np.ndarray:
    """(3, 3) rotation about ``axis`` by ``angle_deg`` (Rodrigues, an independent reference)."""
    a = np.asarray(axis, np.float64) / np.linalg.norm(axis)
    K = np.array([[0, -a[2], a[1]], [a[2], 0, -a[0]], [-a[1], a[0], 0]])
    t = np.radians(angle_deg)
    return np.eye(3) + np.sin(t) * K + (1 - np.cos(t)) * K @ K


def horizontal_tilt(angle_deg: float, axis_deg: float) -> np.ndarray:
    """A tilt by ``angle_deg`` about the horizontal axis at ``axis_deg`` from x."""
    a = np.radians(axis_deg)
    return axis_rotation([np.cos(a), np.sin(a), 0.0], angle_deg)


def angle_deg(R: np.ndarray) -> float:
    """Rotation angle of ``R (3, 3)``, degrees."""
    return rre_deg(make_transform(R, np.zeros(3)), np.eye(4))


def _rect(rng, parts, origin, u, v, count):
    a, b = rng.uniform(size=(2, count, 1))
    parts.append(np.asarray(origin, float) + a * np.asarray(u, float) + b * np.asarray(v, float))


def _box(rng, parts, lo, size, count):
    lo, size = np.asarray(lo, float), np.asarray(size, float)
    for ax in range(3):
        for side in (0, 1):
            o = lo.copy()
            o[ax] += side * size[ax]
            u, v = np.zeros(3), np.zeros(3)
            u[(ax + 1) % 3], v[(ax + 2) % 3] = size[(ax + 1) % 3], size[(ax + 2) % 3]
            _rect(rng, parts, o, u, v, count // 6)


def street_scene(seed: int = 0) -> np.ndarray:
    """~5,000 points, z up, the sensor at the origin 1.8 m above a 60 x 60 m ground (2 cm
    noise, 60 % of the points), three facades and two cars: (N, 3) float64 metres."""
    rng = np.random.default_rng(seed)
    parts: list[np.ndarray] = []
    _rect(rng, parts, [-30, -30, -1.8], [60, 0, 0], [0, 60, 0], 3000)
    _rect(rng, parts, [-20, 12, -1.8], [40, 0, 0], [0, 0, 8], 800)
    _rect(rng, parts, [-20, -14, -1.8], [40, 0, 0], [0, 0, 10], 700)
    _rect(rng, parts, [25, -10, -1.8], [0, 20, 0], [0, 0, 6], 300)
    _box(rng, parts, [5, 4, -1.8], [4.2, 1.8, 1.5], 120)
    _box(rng, parts, [-9, -7, -1.8], [4.2, 1.8, 1.5], 120)
    p = np.concatenate(parts)
    return p + rng.normal(0, 0.02, p.shape)


def room_scene(seed: int = 0) -> np.ndarray:
    """A 10 x 8 x 2.7 m room seen from 1.4 m above its floor: the ceiling holds more points
    (30 %) than the partly occluded floor (18 %), with walls and a table top 0.75 m high."""
    rng = np.random.default_rng(seed)
    parts: list[np.ndarray] = []
    _rect(rng, parts, [-5, -4, -1.4], [10, 0, 0], [0, 8, 0], 900)           # floor
    _rect(rng, parts, [-5, -4, 1.3], [10, 0, 0], [0, 8, 0], 1500)           # ceiling
    for o, u in (([-5, -4, -1.4], [10, 0, 0]), ([-5, 4, -1.4], [10, 0, 0]),
                 ([-5, -4, -1.4], [0, 8, 0]), ([5, -4, -1.4], [0, 8, 0])):
        _rect(rng, parts, o, u, [0, 0, 2.7], 500)                           # walls
    _rect(rng, parts, [1, 1, -0.65], [2, 0, 0], [0, 1, 0], 300)             # table top
    p = np.concatenate(parts)
    return p + rng.normal(0, 0.01, p.shape)


def test_tilt_rotation_is_minimal():
    """The rotation takes the up direction to +z, is proper, and turns about the horizontal
    axis ``up x z`` (which it leaves fixed: no yaw)."""
    for tilt, axis in ((0.0, 0.0), (3.0, 60.0), (10.0, 135.0), (45.0, 250.0), (120.0, 30.0)):
        up = horizontal_tilt(tilt, axis) @ [0.0, 0.0, 1.0]
        R = lv.tilt_rotation(up * 3.0)
        np.testing.assert_allclose(R @ R.T, np.eye(3), atol=1e-12)
        assert np.linalg.det(R) == pytest.approx(1.0)
        np.testing.assert_allclose(R @ up, [0, 0, 1], atol=1e-12)
        np.testing.assert_allclose(R, horizontal_tilt(-tilt, axis), atol=1e-12)
        assert lv.tilt_deg(up) == pytest.approx(tilt, abs=1e-9)
    R = lv.tilt_rotation([0.0, 0.0, -2.0])                                  # turned over
    np.testing.assert_allclose(R @ [0, 0, -1], [0, 0, 1])
    assert np.linalg.det(R) == pytest.approx(1.0)


@pytest.mark.parametrize("tilt", [0.0, 3.0, 10.0, 20.0])
def test_ground_plane_recovers_the_tilt(tilt):
    """A street tilted about four horizontal axes (and, in a second case, turned about z
    first): the estimate undoes the tilt within TILT_TOLERANCE_DEG and keeps the yaw."""
    scene = street_scene()
    for axis in AXES_DEG:
        R = horizontal_tilt(tilt, axis)
        L = lv.estimate_gravity_rotation(scene @ R.T)
        assert L.method == "ground" and L.levelled and L.reason == ""
        assert angle_deg(L.rotation @ R) < TILT_TOLERANCE_DEG, (axis, L.describe())
        assert abs(L.tilt_deg - tilt) < TILT_TOLERANCE_DEG
        assert 0.5 < L.inlier_share < 0.7                                   # the ground's 60 %
        assert L.height == pytest.approx(1.8, abs=0.05)                     # the sensor's
        np.testing.assert_allclose(L.normal, R @ [0, 0, 1], atol=0.01)
        assert np.linalg.det(L.rotation) == pytest.approx(1.0)
        yaw = rotation_z(np.radians(axis + 17.0))
        L = lv.estimate_gravity_rotation(scene @ (R @ yaw).T)
        assert angle_deg((L.rotation @ R @ yaw) @ yaw.T) < TILT_TOLERANCE_DEG   # yaw kept


def test_floor_wins_over_ceiling_and_table():
    """Indoors the floor is the ground (1.4 m below the sensor), though the ceiling (1.3 m
    above it) holds more points; the table top, 0.75 m above the floor, neither."""
    scene = room_scene()
    for tilt, axis in ((0.0, 0.0), (8.0, 60.0), (15.0, 200.0)):
        R = horizontal_tilt(tilt, axis)
        L = lv.estimate_gravity_rotation(scene @ R.T)
        assert L.method == "ground"
        assert angle_deg(L.rotation @ R) < TILT_TOLERANCE_DEG
        assert L.height == pytest.approx(1.4, abs=0.05), L


def test_no_plane_is_none():
    """Points filling a ball hold no plane: identity, "none", and the reason."""
    ball = np.random.default_rng(0).normal(size=(5000, 3))
    ball *= 10 * np.random.default_rng(1).uniform(size=(5000, 1)) ** (1 / 3) / np.linalg.norm(
        ball, axis=1, keepdims=True)
    L = lv.estimate_gravity_rotation(ball)
    assert L.method == "none" and not L.levelled
    np.testing.assert_array_equal(L.rotation, np.eye(3))
    assert "no ground plane" in L.reason and L.describe().startswith("not levelled: ")
    assert lv.estimate_gravity_rotation(ball[:2]).method == "none"
    json.dumps(L.to_dict(), allow_nan=True)


def test_gravity_is_exact_and_checked():
    R = horizontal_tilt(12.0, 60.0)                     # the cloud is the world turned by R
    g = R @ [0.0, 0.0, -9.81]                           # gravity in the cloud's frame
    L = lv.estimate_gravity_rotation(np.zeros((0, 3)), g)
    assert L.method == "gravity" and L.describe() == "levelled: tilt 12.00 deg (gravity)"
    np.testing.assert_allclose(L.rotation @ R, np.eye(3), atol=1e-12)
    for bad in ((0, 0, 0), (np.nan, 0, -1), (1, 2)):
        with pytest.raises(UserError, match="--gravity_tgt"):
            lv.levelling_from_gravity(bad, "--gravity_tgt")
    assert lv.parse_vector(" 0.5, 0,-9.8", "--gravity") == (0.5, 0.0, -9.8)
    for text in ("1,2", "a,b,c", "0,0,0", "1,2,3,4", "inf,0,1"):
        with pytest.raises(UserError, match="--gravity="):
            lv.parse_vector(text, "--gravity")
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        L = lv.levelling_from_gravity((0.0, 0.0, 9.81))   # an accelerometer's reading
    assert L.tilt_deg == 180.0 and "points up" in str(caught[0].message)


def test_preparation_settings_are_checked():
    assert Preparation().level == "auto" and Preparation().gravity is None
    with pytest.raises(UserError, match="level='sideways'"):
        Preparation(level="sideways")
    with pytest.raises(UserError, match="zero"):
        Preparation(gravity=(0, 0, 0))
    with pytest.raises(UserError, match="pass one of them"):
        Preparation(level="off", gravity=(0, 0, -1))
    assert Preparation(gravity=[0, 1, -9]).gravity == (0.0, 1.0, -9.0)


def test_prepare_levels_by_mode_and_keeps_the_subsets():
    """auto levels from AUTO_MIN_TILT_DEG on, ground always, off never; the estimate draws
    nothing from the caller's generator (the same subsets), and to_caller undoes the frame."""
    scene = street_scene() + [3.0, -2.0, 0.0]
    small, large = horizontal_tilt(AUTO_MIN_TILT_DEG / 2, 30.0), horizontal_tilt(10.0, 100.0)
    prep = dict(voxel_size=0.0, num_points=4000)

    def run(points, level):
        return prepare(points, np.random.default_rng(5), Preparation(level=level, **prep))

    off = run(scene @ small.T, "off")
    auto = run(scene @ small.T, "auto")
    assert off.levelling.method == auto.levelling.method == "none"
    assert "levelling off" in off.levelling.reason and "below the" in auto.levelling.reason
    assert abs(auto.levelling.tilt_deg - AUTO_MIN_TILT_DEG / 2) < TILT_TOLERANCE_DEG
    np.testing.assert_array_equal(auto.points, off.points)
    ground = run(scene @ small.T, "ground")
    assert ground.levelling.method == "ground"
    np.testing.assert_allclose(ground.to_caller(ground.points), off.points, atol=1e-4)

    tilted = scene @ large.T
    off, auto = run(tilted, "off"), run(tilted, "auto")
    assert auto.levelling.method == "ground" and off.levelling.method == "none"
    np.testing.assert_allclose(auto.points, off.points.astype(np.float64) @ auto.rotation.T,
                               atol=1e-4)
    np.testing.assert_allclose(auto.to_caller(auto.points), off.points, atol=1e-4)
    g = large @ [0.0, 0.0, -1.0]
    grav = prepare(tilted, np.random.default_rng(5), Preparation(gravity=g, **prep))
    np.testing.assert_allclose(grav.points, off.points @ large, atol=1e-4)   # exact level


def test_frames_compose_with_rotations():
    """from_local = A_tgt^-1 T A_src with A = [L, -L o] (explicit 4x4 matrices), to_local its
    inverse; without rotations the result is the shift-only one, bit for bit."""
    rng = np.random.default_rng(0)
    T = make_transform(horizontal_tilt(7.0, 10.0) @ rotation_z(1.0), [3.0, -1.0, 0.5])
    o_s, o_t = np.array([1e5, 2e4, 10.0]), np.array([1e5 + 30, 2e4 - 5, 12.0])
    L_s, L_t = horizontal_tilt(9.0, 45.0), horizontal_tilt(4.0, 200.0)
    A_s, A_t = (make_transform(L, -L @ o) for L, o in ((L_s, o_s), (L_t, o_t)))
    caller = from_local(T, o_s, o_t, L_s, L_t)
    np.testing.assert_allclose(caller, np.linalg.inv(A_t) @ T @ A_s, atol=1e-8)
    np.testing.assert_allclose(to_local(caller, o_s, o_t, L_s, L_t), T, atol=1e-9)
    p = rng.uniform(-20, 20, (5, 3)) + o_s                                # a point mapped alike
    np.testing.assert_allclose((p @ caller[:3, :3].T + caller[:3, 3] - o_t) @ L_t.T,
                               ((p - o_s) @ L_s.T) @ T[:3, :3].T + T[:3, 3], atol=1e-8)
    np.testing.assert_array_equal(from_local(T, o_s, o_t, np.eye(3), np.eye(3)),
                                  from_local(T, o_s, o_t))


def test_gravity_levelled_pair_registers_in_the_callers_frames():
    """A street cloud tilted by 12 deg and its copy tilted by 9 deg about another axis and
    shifted, each with its own gravity vector: levelled exactly, the clouds are shifted copies
    (random weights suffice), and the transform comes back in the tilted frames."""
    variables, config = random_variables()
    config = config.replace(max_keypoints=64)
    c, _, _ = street_pair(3)
    base = np.asarray(c[np.linalg.norm(c, axis=1) < 12.0][:2000], np.float64)
    R_s, R_t = horizontal_tilt(12.0, 30.0), horizontal_tilt(9.0, 160.0)
    shift = np.array([4.0, -3.0, 0.5])
    src, tgt = base @ R_s.T, (base + shift) @ R_t.T
    T_gt = make_transform(R_t, R_t @ shift) @ make_transform(R_s.T, np.zeros(3))
    prep = Preparation(voxel_size=0.0, gravity=R_s @ [0, 0, -1.0])
    r = pipeline.register(src, tgt, variables, config, RansacConfig(max_iterations=1000),
                          preparation=prep,
                          preparation_tgt=Preparation(voxel_size=0.0, gravity=R_t @ [0, 0, -1]))
    assert r.success, r.failure
    assert r.src.levelling.method == r.tgt.levelling.method == "gravity"
    assert rte(r.transform, T_gt) < 0.05 and rre_deg(r.transform, T_gt) < 0.1
    np.testing.assert_allclose(r.transform_local[:3, :3], np.eye(3), atol=2e-3)
    d = r.to_dict()
    assert d["preparation"]["levelling_src"]["method"] == "gravity"
    assert d["config"]["target_preparation"]["gravity"] == pytest.approx(list(R_t @ [0, 0, -1]))
    json.dumps(d)


def test_tilted_demo_pair_registers_under_auto():
    """The demo pair (shipped weights), each cloud tilted by 15 deg about its own horizontal
    axis: "auto" levels both from their ground planes and the transform, in the tilted frames,
    is within the paper's success bounds of the truth."""
    from featnet_jax.pretrained import load_default
    from featnet_jax.sim.demo import demo_pair

    src, tgt, T = demo_pair(0)
    R_s, R_t = horizontal_tilt(15.0, 20.0), horizontal_tilt(15.0, 250.0)
    T_gt = make_transform(R_t, np.zeros(3)) @ T @ make_transform(R_s.T, np.zeros(3))
    variables, config = load_default()
    r = pipeline.register(np.asarray(src, np.float64) @ R_s.T,
                          np.asarray(tgt, np.float64) @ R_t.T, variables, config)
    assert r.src.levelling.method == r.tgt.levelling.method == "ground"
    assert angle_deg(r.src.rotation @ R_s) < TILT_TOLERANCE_DEG
    assert r.success, r.failure
    assert is_success(rte(r.transform, T_gt), rre_deg(r.transform, T_gt)), (
        rte(r.transform, T_gt), rre_deg(r.transform, T_gt))


def test_oxford_pair_is_not_levelled_under_auto():
    """The real pair (INS frames, z up) is prepared under the default "auto" exactly as with
    levelling off: same points, so the same registration (test_register_cli's example test)."""
    if not (EXAMPLE / "oxford_270.bin").is_file():
        pytest.skip(f"{EXAMPLE} not present (the real Oxford example pair)")
    for name in ("oxford_456.bin", "oxford_270.bin"):
        points = load_points(EXAMPLE / name)
        auto = prepare(points, np.random.default_rng(0), Preparation())
        off = prepare(points, np.random.default_rng(0), Preparation(level="off"))
        assert auto.levelling.method == "none" and "below the" in auto.levelling.reason
        assert auto.levelling.tilt_deg < AUTO_MIN_TILT_DEG
        np.testing.assert_array_equal(auto.points, off.points)


FLAG_DRIVER = """
import json, sys
from absl import flags
from experiments import _preparation as P
from featnet_jax.errors import UserError
P.define_preparation_flags()
flags.DEFINE_string("gravity_tgt", None, "")
out = []
for argv in json.loads(sys.argv[1]):
    flags.FLAGS.unparse_flags()
    flags.FLAGS(["x"] + argv)
    try:
        p, q = P.preparation_from_flags(), P.preparation_from_flags("gravity_tgt")
        out.append([0, [p.level, p.gravity, q.gravity]])
    except UserError as e:
        out.append([2, str(e)])
print("RESULT " + json.dumps(out))
"""


def test_level_and_gravity_flags():
    """--level / --gravity / --gravity_tgt parsed, and bad values a UserError naming the flag."""
    cases = [(["--level=ground"], [0, ["ground", None, None]]),
             (["--gravity=0,0.5,-9.8"], [0, ["auto", [0, 0.5, -9.8], [0, 0.5, -9.8]]]),
             (["--gravity_tgt=1,0,-9"], [0, ["auto", None, [1, 0, -9]]]),
             (["--level=tilted"], [2, "--level='tilted'"]),
             (["--gravity=0,0"], [2, "--gravity='0,0'"]),
             (["--gravity_tgt=0,0,0"], [2, "--gravity_tgt='0,0,0'"]),
             (["--gravity=0,0,-1", "--level=off"], [2, "--gravity levels"])]
    r = subprocess.run([sys.executable, "-c", FLAG_DRIVER, json.dumps([a for a, _ in cases])],
                       cwd=REPO, capture_output=True, text=True, timeout=300,
                       env=dict(os.environ, JAX_PLATFORMS="cpu", **CACHE))
    assert r.returncode == 0, r.stderr
    for (argv, (code, expect)), (got_code, got) in zip(
            cases, json.loads(r.stdout.split("RESULT ")[-1])):
        assert got_code == code, (argv, got)
        if code:
            assert expect in got, (argv, got)
        else:
            assert got == expect, argv
