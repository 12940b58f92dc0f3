"""The trust rule (featnet_jax/acceptance.py TRUST_RULE) pinned on seeded cases of each class of
its calibration (issue 26; benchmarks/trust_calibration.py, the set of world seed 4, one of the
two the shipped rules were fitted on): pairs made by the per-sensor simulator
(featnet_jax.sim.sensor_tests.scan_pair) and registered by ``pipeline.register`` with the shipped
default (the 4 m cluster ball), as ``register`` registers them (the simulated scans are seen
from their frames' origins, so ``Preparation(viewpoint="auto")`` gives the rule with free space,
``TRUST_RULE_VIEWPOINTS``):

- a correct answer, trusted: a hand-held OS0-128 pair in an indoor hall;
- aliased answers the count-only rule of issue 18 trusted (inlier excess >= 16) and the rule
  refuses, each saying why in one line: a parking garage pair registered bays off (free space
  seen through), another whose second RANSAC answer is as strong as the best, and a corridor
  pair slid along the corridor that the dense clouds' ICP moves 6 m;
- clouds of different places: two garages of one column grid, and a hall against a garage;
- a garage pair registered bays off that the rule without viewpoints trusts (81 inliers beyond
  chance), refused with the scans' viewpoints because the answer puts 9 % or more of the points
  where the other sensor saw through; the hall pair trusted with them too.

The cases were drawn from the calibration records at the keypoint budget the rules were fitted
at, r_nms 0.5 m (:data:`CASE_NMS_RADIUS`, the default's), with the fixed preparation
(PREPARATION_REVISION 2). Two garage cases at r_nms 0.3 m are pinned beside them, judged (as
``register`` judges a registration at that budget) by the rules fitted at 0.3 m,
``acceptance.TRUST_RULES[0.3]``, with the model and world seed those rules were fitted for (the
same weights at the paper's 2 m ball, seed 2).
"""
from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from featnet_jax import pipeline
from featnet_jax.acceptance import ACCEPT_THRESHOLD, TRUST_RULE, trust_failure
from featnet_jax.config import inference_config
from featnet_jax.evaluation.metrics import is_success
from featnet_jax.geometry import rre_deg, rte
from featnet_jax.preparation import Preparation
from featnet_jax.pretrained import load_default
from featnet_jax.sim.sensor_tests import SENSOR_TEST_MATRIX, scan_pair

#: World seed of the calibration set these cases come from.
SEED = 4
#: World seed and cluster ball (metres) of the cases at the candidate budget (the model the
#: 0.3 m rules were fitted for).
CANDIDATE_SEED = 2
CANDIDATE_BALL_RADIUS = 2.0
#: r_nms (metres) of the records the cases were drawn from (the default budget).
CASE_NMS_RADIUS = 0.5
#: The candidate budget of issue 28 (BUILD_NOTES section 9), metres.
CANDIDATE_NMS_RADIUS = 0.3


def _cell(name: str):
    return next(c for c in SENSOR_TEST_MATRIX if c.name == name)


