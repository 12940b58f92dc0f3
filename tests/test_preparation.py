"""featnet_jax.preparation: the steps of a cloud's preparation, VoxelGrid, the local frame's
origin and transforms between the local frames and the caller's."""
from __future__ import annotations

import numpy as np
import pytest

from featnet_jax import preparation
from featnet_jax.errors import PointCloudError
from featnet_jax.preparation import Preparation


def _rows(a: np.ndarray) -> np.ndarray:
    """The rows of ``a (N, 3)`` in lexicographic order (to compare clouds as sets)."""
    return a[np.lexsort(a.T[::-1])]


def test_prepare_steps_and_as_given():
    pts = np.random.default_rng(0).uniform(-20, 20, (3000, 3)).astype(np.float32)
    c = preparation.prepare(pts, np.random.default_rng(0), Preparation(voxel_size=0.0))
    np.testing.assert_array_equal(_rows(c.points), _rows(pts))   # no step: the points as given
    assert c.steps == (("input", 3000),) and not c.origin.any()
    c = preparation.prepare(pts, np.random.default_rng(0),
                            Preparation(max_range=15.0, voxel_size=2.0, num_points=500))
    names = [k for k, _ in c.steps]
    assert names == ["input", "range_crop", "voxel_grid", "random_subset"]
    counts = dict(c.steps)
    assert counts["range_crop"] == int(np.sum(np.linalg.norm(pts, axis=1) <= 15.0))
    assert counts["random_subset"] == 500 == len(c.points) < counts["voxel_grid"]
    assert np.linalg.norm(c.points, axis=1).max() <= 15.0 + 1e-4
    with pytest.raises(PointCloudError, match="--max_range"):
        preparation.prepare(pts + 100, np.random.default_rng(0), Preparation(max_range=1))
    with pytest.raises(PointCloudError, match="must be >= 0"):
        Preparation(voxel_size=-1)


def test_prepared_points_in_random_order():
    """The ball query keeps each ball's first ``nsample`` in-radius points in index order, so
    a cloud kept in the VoxelGrid's voxel order (or a scan's ring order) would give every ball
    a one-sided sample: the prepared points come in random order however few they are."""
    lattice = np.stack(np.meshgrid(np.arange(30), np.arange(30), np.arange(4),
                                   indexing="ij"), -1).reshape(-1, 3).astype(np.float64)
    raw = np.repeat(lattice * 0.2 + 0.1, 3, axis=0) + 0.01          # several points per voxel
    c = preparation.prepare(raw, np.random.default_rng(0), Preparation(level="off"))
    assert c.steps[-1][0] == "voxel_grid" and len(c.points) == 30 * 30 * 4 < 16384
    first = c.points[:64]
    # voxel order would put the first 64 points in the lowest x column (x < 0.2 m); random
    # order spreads them over the whole 6 m extent
    assert np.ptp(first[:, 0]) > 3.0 and np.ptp(first[:, 1]) > 3.0
    assert not np.array_equal(c.points, preparation.voxel_grid(raw, 0.2).astype(np.float32))
    assert not preparation.only_reordered(c)
    # a cloud kept whole is the input's rows in fixed_order: a moved copy is prepared alike
    pts = np.random.default_rng(3).uniform(-20, 20, (3000, 3)).astype(np.float32)
    kept = preparation.prepare(pts, np.random.default_rng(0), Preparation(voxel_size=0.0))
    moved = preparation.prepare(pts + 7.0, np.random.default_rng(1), Preparation(voxel_size=0.0))
    assert preparation.only_reordered(kept)
    np.testing.assert_array_equal(kept.points, pts[preparation.fixed_order(len(pts))])
    np.testing.assert_allclose(moved.points, kept.points + 7.0, atol=1e-5)


def test_voxel_grid_is_the_mean_per_voxel():
    rng = np.random.default_rng(1)
    pts = rng.uniform(-3, 3, (5000, 3))
    v = preparation.voxel_grid(pts, 0.7)
    keys = {}
    for p in pts:
        keys.setdefault(tuple(np.floor(p / 0.7).astype(int)), []).append(p)
    expect = np.array([np.mean(keys[k], axis=0) for k in sorted(keys)])
    np.testing.assert_allclose(v, expect, atol=1e-12)


