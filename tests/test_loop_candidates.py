"""Loop-closure candidates, the prior gate and the features cache
(featnet_jax/loop_closure/candidates.py, tasks.py, scan_cache.py)."""
from __future__ import annotations

import math

import numpy as np
import pytest

from featnet_jax.errors import UserError
from featnet_jax.features import Features
from featnet_jax.levelling import Levelling
from featnet_jax.loop_closure import candidates as cand
from featnet_jax.loop_closure import scan_cache
from featnet_jax.loop_closure.tasks import PRIOR_RANGE_M, PriorGate
from featnet_jax.pipeline import Described
from featnet_jax.preparation import PreparedCloud


def _out_and_back(n_each: int = 20, step: float = 3.0, offset: float = 0.0) -> np.ndarray:
    """Positions of a drive 3 m a scan along x and back, the return ``offset`` m to the side."""
    x = np.arange(n_each) * step
    there = np.c_[x, np.zeros(n_each), np.zeros(n_each)]
    back = np.c_[x[::-1], np.full(n_each, offset), np.zeros(n_each)]
    return np.r_[there, back]


def _brute_force(pos, stamps, radius, drift, gap):
    s = cand.travelled(pos)
    return {(i, j) for i in range(len(pos)) for j in range(i)
            if stamps[i] - stamps[j] >= gap
            and np.linalg.norm(pos[i] - pos[j]) <= radius + drift * (s[i] - s[j])}


def test_travelled_is_the_cumulative_path_length():
    pos = np.array([[0, 0, 0], [3, 4, 0], [3, 4, 2]], float)
    np.testing.assert_allclose(cand.travelled(pos), [0, 5, 7])


@pytest.mark.parametrize("drift", [0.0, 0.05])
def test_propose_matches_a_brute_force_search(drift):
    pos = _out_and_back(offset=2.0)
    stamps = np.arange(len(pos), dtype=float)
    found = cand.propose(pos, stamps, radius_m=5.0, drift_per_m=drift, min_gap=10,
                         max_per_scan=0)
    assert {(c.i, c.j) for c in found} == _brute_force(pos, stamps, 5.0, drift, 10)
    assert all(c.j < c.i and stamps[c.i] - stamps[c.j] >= 10 for c in found)
    assert all(c.distance_m <= c.radius_m for c in found)
    if drift:   # the drift allowance finds pairs a fixed radius misses
        assert len(found) > len(_brute_force(pos, stamps, 5.0, 0.0, 10))


def test_propose_keeps_the_nearest_per_scan_and_respects_the_gap():
    pos = _out_and_back(offset=1.0)
    stamps = np.arange(len(pos), dtype=float)
    found = cand.propose(pos, stamps, radius_m=8.0, drift_per_m=0.0, min_gap=10, max_per_scan=1)
    per_scan = {}
    for c in found:
        per_scan.setdefault(c.i, []).append(c)
    assert all(len(v) == 1 for v in per_scan.values())
    everything = cand.propose(pos, stamps, 8.0, 0.0, 10, 0)
    for i, (c,) in per_scan.items():
        assert c.distance_m == min(e.distance_m for e in everything if e.i == i)
    # the outward leg has no earlier scan 10 frames back within 8 m: no candidates there
    assert min(per_scan) >= 20
    assert cand.propose(pos, stamps, 8.0, 0.0, min_gap=1e9) == []


def test_propose_rejects_bad_shapes_and_values():
    with pytest.raises(ValueError, match="positions"):
        cand.propose(np.zeros((5, 2)), np.arange(5.0))
    with pytest.raises(ValueError, match="radius_m"):
        cand.propose(np.zeros((5, 3)), np.arange(5.0), radius_m=0.0)


def test_prior_gate_grows_with_distance_travelled():
    gate = PriorGate(floor_m=3.0, drift_per_m=0.02, floor_deg=5.0, yaw_drift_deg_per_m=0.01)
    assert gate.bounds(0.0) == (3.0, 5.0)
    m, deg = gate.bounds(200.0)
    assert m == pytest.approx(7.0) and deg == pytest.approx(7.0)
    assert gate.match_radius(0.0) == pytest.approx(3.0 + PRIOR_RANGE_M * math.radians(5.0))


