"""Whether a RANSAC registration can be trusted: the evidence and the calibrated rule.

RANSAC always returns its best model, also for two clouds of different places (then a handful
of chance inliers, found only at the iteration cap). The evidence of a result
(:class:`Evidence`: inlier count, inlier ratio, whether RANSAC hit its cap) is compared with a
rule calibrated on data (:data:`ACCEPT_STATISTIC` >= :data:`ACCEPT_THRESHOLD`), not guessed.

Calibration (``python benchmarks/failure_calibration.py --data_dir=/work/data/synth
--cache_dir=CACHE --clouds=80 --non_overlapping=300``; docs/failure_calibration.md): shipped
weights, the default preparation of :func:`featnet_jax.pipeline.prepare`, default RANSAC, seed 0,
on the 83 overlapping test pairs among the first 80 test clouds of the synthetic dataset
(``test_models/groundtruths.txt``; 82 registered correctly: RTE < 2 m, RRE < 5 deg) against 300
pairs of those clouds whose centres are > 100 m apart (different simulated worlds). Inlier ratio:
correct pairs >= 0.0258 (25 of 968), non-overlapping pairs <= 0.0244 (25 of 1024); the
threshold 0.0258 accepts 0 of 300 non-overlapping pairs (0 %) and 82 of 82 correct pairs
(100 %). The inlier count separates worse (>= 25 keeps all correct pairs but accepts 3 of 300,
1 %); stopping before the iteration cap keeps only 38 %. The margin is thin (the classes touch):
expect about 1 % false accepts on other data.
"""
from __future__ import annotations

from typing import NamedTuple

#: The statistic of :class:`Evidence` the rule thresholds (a field name): RANSAC inliers /
#: putative matches.
ACCEPT_STATISTIC = "inlier_ratio"
#: Accept a registration when ``ACCEPT_STATISTIC >= ACCEPT_THRESHOLD``: the smallest inlier
#: ratio of a correctly registered calibration pair (25 / 968), above every non-overlapping
#: pair's (at most 0.0244); figures in the module docstring.
ACCEPT_THRESHOLD = 0.0258


class Evidence(NamedTuple):
    """What a RANSAC result offers to judge it by.

    Attributes:
      num_inliers: RANSAC inliers of the final model.
      num_matches: putative matches (valid source keypoints).
      iterations: adaptive RANSAC iteration count.
      max_iterations: RANSAC's iteration cap.
    """

    num_inliers: int
    num_matches: int
    iterations: int
    max_iterations: int

    @property
    def inlier_ratio(self) -> float:
        """Inliers / putative matches (0 without matches)."""
        return self.num_inliers / self.num_matches if self.num_matches else 0.0

    @property
    def hit_cap(self) -> bool:
        """RANSAC stopped at its iteration cap, not by its 99 % confidence rule."""
        return self.iterations >= self.max_iterations

    def statistic(self, name: str) -> float:
        """The value of the statistic ``name`` (``num_inliers``, ``inlier_ratio``,
        ``not_hit_cap`` as 0/1)."""
        if name == "not_hit_cap":
            return float(not self.hit_cap)
        return float(getattr(self, name))


#: The statistics the calibration compares (larger = more trustworthy).
STATISTICS = ("num_inliers", "inlier_ratio", "not_hit_cap")


def rejection_reason(evidence: Evidence, statistic: str = ACCEPT_STATISTIC,
                     threshold: float = ACCEPT_THRESHOLD) -> str | None:
    """Why ``evidence`` does not meet the calibrated rule, as a message for the user, or None."""
    value = evidence.statistic(statistic)
    if value >= threshold:
        return None
    cap = " at the iteration cap" if evidence.hit_cap else ""
    return (f"registration not trusted: {evidence.num_inliers} RANSAC inliers among "
            f"{evidence.num_matches} matches ({evidence.inlier_ratio:.1%}), {evidence.iterations} "
            f"iterations{cap}; the calibrated rule needs {statistic} >= {threshold:g} "
            f"(clouds of different places score below it): the clouds may not overlap")