def test_origin_is_rounded_bbox_centre():
    pts = np.array([[1e6 + 3.0, -4e5, 10.0], [1e6 + 40.0, -4e5 + 7.0, 12.0]])
    np.testing.assert_array_equal(preparation.cloud_origin(pts), [1e6, -4e5, 0.0])
    assert not preparation.cloud_origin(pts - pts.mean(0)).any()
    T = np.eye(4)
    T[:3, :3] = [[0.0, -1.0, 0.0], [1.0, 0.0, 0.0], [0.0, 0.0, 1.0]]
    T[:3, 3] = [1.0, 2.0, 3.0]
    o_s, o_t = np.array([1e6, 0.0, 0.0]), np.array([2e6, 5e5, 0.0])
    G = preparation.from_local(T, o_s, o_t)
    x = np.array([0.5, -0.25, 2.0])
    np.testing.assert_allclose(G[:3, :3] @ (x + o_s) + G[:3, 3],
                               T[:3, :3] @ x + T[:3, 3] + o_t, atol=1e-9)
    np.testing.assert_allclose(preparation.to_local(G, o_s, o_t), T, atol=1e-9)


def test_voxel_grid_skipped_for_a_cloud_already_at_its_spacing():
    """A cloud with about one point per 0.2 m voxel (as the paper's test clouds) is used as given;
    a raw cloud several points per voxel is averaged."""
    rng = np.random.default_rng(1)
    lattice = np.stack(np.meshgrid(np.arange(40), np.arange(40), np.arange(3),
                                   indexing="ij"), -1).reshape(-1, 3)
    spaced = ((lattice + 0.5) * preparation.VOXEL_SIZE).astype(np.float32)   # one per voxel
    c = preparation.prepare(spaced, rng, Preparation(num_points=0))
    assert c.steps[-1] == ("voxel_grid_skipped", len(spaced))
    np.testing.assert_array_equal(_rows(c.points), _rows(spaced))
    raw = np.repeat(spaced, 4, axis=0) + rng.normal(0, 0.02, (4 * len(spaced), 3))
    c = preparation.prepare(raw, rng, Preparation(num_points=0))
    assert c.steps[-1][0] == "voxel_grid"
    assert c.steps[-1][1] < preparation.ALREADY_VOXELISED_SHARE * len(raw)


def test_too_few_points_left_named_with_the_flag(tmp_path):
    """A step that leaves fewer points than the network takes says so, naming the cloud and the
    flag, instead of the network refusing an anonymous cloud (issue 27)."""
    rng = np.random.default_rng(7)
    blob = np.array([1.1, 2.1, 3.1]) + rng.normal(0, 1e-3, (20000, 3))   # within one voxel
    with pytest.raises(PointCloudError, match=r"scan\.bin: its 20,000 points lie in 1 voxel of "
                       r"the 0\.2 m VoxelGrid \(averaged: 1 point\), fewer than the 64 points "
                       r"the network needs; pass a smaller --voxel_size"):
        preparation.prepare(blob, rng, Preparation(), "scan.bin")
    assert len(preparation.prepare(blob, rng, Preparation(voxel_size=0)).points) == 16384
    pts = rng.uniform(-20, 20, (3000, 3))
    with pytest.raises(PointCloudError, match=r"source: --max_range=2 m keeps \d+ of its 3,000 "
                       r"points, fewer than the 64 .*--max_range"):
        preparation.prepare(pts, rng, Preparation(max_range=2.0), "source")
    with pytest.raises(PointCloudError, match=r"source: --num_points=10 keeps that many of its "
                       r"3,000 points, fewer than the 64 .*--num_points"):
        preparation.prepare(pts, rng, Preparation(voxel_size=0, num_points=10), "source")
    small = preparation.prepare(pts[:50], rng, Preparation(voxel_size=0))   # given small: as is
    assert len(small.points) == 50


def test_load_points_names_duplicates(tmp_path):
    path = tmp_path / "scan.npy"
    np.save(path, np.tile([[3.0, 4.0, 5.0]], (20000, 1)))
    with pytest.raises(PointCloudError, match=rf"{path}: its 20,000 points are copies of 1 "
                       r"distinct point"):
        preparation.load_points(path, min_points=64)
