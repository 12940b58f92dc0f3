"""featnet_jax.refinement: ICP from an estimate and its scoring, built once (icp_check) and
apart (icp_refine, icp_fitness); which answer register keeps: tests/test_registration_pipeline.py."""
from __future__ import annotations

import numpy as np
import pytest

from featnet_jax.geometry import make_transform, rotation_z, rte, transform_points
from featnet_jax.refinement import icp_check, icp_fitness, icp_refine


def _scene(rng, n=4000):
    floor = np.c_[rng.uniform(-10, 10, n), rng.uniform(-10, 10, n), np.zeros(n)]
    wall = np.c_[rng.uniform(-10, 10, n // 2), np.full(n // 2, 10.0), rng.uniform(0, 3, n // 2)]
    side = np.c_[np.full(n // 2, -10.0), rng.uniform(-10, 10, n // 2), rng.uniform(0, 3, n // 2)]
    box = np.c_[rng.uniform(2, 3, n // 4), rng.uniform(-4, -2, n // 4), rng.uniform(0, 1.5, n // 4)]
    return np.concatenate([floor, wall, side, box])


def test_icp_check_is_icp_fitness_then_icp_refine():
    rng = np.random.default_rng(0)
    tgt = _scene(rng)
    T = make_transform(rotation_z(0.05), np.array([0.3, -0.2, 0.0]))
    src = transform_points(np.linalg.inv(T), tgt)
    T0 = np.eye(4)
    before, after = icp_check(src, tgt, T0)
    ref_before = icp_fitness(src, tgt, T0)
    ref_after = icp_refine(src, tgt, T0)
    np.testing.assert_array_equal(before.transform, T0)
    # the same computation (Open3D sums over threads: equal up to rounding)
    assert before.fitness == pytest.approx(ref_before.fitness, rel=1e-9)
    assert before.inlier_rmse == pytest.approx(ref_before.inlier_rmse, rel=1e-9)
    np.testing.assert_allclose(after.transform, ref_after.transform, atol=1e-9)
    assert rte(after.transform, T) < 0.02 and after.inlier_rmse < before.inlier_rmse
    # fewer iterations stop earlier (further from the truth or equal)
    _, short = icp_check(src, tgt, T0, max_iterations=1)
    assert rte(short.transform, T) >= rte(after.transform, T) - 1e-9
