"""FPR at 95 % recall against a brute-force sweep over every threshold."""
import numpy as np
import pytest

from featnet_jax.evaluation.fpr import (fpr95, fpr95_from_descriptors, fpr_at_recall,
                                        threshold_at_recall)


def _brute_force(pos, neg, recall):
    """Lowest FPR over all thresholds (every observed distance) whose recall >= target."""
    best = None
    for t in np.concatenate([pos, neg]):
        rec = np.sum(pos <= t) / pos.size
        if rec + 1e-12 >= recall:
            fpr = np.sum(neg <= t) / neg.size
            best = fpr if best is None else min(best, fpr)
    return best


@pytest.mark.parametrize("seed", range(6))
@pytest.mark.parametrize("recall", [0.95, 0.5, 1.0])
def test_matches_brute_force(seed, recall):
    rng = np.random.default_rng(seed)
    p, q = rng.integers(1, 60, size=2)
    pos = rng.gamma(2.0, 0.3, size=p)
    neg = rng.gamma(2.0, 0.3, size=q) + rng.uniform(0, 0.8)
    if seed % 2:  # ties between and within the sets
        pos, neg = np.round(pos, 1), np.round(neg, 1)
    assert fpr_at_recall(pos, neg, recall) == pytest.approx(_brute_force(pos, neg, recall))


def test_exact_cases():
    pos = np.arange(1, 21, dtype=float)          # 20 pairs: 95 % recall needs 19 of them
    assert threshold_at_recall(pos) == 19.0
    neg = np.array([0.5, 18.9, 19.0, 19.1, 100.0])
    assert fpr95(pos, neg) == pytest.approx(3 / 5)
    assert fpr95(np.zeros(5), np.ones(7)) == 0.0    # perfectly separated
    assert fpr95(np.ones(5), np.zeros(7)) == 1.0    # inverted


def test_from_descriptors():
    rng = np.random.default_rng(0)
    a = rng.normal(size=(40, 8))
    b = a + rng.normal(scale=0.1, size=a.shape)
    m = np.arange(40) < 20
    b[~m] = rng.normal(size=(20, 8))
    d = np.linalg.norm(a - b, axis=1)
    assert fpr95_from_descriptors(a, b, m) == pytest.approx(_brute_force(d[m], d[~m], 0.95))


def test_bad_input():
    with pytest.raises(ValueError, match="no matching"):
        fpr95(np.array([]), np.ones(3))
    with pytest.raises(ValueError, match="no non-matching"):
        fpr95(np.ones(3), np.array([]))
    with pytest.raises(ValueError, match="non-finite"):
        fpr95(np.array([1.0, np.nan]), np.ones(3))
    with pytest.raises(ValueError, match="shapes"):
        fpr95_from_descriptors(np.ones((3, 2)), np.ones((4, 2)), np.ones(3, bool))