def _described(levelled: bool, rng) -> Described:
    lv = None
    if levelled:
        lv = Levelling(np.eye(3) * [1, -1, -1], 2.5, np.array([0, 0.1, 0.99]), 0.4, "ground",
                       "", 1.73)
    cloud = PreparedCloud(rng.normal(size=(50, 3)).astype(np.float32), np.array([1.0, 2.0, 3.0]),
                          (("input", 900), ("voxel_grid", 50)), lv)
    f = Features(rng.normal(size=(8, 3)).astype(np.float32),
                 rng.normal(size=(8, 32)).astype(np.float32), np.linspace(1, 0, 8, dtype=np.float32),
                 np.zeros(8, np.float32), np.arange(8) < 5, np.asarray(5, np.int32))
    return Described(cloud, f)


@pytest.mark.parametrize("levelled", [False, True])
def test_scan_cache_round_trip(tmp_path, levelled):
    d = _described(levelled, np.random.default_rng(0))
    path = scan_cache.scan_file(tmp_path, 7)
    assert path.name == "000007.npz"
    scan_cache.save(path, d)
    back = scan_cache.load(path)
    np.testing.assert_array_equal(back.cloud.points, d.cloud.points)
    np.testing.assert_array_equal(back.cloud.origin, d.cloud.origin)
    assert back.cloud.steps == d.cloud.steps
    np.testing.assert_array_equal(back.cloud.rotation, d.cloud.rotation)
    if levelled:
        assert back.cloud.levelling.method == "ground"
        assert back.cloud.levelling.height == pytest.approx(1.73)
    for a, b in zip(back.features, d.features):
        np.testing.assert_array_equal(np.asarray(a), np.asarray(b))
    assert scan_cache.missing(tmp_path, 9) == [0, 1, 2, 3, 4, 5, 6, 8]
    assert not list(tmp_path.glob("*.tmp*"))


def test_scan_cache_refuses_other_settings_and_bad_files(tmp_path):
    scan_cache.check_settings(tmp_path, {"weights": "default", "seed": 0})
    scan_cache.check_settings(tmp_path, {"weights": "default", "seed": 0})   # same: fine
    with pytest.raises(UserError, match="other settings.*weights"):
        scan_cache.check_settings(tmp_path, {"weights": "mixture", "seed": 0})
    bad = tmp_path / "000000.npz"
    bad.write_bytes(b"not a zip")
    with pytest.raises(UserError, match="000000.npz: not a readable feature cache file"):
        scan_cache.load(bad)


def _edge(odometry, i, j, shift=(0.0, 0.0, 0.0)):
    """The true edge ``inv(P_i) P_j`` of a trajectory, its translation moved by ``shift`` m."""
    T = np.linalg.inv(odometry[i]) @ odometry[j]
    T[:3, 3] += shift
    return (i, j, T)


def test_consistency_refuses_the_edges_most_neighbours_disagree_with():
    from featnet_jax.loop_closure import consistency
    poses = np.tile(np.eye(4), (40, 1, 1))
    poses[:20, 0, 3] = np.arange(20) * 3.0           # there
    poses[20:, 0, 3] = (39 - np.arange(20, 40)) * 3.0   # and back
    poses[20:, :3, :3] = np.diag([-1.0, -1.0, 1.0])
    right = [_edge(poses, i, 39 - i) for i in range(25, 33)]
    wrong = [_edge(poses, i, 39 - i - 2, shift=(5.0, 0.0, 0.0)) for i in (28, 29, 30)]
    votes = consistency.votes(right + wrong, poses)
    assert [v.refused for v in votes] == [False] * len(right) + [True] * len(wrong)
    assert all(v.agree >= 4 for v in votes[:len(right)])
    assert consistency.disagreement(right[0], right[1], poses) == pytest.approx((0.0, 0.0),
                                                                              abs=1e-9)
    d_m, _ = consistency.disagreement(right[3], wrong[0], poses)
    assert d_m == pytest.approx(5.0, abs=1e-6)
    # an isolated edge has no neighbours to refuse it
    assert consistency.votes([wrong[0]], poses) == [consistency.Vote(0, 0)]
