"""featnet_jax/keypoint_budget.py: the budget rules against hand-computed values."""
import math

import numpy as np
import pytest

from featnet_jax.errors import UserError
from featnet_jax.keypoint_budget import (MAX_BUDGET_KEYPOINTS, MAX_NMS_RADIUS,
                                         MIN_BUDGET_KEYPOINTS, REFERENCE_AREA, Budget,
                                         clip_keypoints, keypoint_budget, occupied_area,
                                         probability_budget)


def _floor_plan(cells: int, seed: int = 0) -> np.ndarray:
    """A cloud occupying exactly ``cells`` 1 m squares (a row-major block 50 cells wide), three
    points per square at random heights and offsets inside it."""
    rng = np.random.default_rng(seed)
    k = np.arange(cells)
    corner = np.stack([k % 50, k // 50], axis=1).astype(np.float64) - 20.0
    pts = np.repeat(corner, 3, axis=0) + rng.uniform(0.01, 0.99, (3 * cells, 2))
    return np.column_stack([pts, rng.uniform(-1, 5, 3 * cells)]).astype(np.float32)


def test_occupied_area_counts_cells():
    p = np.array([[0.1, 0.1, 0.0], [0.9, 0.5, 3.0], [1.5, 0.2, 1.0], [-0.5, -0.5, 0.0],
                  [-0.4, -0.1, 2.0]])
    # cells (0, 0) twice, (1, 0), (-1, -1) twice: 3 squares of 1 m^2
    assert occupied_area(p) == 3.0
    # 0.5 m cells: (0,0), (1,1), (3,0), (-1,-1), (-1,-1) -> 4 squares of 0.25 m^2
    assert occupied_area(p, cell=0.5) == 1.0
    assert occupied_area(np.zeros((0, 3))) == 0.0
    assert occupied_area(_floor_plan(650)) == 650.0


@pytest.mark.parametrize("m, expected", [(1000, 1024), (900, 896), (10, MIN_BUDGET_KEYPOINTS),
                                         (5000, MAX_BUDGET_KEYPOINTS), (512, 512)])
def test_clip_keypoints(m, expected):
    assert clip_keypoints(m) == expected


@pytest.mark.parametrize("cells, expected", [
    (650, 512),                      # half the street area: half the keypoints
    (1300, 1024),                    # the reference
    (975, 768),                      # 1024 * 0.75
    (100, MIN_BUDGET_KEYPOINTS),     # 78.8 -> clipped up
    (2800, MAX_BUDGET_KEYPOINTS),    # 2205 -> clipped down
])
def test_area_rule(cells, expected):
    assert int(REFERENCE_AREA) == 1300
    assert keypoint_budget(_floor_plan(cells), "area") == Budget(expected, 0.5)


@pytest.mark.parametrize("cells, expected", [
    (325, 0.25),                     # a quarter of the area: half the spacing
    (1300, 0.5),
    (2080, 0.5 * math.sqrt(1.6)),    # 0.632 m
    (100, 0.25),                     # 0.139 -> clipped up
    (6000, MAX_NMS_RADIUS),          # 1.07 -> clipped down
])
def test_spacing_rule(cells, expected):
    b = keypoint_budget(_floor_plan(cells), "spacing")
    assert b.max_keypoints == 1024
    assert b.nms_radius == pytest.approx(expected, abs=1e-9)


def test_fixed_rule_and_reference():
    assert keypoint_budget(_floor_plan(100), "fixed") == Budget(1024, 0.5)
    b = keypoint_budget(_floor_plan(650), "area", reference=Budget(2048, 0.3))
    assert b == Budget(1024, 0.3)


def test_probability_rule():
    # 1 - exp(-a) >= 0.5  <=>  a >= ln 2 = 0.6931
    a = np.concatenate([np.full(300, 0.70), np.full(100, 0.69), [np.inf, np.nan, -np.inf]])
    assert probability_budget(a, 0.5) == Budget(320, 0.5)            # 300 -> 5 x 64
    # level 0.9: a >= ln 10 = 2.303: none -> the floor
    assert probability_budget(a, 0.9) == Budget(MIN_BUDGET_KEYPOINTS, 0.5)
    assert probability_budget(np.full(1500, 3.0), 0.9, nms_radius=0.3) == Budget(1472, 0.3)


def test_bad_rule_and_level_are_user_errors():
    with pytest.raises(UserError, match="keypoint budget 'big'"):
        keypoint_budget(_floor_plan(10), "big")
    with pytest.raises(UserError, match="probability level"):
        probability_budget(np.ones(3), 1.0)
