"""Free-space consistency (featnet_jax/free_space.py): against a plain NumPy reference, on scans
ray-cast in a room with pillars, and the scan-or-map test of the viewpoint."""
import json
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from featnet_jax import free_space as fs

ROOM = (np.array([0.0, 0.0, 0.0]), np.array([30.0, 12.0, 3.0]))
PILLARS = [(np.array([x, y, 0.0]), np.array([x + 0.6, y + 0.6, 3.0]))
           for x in (6.0, 12.0, 18.0, 24.0) for y in (3.0, 8.4)]


def _directions(step_deg: float = 0.7) -> np.ndarray:
    az = np.radians(np.arange(-180.0, 180.0, step_deg))
    el = np.radians(np.arange(-25.0, 25.0, 2.0))
    a, e = np.meshgrid(az, el)
    return np.c_[(np.cos(e) * np.cos(a)).ravel(), (np.cos(e) * np.sin(a)).ravel(),
                 np.sin(e).ravel()]


def _slab(o, d, lo, hi):
    with np.errstate(divide="ignore", invalid="ignore"):
        t1, t2 = (lo - o) / d, (hi - o) / d
    return np.nanmax(np.minimum(t1, t2), axis=1), np.nanmin(np.maximum(t1, t2), axis=1)


def scan(origin: np.ndarray) -> np.ndarray:
    """Points (N, 3) a 360 deg scanner at ``origin`` sees in the room, in its own frame."""
    d = _directions()
    o = np.broadcast_to(origin, d.shape)
    _, t = _slab(o, d, *ROOM)                     # leaving the room
    for lo, hi in PILLARS:
        t_in, t_out = _slab(o, d, lo, hi)
        hit = (t_in > 0) & (t_in <= t_out)
        t = np.where(hit, np.minimum(t, t_in), t)
    return d * t[:, None]


A, B = np.array([4.0, 6.0, 1.5]), np.array([10.0, 5.0, 1.5])


def _T(shift) -> np.ndarray:
    T = np.eye(4)
    T[:3, 3] = shift
    return T


def reference_violations(points_a, vp, points_b, bin_deg=fs.BIN_DEG):
    """A loop over cells: the nearest return per cell, its 3 x 3 minimum, then each point."""
    h, w = int(180 / bin_deg), int(360 / bin_deg)

    def cell(p):
        r = np.linalg.norm(p - vp)
        el = np.degrees(np.arcsin(np.clip((p[2] - vp[2]) / r, -1, 1)))
        az = np.degrees(np.arctan2(p[1] - vp[1], p[0] - vp[0]))
        return (min(int((el + 90) / bin_deg), h - 1), min(int((az + 180) / bin_deg), w - 1), r)

    near = {}
    for p in points_a:
        i, j, r = cell(p)
        near[i, j] = min(near.get((i, j), np.inf), r)
    seen = judged = 0
    for p in points_b:
        i, j, r = cell(p)
        ext = min(near.get((i + di, (j + dj) % w), np.inf)
                  for di in (-1, 0, 1) for dj in (-1, 0, 1) if 0 <= i + di < h)
        if np.isfinite(ext) and r > fs.MIN_RANGE_M:
            judged += 1
            seen += r < ext - fs.MARGIN_M - fs.RELATIVE_MARGIN * ext
    return seen, judged


def test_violations_match_a_plain_reference():
    rng = np.random.default_rng(0)
    pa = scan(A)[rng.choice(len(scan(A)), 1500, replace=False)]
    pb = scan(B)[rng.choice(len(scan(B)), 1500, replace=False)] + (B - A) + [2.0, 0.5, 0.0]
    got = fs.violations(fs.depth_image(pa, np.zeros(3)), pb)
    assert got == reference_violations(pa, np.zeros(3), pb)
    assert got[0] > 0


def test_right_answer_is_consistent_and_a_shifted_one_is_not():
    pa, pb = scan(A), scan(B)
    right = fs.free_space_check(pb, np.zeros(3), pa, np.zeros(3), _T(B - A))
    # one pillar period along the hall: the pillar rows line up again, the end walls do not
    wrong = fs.free_space_check(pb, np.zeros(3), pa, np.zeros(3), _T(B - A + [6.0, 0.0, 0.0]))
    assert right.violation < 0.01          # 2 deg cells: 0 % here (1.2 % with 1 deg cells)
    assert wrong.violation > max(0.015, 3 * right.violation)    # 2.4 %: the end walls
    assert min(right.judged_src, right.judged_tgt) > 1000


def test_a_viewpoint_inside_the_other_cloud_is_judged_both_ways():
    pa, pb = scan(A), scan(B)
    r = fs.free_space_check(pb, np.zeros(3), pa, np.zeros(3), _T(B - A))
    assert 0.0 <= r.violation_src <= 1.0 and 0.0 <= r.violation_tgt <= 1.0
    assert r.violation == max(r.violation_src, r.violation_tgt)


