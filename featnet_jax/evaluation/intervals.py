"""Uncertainty of the registration figures (NumPy + SciPy): a 95 % interval of a success rate,
and paired tests of two models evaluated on the same pairs (issue 28).

* :func:`wilson_interval`: the Wilson score interval of a binomial proportion (good at small
  ``n`` and at 0 % / 100 %, unlike the normal approximation);
* :func:`mcnemar`: McNemar's exact test of two models' success on the same pairs, the two-sided
  binomial test (p = 1/2) on the discordant pairs;
* :func:`paired_bootstrap_precision`: the difference of pooled precision @1 m (sum of correct
  matches / sum of keypoints in the overlap, as ``metrics.aggregate_registration``) of two models
  on the same pairs, with a percentile interval and a two-sided p, resampling pairs.

SciPy is imported lazily (``scipy.stats`` costs a command's start-up).
"""
from __future__ import annotations

import dataclasses
import math

import numpy as np


def _z(level: float) -> float:
    """The two-sided standard normal quantile of ``level`` (1.96 at 0.95)."""
    if not 0.0 < level < 1.0:
        raise ValueError(f"level must be in (0, 1), got {level}")
    from scipy.stats import norm
    return float(norm.ppf(0.5 + level / 2.0))


def wilson_interval(successes: int, n: int, level: float = 0.95) -> tuple[float, float]:
    """The Wilson score interval of a success rate ``successes / n``.

    ``(p + z^2/2n -+ z sqrt(p(1-p)/n + z^2/4n^2)) / (1 + z^2/n)`` with ``p = successes / n`` and
    ``z`` the two-sided normal quantile of ``level``.

    Args:
      successes: successful trials, 0..n. n: trials, >= 1. level: coverage (0.95: 95 %).
    Returns:
      ``(lo, hi)``, both in [0, 1] (``lo`` 0 at no success, ``hi`` 1 at all).
    """
    successes, n = int(successes), int(n)
    if n < 1 or not 0 <= successes <= n:
        raise ValueError(f"wilson_interval needs 0 <= successes <= n and n >= 1, got "
                         f"{successes} of {n}")
    z = _z(level)
    p = successes / n
    denom = 1.0 + z * z / n
    centre = (p + z * z / (2 * n)) / denom
    half = z / denom * math.sqrt(p * (1.0 - p) / n + z * z / (4 * n * n))
    lo = 0.0 if successes == 0 else max(0.0, centre - half)
    hi = 1.0 if successes == n else min(1.0, centre + half)
    return lo, hi


@dataclasses.dataclass(frozen=True)
class McNemar:
    """McNemar's test of models A and B on the same pairs.

    Attributes:
      b_only: pairs B registered and A did not. a_only: pairs A registered and B did not.
      p_value: exact two-sided p of ``a_only`` among ``a_only + b_only`` discordant pairs
        under p = 1/2 (1.0 without a discordant pair).
    """
    b_only: int
    a_only: int
    p_value: float


def mcnemar(a_success: np.ndarray, b_success: np.ndarray) -> McNemar:
    """McNemar's exact test: is model A's success on the same pairs different from B's?

    Args:
      a_success: (P,) bool, model A's success per pair. b_success: (P,) bool, model B's on the
        same pairs in the same order.
    Returns:
      :class:`McNemar`: the discordant counts and ``scipy.stats.binomtest(a_only, a_only +
      b_only, 0.5)``'s two-sided p.
    """
    a = np.asarray(a_success, bool).reshape(-1)
    b = np.asarray(b_success, bool).reshape(-1)
    if a.shape != b.shape:
        raise ValueError(f"mcnemar: {a.shape} successes of A against {b.shape} of B")
    a_only, b_only = int(np.sum(a & ~b)), int(np.sum(b & ~a))
    if a_only + b_only == 0:
        return McNemar(b_only=0, a_only=0, p_value=1.0)
    from scipy.stats import binomtest
    p = binomtest(a_only, a_only + b_only, 0.5, alternative="two-sided").pvalue
    return McNemar(b_only=b_only, a_only=a_only, p_value=float(min(1.0, p)))


def _pooled(correct: np.ndarray, overlap: np.ndarray) -> np.ndarray:
    """Pooled precision over the last axis: ``sum correct / sum overlap`` (NaN at no overlap)."""
    c, o = correct.sum(axis=-1), overlap.sum(axis=-1)
    with np.errstate(divide="ignore", invalid="ignore"):
        return np.where(o > 0, c / np.where(o > 0, o, 1), np.nan)


def paired_bootstrap_precision(correct_a: np.ndarray, overlap_a: np.ndarray,
                               correct_b: np.ndarray, overlap_b: np.ndarray,
                               rng: np.random.Generator, n_boot: int = 2000,
                               level: float = 0.95) -> tuple[float, float, float, float]:
    """The difference of pooled precision A - B on the same pairs, by a paired bootstrap.

    Each of ``n_boot`` resamples draws P pairs with replacement (the same pairs for A and B) and
    takes ``sum correct_a / sum overlap_a - sum correct_b / sum overlap_b`` over them; a resample
    where a side has no keypoint in the overlap is left out.

    Args:
      correct_a: (P,) model A's correct matches at 1 m per pair (``correct_1m``). overlap_a: (P,)
        its keypoints in the overlap (``n_overlap``). correct_b, overlap_b: (P,) model B's on the
        same pairs in the same order. rng: the seeded generator of the resamples. n_boot:
        resamples. level: coverage of the interval.
    Returns:
      ``(diff, lo, hi, p)``: the difference on all pairs (0..1 scale), the percentile interval
      of the resampled differences, and the two-sided bootstrap p ``min(1, 2 min((#{d* <= 0} +
      1) / (B + 1), (#{d* >= 0} + 1) / (B + 1)))`` over the B kept resamples. All NaN when a side
      has no keypoint in the overlap at all.
    """
    arrays = [np.asarray(x, np.float64).reshape(-1)
              for x in (correct_a, overlap_a, correct_b, overlap_b)]
    n = len(arrays[0])
    if n == 0 or any(len(x) != n for x in arrays):
        raise ValueError("paired_bootstrap_precision needs four (P,) arrays, P >= 1, got "
                         + ", ".join(str(len(x)) for x in arrays))
    if n_boot < 1:
        raise ValueError(f"n_boot must be >= 1, got {n_boot}")
    ca, oa, cb, ob = arrays
    diff = float(_pooled(ca, oa) - _pooled(cb, ob))
    nan = float("nan")
    if math.isnan(diff):
        return nan, nan, nan, nan
    idx = rng.integers(0, n, size=(n_boot, n))
    boot = _pooled(ca[idx], oa[idx]) - _pooled(cb[idx], ob[idx])
    boot = boot[np.isfinite(boot)]
    if len(boot) == 0:
        return diff, nan, nan, nan
    tail = (1.0 - level) / 2.0
    lo, hi = np.quantile(boot, [tail, 1.0 - tail])
    below = (np.sum(boot <= 0.0) + 1) / (len(boot) + 1)
    above = (np.sum(boot >= 0.0) + 1) / (len(boot) + 1)
    p = min(1.0, 2.0 * min(below, above))
    return diff, float(lo), float(hi), float(p)
