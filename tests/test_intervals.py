"""featnet_jax/evaluation/intervals.py against plain references: the Wilson interval against its
closed form worked by hand, McNemar against scipy's binomtest on constructed pairs, the paired
bootstrap's determinism under a seed and its sign on a known difference."""
from __future__ import annotations

import math

import numpy as np
import pytest
from scipy.stats import binomtest

from featnet_jax.evaluation import intervals as I

Z95 = 1.959963984540054


def _wilson_by_hand(k: int, n: int, z: float = Z95) -> tuple[float, float]:
    p = k / n
    centre = (p + z * z / (2 * n)) / (1 + z * z / n)
    half = z / (1 + z * z / n) * math.sqrt(p * (1 - p) / n + z * z / (4 * n * n))
    return centre - half, centre + half


@pytest.mark.parametrize("k,n", [(17, 20), (9, 10), (1, 4), (50, 100), (3, 40)])
def test_wilson_matches_closed_form(k, n):
    assert I.wilson_interval(k, n) == pytest.approx(_wilson_by_hand(k, n), abs=1e-12)


def test_wilson_known_values_and_edges():
    lo, hi = I.wilson_interval(17, 20)                 # 85 %: [63.96, 94.76] %
    assert (round(100 * lo, 2), round(100 * hi, 2)) == (63.96, 94.76)
    n = 10                                             # 0 / n: [0, z^2 / (n + z^2)]
    assert I.wilson_interval(0, n) == pytest.approx((0.0, Z95 ** 2 / (n + Z95 ** 2)))
    assert I.wilson_interval(n, n) == pytest.approx((n / (n + Z95 ** 2), 1.0))
    lo90, hi90 = I.wilson_interval(17, 20, level=0.90)
    assert lo < lo90 < 0.85 < hi90 < hi                # narrower at 90 %
    a, b = I.wilson_interval(3, 40), I.wilson_interval(37, 40)
    assert a == pytest.approx((1 - b[1], 1 - b[0]))    # symmetric in successes / failures
    for bad in ((5, 0), (-1, 3), (4, 3)):
        with pytest.raises(ValueError):
            I.wilson_interval(*bad)
    with pytest.raises(ValueError):
        I.wilson_interval(1, 2, level=1.0)


def test_mcnemar_against_binomtest():
    # 30 pairs: 20 both, 7 A only, 2 B only, 1 neither
    a = np.array([True] * 20 + [True] * 7 + [False] * 2 + [False])
    b = np.array([True] * 20 + [False] * 7 + [True] * 2 + [False])
    perm = np.random.default_rng(0).permutation(len(a))
    r = I.mcnemar(a[perm], b[perm])
    assert (r.a_only, r.b_only) == (7, 2)
    assert r.p_value == pytest.approx(binomtest(7, 9, 0.5).pvalue)
    assert r.p_value == pytest.approx(2 * sum(math.comb(9, i) for i in range(3)) / 2 ** 9)
    swapped = I.mcnemar(b, a)                          # symmetric p, counts swapped
    assert (swapped.a_only, swapped.b_only, swapped.p_value) == (2, 7, pytest.approx(r.p_value))
    assert I.mcnemar(a, a) == I.McNemar(b_only=0, a_only=0, p_value=1.0)
    assert I.mcnemar([True] * 12, [False] * 12).p_value == pytest.approx(2 / 2 ** 12)
    with pytest.raises(ValueError):
        I.mcnemar(a, b[:-1])


def test_paired_bootstrap_deterministic_and_signed():
    rng = np.random.default_rng(3)
    overlap = rng.integers(50, 200, size=40)
    correct_b = rng.binomial(overlap, 0.10)
    correct_a = np.minimum(overlap, correct_b + rng.binomial(overlap, 0.08))  # A clearly better
    args = (correct_a, overlap, correct_b, overlap)
    r1 = I.paired_bootstrap_precision(*args, np.random.default_rng(7), n_boot=500)
    r2 = I.paired_bootstrap_precision(*args, np.random.default_rng(7), n_boot=500)
    assert r1 == r2                                    # the seed decides
    diff, lo, hi, p = r1
    assert diff == pytest.approx(correct_a.sum() / overlap.sum() - correct_b.sum() / overlap.sum())
    assert 0 < lo < diff < hi and p < 0.01
    d, lo_, hi_, p_ = I.paired_bootstrap_precision(correct_b, overlap, correct_a, overlap,
                                                   np.random.default_rng(7), n_boot=500)
    assert d == pytest.approx(-diff) and hi_ < 0 and p_ < 0.01
    d, lo_, hi_, p_ = I.paired_bootstrap_precision(correct_a, overlap, correct_a, overlap,
                                                   np.random.default_rng(7), n_boot=200)
    assert (d, lo_, hi_, p_) == (0.0, 0.0, 0.0, 1.0)   # the same model: no difference
    nan = I.paired_bootstrap_precision([0, 0], [0, 0], [1, 2], [5, 5],
                                       np.random.default_rng(0), n_boot=10)
    assert all(math.isnan(x) for x in nan)
    with pytest.raises(ValueError):
        I.paired_bootstrap_precision([], [], [], [], np.random.default_rng(0))
