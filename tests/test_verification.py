"""The checks of featnet_jax.verification and the trust rule of featnet_jax.acceptance (issue 26),
against plain NumPy references on constructed cases."""
from __future__ import annotations

import jax
import numpy as np
import pytest

from featnet_jax import acceptance as acc
from featnet_jax.config import RansacConfig
from featnet_jax.features import Features
from featnet_jax.geometry import make_transform, rotation_z, transform_points
from featnet_jax.verification import (DISTINCT_RESIDUAL, distinct_mode, inlier_spread,
                                      matched_pairs, residuals, verify)


def test_residuals_match_numpy():
    rng = np.random.default_rng(0)
    src, dst = rng.normal(size=(50, 3)), rng.normal(size=(50, 3))
    T = make_transform(rotation_z(0.3), np.array([1.0, -2.0, 0.5]))
    ref = np.array([np.linalg.norm(T[:3, :3] @ s + T[:3, 3] - d) for s, d in zip(src, dst)])
    np.testing.assert_allclose(residuals(src, dst, T), ref, rtol=1e-12)


def test_inlier_spread_line_and_grid():
    t = np.linspace(0, 30, 40)
    line = np.c_[t, 0.5 * t, np.zeros_like(t)]
    assert inlier_spread(line) < 1e-6
    g = np.stack(np.meshgrid(np.arange(-5, 6), np.arange(-5, 6)), -1).reshape(-1, 2)
    grid = np.c_[g, np.zeros(len(g))].astype(float)
    # minor-axis standard deviation of a square grid = the std of one coordinate (ddof 1)
    assert inlier_spread(grid) == pytest.approx(np.std(g[:, 0], ddof=1), rel=1e-9)
    assert inlier_spread(grid[:2]) == 0.0


def _two_mode_matches(rng, n1=60, n2=40, n_out=100, period=3.0):
    """Matches explained by T1 (n1), by T1 shifted one period along x (n2), and outliers."""
    T1 = make_transform(rotation_z(0.4), np.array([2.0, 1.0, 0.0]))
    T2 = T1.copy()
    T2[0, 3] += period
    src = rng.uniform(-20, 20, size=(n1 + n2 + n_out, 3))
    dst = np.empty_like(src)
    dst[:n1] = transform_points(T1, src[:n1])
    dst[n1:n1 + n2] = transform_points(T2, src[n1:n1 + n2])
    dst[n1 + n2:] = rng.uniform(-20, 20, size=(n_out, 3))
    return src.astype(np.float32), dst.astype(np.float32), T1, T2


def test_distinct_mode_finds_the_repetition():
    src, dst, T1, T2 = _two_mode_matches(np.random.default_rng(1))
    valid = np.ones(len(src), bool)
    n2, T = distinct_mode(src, dst, valid, T1, jax.random.PRNGKey(0))
    assert 38 <= n2 <= 45                       # the second mode's own matches (and chance)
    assert np.linalg.norm(T[:3, 3] - T2[:3, 3]) < 0.5
    # no second mode: only T1's matches and outliers
    src1, dst1, T1, _ = _two_mode_matches(np.random.default_rng(2), n2=0)
    n_single, _ = distinct_mode(src1, dst1, np.ones(len(src1), bool), T1, jax.random.PRNGKey(0))
    assert n_single < 15
    # the matches the best model explains (residual <= DISTINCT_RESIDUAL) never count
    near = dst1.copy()
    near[:60] += np.float32([DISTINCT_RESIDUAL * 0.9, 0, 0])
    n_near, _ = distinct_mode(src1, near, np.ones(len(src1), bool), T1, jax.random.PRNGKey(0))
    assert n_near < 15


def _features(points: np.ndarray, desc: np.ndarray) -> Features:
    m = len(points)
    return Features(points.astype(np.float32), desc.astype(np.float32),
                    np.linspace(1, 0, m).astype(np.float32), np.zeros(m, np.float32),
                    np.ones(m, bool), np.int32(m))