def test_seen_from_tells_a_scan_from_a_map():
    one = scan(A)
    assert fs.seen_from(one, np.zeros(3))
    # a map accumulated along the hall, in the first scan's frame: what one position cannot see
    world = np.concatenate([scan(np.array([x, 6.0, 1.5])) + [x, 6.0, 1.5]
                            for x in (4.0, 9.0, 15.0, 21.0, 27.0)])
    assert not fs.seen_from(world - A, np.zeros(3))
    assert fs.hidden_share(one, np.zeros(3)) < fs.SCAN_HIDDEN_MAX < fs.hidden_share(
        world - A, np.zeros(3))


def test_empty_and_unobserved_give_no_evidence():
    img = fs.depth_image(scan(A), np.zeros(3))
    far = np.array([[0.0, 0.0, 100.0]])   # straight up: the scanner saw nothing there
    assert fs.violations(img, far) == (0, 0)
    assert fs.hidden_share(np.zeros((0, 3)), np.zeros(3)) == 0.0


@pytest.mark.parametrize("vp", ["auto", "origin", "none", (1.0, 2.0, 3.0)])
def test_preparation_viewpoint(vp):
    from featnet_jax.preparation import Preparation, prepare
    cloud = prepare(scan(A), np.random.default_rng(0), Preparation(viewpoint=vp))
    if vp == "none":
        assert cloud.viewpoint is None
    elif vp in ("auto", "origin"):
        assert np.allclose(cloud.viewpoint, -cloud.origin)
    else:
        assert np.allclose(cloud.viewpoint, np.array(vp) - cloud.origin)


def test_preparation_auto_viewpoint_refuses_a_map():
    from featnet_jax.preparation import Preparation, prepare
    world = np.concatenate([scan(np.array([x, 6.0, 1.5])) + [x, 6.0, 1.5]
                            for x in (4.0, 9.0, 15.0, 21.0, 27.0)]) - A
    assert prepare(world, np.random.default_rng(0), Preparation()).viewpoint is None
    assert prepare(world, np.random.default_rng(0),
                   Preparation(viewpoint="origin")).viewpoint is not None


def test_bad_viewpoint_is_a_user_error():
    from featnet_jax.errors import UserError
    from featnet_jax.preparation import Preparation
    with pytest.raises(UserError, match="viewpoint"):
        Preparation(viewpoint="sensor")
    with pytest.raises(UserError, match="viewpoint"):
        Preparation(viewpoint=(1.0, float("nan"), 0.0))


VIEWPOINT_DRIVER = """
import json, sys
from absl import flags
from experiments import _preparation as P
from featnet_jax.errors import UserError
P.define_preparation_flags()
out = []
for argv in json.loads(sys.argv[1]):
    flags.FLAGS.unparse_flags()
    flags.FLAGS(["x"] + argv)
    try:
        out.append([0, P.preparation_from_flags().viewpoint])
    except UserError as e:
        out.append([2, str(e)])
print("RESULT " + json.dumps(out))
"""


def test_viewpoint_flag():
    """--viewpoint: a mode or x,y,z; anything else a UserError naming the flag."""
    cases = [([], [0, "auto"]), (["--viewpoint=none"], [0, "none"]),
             (["--viewpoint=1,2,0.5"], [0, [1.0, 2.0, 0.5]]),
             (["--viewpoint=sensor"], [2, "--viewpoint='sensor'"]),
             (["--viewpoint=1,2"], [2, "--viewpoint='1,2'"])]
    r = subprocess.run([sys.executable, "-c", VIEWPOINT_DRIVER, json.dumps([a for a, _ in cases])],
                       cwd=Path(__file__).resolve().parents[1], capture_output=True, text=True,
                       timeout=300, env=dict(os.environ, JAX_PLATFORMS="cpu"))
    assert r.returncode == 0, r.stderr
    for (argv, (code, expect)), (got_code, got) in zip(
            cases, json.loads(r.stdout.split("RESULT ")[-1])):
        assert got_code == code, (argv, got)
        assert (expect in got) if code else (got == expect), (argv, got)


def test_calibration_reads_viewpoints_and_names_a_bad_line(tmp_path, monkeypatch):
    monkeypatch.syspath_prepend(str(Path(__file__).resolve().parents[1] / "benchmarks"))
    from trust_calibration import read_viewpoints
    assert read_viewpoints(str(tmp_path / "absent.txt")) == {}
    good = tmp_path / "viewpoints.txt"
    good.write_text("0 1.0 2.0 0.5\n1 -1 0 0.25\n")
    got = read_viewpoints(str(good))
    assert sorted(got) == [0, 1] and np.allclose(got[1], [-1.0, 0.0, 0.25])
    good.write_text("0 1.0 2.0 0.5\n1 nan-ish 0\n")
    with pytest.raises(SystemExit, match=r"viewpoints.txt:2: expected 'idx x y z'"):
        read_viewpoints(str(good))


def test_analysis_judges_records_by_their_budgets_rule(monkeypatch):
    monkeypatch.syspath_prepend(str(Path(__file__).resolve().parents[1] / "benchmarks"))
    from trust_analysis import records_radius
    assert records_radius([{"nms_radius": 0.3}, {"nms_radius": 0.3}]) == 0.3
    assert records_radius([{}]) == 0.5                 # records from before the field: 0.5 m
    with pytest.raises(SystemExit, match=r"mix keypoint budgets \(r_nms \[0.3, 0.5\]\)"):
        records_radius([{"nms_radius": 0.3}, {"nms_radius": 0.5}])