def _cloud(cell: str, idx: int, seed: int = SEED) -> np.ndarray:
    """Cloud ``idx`` of ``cell`` (pair ``idx // 2``), (N, 3) float64 metres."""
    a, b, _, _ = scan_pair(_cell(cell), seed, idx // 2)
    return np.asarray((a, b)[idx % 2][:, :3], np.float64)


def _truth(cell: str, pair: int, seed: int = SEED) -> np.ndarray:
    """Ground truth of pair ``pair``: cloud ``2 pair + 1`` into cloud ``2 pair``'s frame."""
    return scan_pair(_cell(cell), seed, pair)[2]


def _default_at(nms_radius: float, radius: float | None = None):
    """The shipped default weights with their config at ``nms_radius`` (metres), and at the
    cluster ball ``radius`` (metres; None: the config's)."""
    variables, config = load_default()
    if radius is not None:
        config = dataclasses.replace(config, radius=radius)
    return variables, inference_config(config, nms_radius=nms_radius)


@pytest.fixture(scope="module")
def model():
    return _default_at(CASE_NMS_RADIUS)


def _register(model, src, tgt):
    variables, config = model
    return pipeline.register(src, tgt, variables, config)


def test_correct_hall_pair_is_trusted(model):
    cell, pair = "os0_128/indoor_hall", 8
    r = _register(model, _cloud(cell, 2 * pair + 1), _cloud(cell, 2 * pair))
    T = _truth(cell, pair)
    assert is_success(rte(r.transform, T), rre_deg(r.transform, T))
    assert r.success and r.failure is None and r.trust is not None
    assert r.trust.statistic("inlier_excess") >= 60


@pytest.mark.parametrize("cell,pair,why", [
    ("hdl32e/parking_garage", 9, "the answer contradicts what the sensors saw"),
    ("os1_64/parking_garage", 3, "repeated structure (columns, racks, bays, facades) makes"),
    ("os0_128/corridor", 11, "the keypoints and the dense clouds disagree"),
])
def test_aliased_pairs_are_refused(model, cell, pair, why):
    r = _register(model, _cloud(cell, 2 * pair + 1), _cloud(cell, 2 * pair))
    T = _truth(cell, pair)
    assert not is_success(rte(r.transform, T), rre_deg(r.transform, T))   # aliased: wrong
    assert r.trust.statistic("inlier_excess") >= ACCEPT_THRESHOLD  # count-only rule: trusted
    assert not r.success and why in r.failure and "\n" not in r.failure


@pytest.mark.parametrize("src,tgt", [
    (("os1_128/parking_garage", 23), ("os1_128/parking_garage", 0)),  # two garages, one grid
    (("os0_128/indoor_hall", 20), ("hdl32e/parking_garage", 5)),      # a hall, a garage
])
def test_other_places_are_refused(model, src, tgt):
    r = _register(model, _cloud(*src), _cloud(*tgt))
    assert not r.success and r.failure.startswith("registration not trusted")


def _viewpoint(cell: str, idx: int) -> tuple[float, float, float]:
    """Where cloud ``idx``'s sensor stood in its frame (the record's ``sensor_m``)."""
    record = scan_pair(_cell(cell), SEED, idx // 2)[3]
    return tuple(record["scans"][idx % 2]["sensor_m"])


def _register_seen(model, cell, pair):
    """Pair ``pair`` of ``cell`` registered as ``register`` does with both viewpoints known."""
    variables, config = model
    src, tgt = 2 * pair + 1, 2 * pair
    return pipeline.register(_cloud(cell, src), _cloud(cell, tgt), variables, config,
                             preparation=Preparation(viewpoint=_viewpoint(cell, src)),
                             preparation_tgt=Preparation(viewpoint=_viewpoint(cell, tgt)))


@pytest.mark.parametrize("cell,pair", [("vlp16/parking_garage", 11)])
def test_free_space_refuses_garages_one_bay_off(model, cell, pair):
    r = _register_seen(model, cell, pair)
    T = _truth(cell, pair)
    assert not is_success(rte(r.transform, T), rre_deg(r.transform, T))   # aliased: wrong
    assert trust_failure(r.trust, TRUST_RULE) is None      # trusted without the viewpoints
    assert r.trust.free_space > 0.05                       # 9 % or more seen through
    assert not r.success and "the other sensor saw through" in r.failure
    assert "\n" not in r.failure


def test_correct_hall_pair_is_trusted_with_its_viewpoints(model):
    cell, pair = "os0_128/indoor_hall", 8
    r = _register_seen(model, cell, pair)
    T = _truth(cell, pair)
    assert is_success(rte(r.transform, T), rre_deg(r.transform, T))
    assert r.trust.free_space < 0.05 and r.success and r.failure is None


@pytest.fixture(scope="module")
def candidate_model():
    return _default_at(CANDIDATE_NMS_RADIUS, CANDIDATE_BALL_RADIUS)


@pytest.mark.parametrize("cell,pair,correct,why", [
    ("vlp16/parking_garage", 4, True, None),
    ("vlp16/parking_garage", 5, False, "the other sensor saw through"),     # a bay off
])
def test_cases_at_the_candidate_budget(candidate_model, cell, pair, correct, why):
    """Garage pairs of the same set at r_nms 0.3 m: a correct answer trusted, and a wrong one
    that the count-only rule would trust refused by the free space of the scans' own frames."""
    seed = CANDIDATE_SEED
    r = _register(candidate_model, _cloud(cell, 2 * pair + 1, seed), _cloud(cell, 2 * pair, seed))
    T = _truth(cell, pair, seed)
    assert is_success(rte(r.transform, T), rre_deg(r.transform, T)) == correct
    assert r.trust.statistic("inlier_excess") >= ACCEPT_THRESHOLD
    if correct:
        assert r.success and r.failure is None
    else:
        assert not r.success and why in r.failure and "\n" not in r.failure