def _room(rng, n=6000):
    """A box room with two walls of columns: walls, floor, a few boxes (metres)."""
    parts = [np.c_[rng.uniform(-15, 15, n), rng.uniform(-8, 8, n), np.zeros(n)],
             np.c_[rng.uniform(-15, 15, n // 3), np.full(n // 3, 8.0), rng.uniform(0, 4, n // 3)],
             np.c_[np.full(n // 4, -15.0), rng.uniform(-8, 8, n // 4), rng.uniform(0, 4, n // 4)]]
    for cx in (-9.0, -2.0, 6.0):
        k = n // 10
        parts.append(np.c_[cx + rng.uniform(0, 1.5, k), rng.uniform(-3, -1.0, k),
                           rng.uniform(0, 2.0, k)])
    return np.concatenate(parts)


def test_verify_correct_and_offset_estimates():
    rng = np.random.default_rng(3)
    tgt = _room(rng)
    T_true = make_transform(rotation_z(0.2), np.array([1.0, 0.5, 0.0]))
    src = transform_points(np.linalg.inv(T_true), tgt) + rng.normal(0, 0.01, tgt.shape)
    # keypoints: 200 exact matches, identity descriptors
    k = rng.choice(len(src), 200, replace=False)
    f_src = _features(src[k], np.eye(200))
    f_tgt = _features(tgt[k], np.eye(200))
    tgt_idx = np.arange(200)
    key = jax.random.PRNGKey(0)
    v = verify(f_src, f_tgt, tgt_idx, T_true, src, tgt, key)
    assert v.fitness_ransac > 0.95 and v.icp_shift_m < 0.05 and v.icp_shift_deg < 0.5
    assert v.icp_inliers == 200 and v.second_inliers < 10 and v.inlier_spread > 3.0
    # an estimate 0.6 m off: ICP on the dense clouds moves back onto the truth
    T_off = T_true.copy()
    T_off[1, 3] += 0.6
    w = verify(f_src, f_tgt, tgt_idx, T_off, src, tgt, key)
    assert 0.4 < w.icp_shift_m < 0.8 and w.fitness_icp >= w.fitness_ransac and w.rmse_icp < 0.1
    src_m, dst_m, valid = matched_pairs(f_src, f_tgt, tgt_idx)
    assert valid.all() and np.allclose(dst_m, tgt[k].astype(np.float32))


def _evidence(**kw) -> acc.TrustEvidence:
    base = dict(answer="ransac", num_inliers=80, num_matches=1024, null_inliers=6,
                second_inliers=8, inlier_spread=6.0, keypoint_spread=8.0, fitness_ransac=0.8,
                fitness_icp=0.82,
                icp_shift_m=0.1, icp_shift_deg=0.3)
    base.update(kw)
    return acc.TrustEvidence(**base)


def test_trust_statistics_and_directions():
    e = _evidence()
    assert e.statistic("inlier_excess") == 74
    assert e.statistic("mode_lead") == 72
    assert e.statistic("mode_ratio") == pytest.approx(0.1)
    assert e.statistic("fitness_gain") == pytest.approx(0.02)
    assert e.statistic("fitness") == pytest.approx(0.82)
    assert set(acc.TRUST_STATISTICS.values()) <= {-1, 1}
    assert all(n in acc.TRUST_STATISTICS for n in acc.TRUST_RULE)


@pytest.mark.parametrize("stat,value,phrase", [
    ("inlier_excess", dict(num_inliers=10), "may not overlap"),
    ("mode_lead", dict(second_inliers=78), "repeated structure"),
    ("icp_shift_m", dict(icp_shift_m=2.8, icp_shift_deg=9.5, fitness_icp=0.96), "disagree"),
    ("inlier_spread", dict(inlier_spread=0.2), "one line"),
])
def test_trust_failure_names_the_failing_bound(stat, value, phrase):
    rule = {"inlier_excess": 16, stat: {"inlier_excess": 16, "mode_lead": 10,
                                        "icp_shift_m": 1.0, "inlier_spread": 1.0}[stat]}
    assert acc.trust_failure(_evidence(), rule) is None
    msg = acc.trust_failure(_evidence(**value), rule)
    assert msg is not None and phrase in msg and "\n" not in msg


def test_icp_answer_and_record_evidence_agree():
    assert acc.icp_answer(0.7, 0.96) == "icp" and acc.icp_answer(0.9, 0.8) == "ransac"
    rec = {"num_inliers": 27, "num_matches": 800, "null_inliers": 5, "second_inliers": 22,
           "inlier_spread": 2.0, "keypoint_spread": 6.0, "fitness_ransac": 0.735,
           "fitness_icp": 0.965,
           "icp_shift_m": 2.77, "icp_shift_deg": 9.55, "icp_inliers": 19}
    e_r = acc.evidence_of_record(rec, "ransac")
    e_i = acc.evidence_of_record(rec, "icp")
    assert e_r.answer == "ransac" and e_r.num_inliers == 27
    assert e_i.answer == "icp" and e_i.num_inliers == 19
    # ICP's answer is judged with its move from RANSAC's estimate as measured (not as its own
    # fixed point): keypoints and dense clouds that disagree speak against either answer
    assert e_i.icp_shift_m == pytest.approx(2.77) and e_i.statistic("fitness_gain") > 0.2
    assert np.isnan(e_i.free_space)
    rec["free_space_icp"] = {"violation_src": 0.02, "violation_tgt": 0.09}
    rec["free_space_second"] = {"violation_src": 0.2, "violation_tgt": 0.1}
    e_v = acc.evidence_of_record(rec)
    assert e_v.free_space == pytest.approx(0.09)
    assert e_v.statistic("free_space_lead") == pytest.approx(0.2 - 0.09)


def test_rule_for_uses_the_free_space_rule_only_when_known():
    assert acc.rule_for(_evidence()) is acc.TRUST_RULE
    assert acc.rule_for(_evidence(free_space=0.01)) is acc.TRUST_RULE_VIEWPOINTS
    rule = acc.TRUST_RULE_VIEWPOINTS
    assert all(n in acc.TRUST_STATISTICS for n in rule.score.names)
    assert any(n in acc.FREE_SPACE_STATISTICS for n in rule.score.names)


def test_each_keypoint_budget_has_its_own_rules():
    assert acc.calibrated_radius(0.5) == acc.RULE_NMS_RADIUS == 0.5
    assert acc.calibrated_radius(0.3) == 0.3 and acc.calibrated_radius(0.25) == 0.3
    assert acc.calibrated_radius(0.4) == 0.5      # halfway: the larger budget's
    assert acc.calibrated_radius(0.9) == 0.5
    e, e_vp = _evidence(), _evidence(free_space=0.01)
    assert acc.rule_for(e, 0.3) is acc.TRUST_RULE_R03
    assert acc.rule_for(e_vp, 0.3) is acc.TRUST_RULE_VIEWPOINTS_R03
    assert acc.rule_for(e_vp, 0.5) is acc.TRUST_RULE_VIEWPOINTS
    for without, with_viewpoints in acc.TRUST_RULES.values():
        # every rule keeps at least the count-only guard of issue 18 (the 4 m ball's bounds
        # ask for more: inlier_excess >= 46)
        assert without["inlier_excess"] >= acc.ACCEPT_THRESHOLD == 16
        assert with_viewpoints.guard["inlier_excess"] >= acc.ACCEPT_THRESHOLD
        assert all(n in acc.TRUST_STATISTICS for n in without)
    # an answer one bound of the 0.3 m rule refuses (its inliers spread over less of the
    # keypoints' extent than it needs) and the 0.5 m rule trusts: the budget decides
    between = _evidence(inlier_spread=0.52 * 8.0)
    assert acc.trust_failure(between, nms_radius=0.5) is None
    msg = acc.trust_failure(between, nms_radius=0.3)
    assert msg is not None and "spread_share" in msg


def test_trust_score_matches_a_plain_reference():
    score = acc.TRUST_RULE_VIEWPOINTS.score
    e = _evidence(free_space=0.03, free_space_second=0.2)
    z = [(acc.TRUST_STATISTICS[n] * e.statistic(n) - m) / sc
         for n, m, sc in zip(score.names, score.mean, score.scale)]
    ref = score.bias + float(np.dot(score.weights, np.clip(z, -score.CLIP, score.CLIP)))
    assert score.value(e) == pytest.approx(ref)
    assert sum(score.contributions(e).values()) + score.bias == pytest.approx(ref)


def test_scored_rule_names_what_weighs_most_against_the_answer():
    good = _evidence(num_inliers=90, second_inliers=10, free_space=0.005, free_space_second=0.3)
    assert acc.trust_failure(good) is None
    # the same keypoint evidence, but a third of the points where the other sensor saw through
    bad = good._replace(free_space=0.33, free_space_second=0.33)
    msg = acc.trust_failure(bad)
    assert msg is not None and "saw through" in msg and "\n" not in msg
    # the guard still comes first
    assert "may not overlap" in acc.trust_failure(good._replace(num_inliers=12))


def test_ransac_config_of_distinct_mode_is_the_pairs():
    # the distinct mode uses the pair's threshold: with a 0.1 m threshold, noisy matches of
    # the repetition (0.3 m noise) give few inliers
    rng = np.random.default_rng(4)
    src, dst, T1, _ = _two_mode_matches(rng)
    dst = dst + rng.normal(0, 0.3, dst.shape).astype(np.float32)
    n_tight, _ = distinct_mode(src, dst, np.ones(len(src), bool), T1, jax.random.PRNGKey(0),
                               RansacConfig(threshold=0.1))
    n_loose, _ = distinct_mode(src, dst, np.ones(len(src), bool), T1, jax.random.PRNGKey(0))
    assert n_tight < n_loose
