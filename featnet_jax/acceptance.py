"""Whether a RANSAC registration can be trusted: the evidence and the calibrated rule.

RANSAC always returns its best model, also for two clouds of different places (then a handful
of chance inliers, found only at the iteration cap). How many inliers chance gives depends on
the pair (dense, compact keypoint sets give more), so each pair's count is judged against its
own chance consensus: the same RANSAC on the same matches with the target side randomly
re-paired (:func:`featnet_jax.registration.null_inliers`, 3 re-pairings, the largest count).
The evidence of a result (:class:`Evidence`: inlier count, inlier ratio, whether RANSAC hit its
cap, the chance consensus) is compared with a rule calibrated on data
(:data:`ACCEPT_STATISTIC` >= :data:`ACCEPT_THRESHOLD`), not guessed.

Calibration (``python3 benchmarks/failure_calibration.py --data_dir /work/data/synth
--cache_dir CACHE --non_overlapping 600``; docs/failure_calibration.md): shipped weights, the
default preparation of :func:`featnet_jax.preparation.prepare`, default RANSAC, key
``PRNGKey(0)`` for RANSAC and the re-pairings, on all 206 overlapping test pairs of the
synthetic dataset (``test_models/groundtruths.txt``; 200 registered correctly: RTE < 2 m,
RRE < 5 deg) against 600 pairs of its test clouds whose centres are > 100 m apart (different
simulated worlds). Target (issue 18): accept <= 1 % of the non-overlapping pairs and >= 99 % of
the correct ones. Inlier excess (inliers - chance inliers) >= 16 accepts 6 of 600
non-overlapping pairs (1.00 %) and 199 of 200 correct pairs (99.5 %): both targets met, with no
margin on the false accepts (>= 17: 4 of 600, 0.67 %, and 198 of 200, 99.0 %). No other
statistic meets both: inlier count >= 23 gives 5 of 600 (0.83 %) and 197 of 200 (98.5 %), >= 21
13 of 600 (2.17 %) and 199 of 200; inlier ratio the same as the count (1,024 matches per pair);
inlier lift (inliers / chance inliers) >= 4.14 gives 6 of 600 and 197 of 200; stopping before
the cap 0 of 600 but only 115 of 200 (57.5 %). The classes touch: expect about 1 % false
accepts on other data. Cost: 3 extra RANSAC runs to the cap per pair (about 30 ms on 2 CPU
cores; 75 ms per pair in the calibration run, JIT included, on a shared CPU).
"""
from __future__ import annotations

from typing import NamedTuple

#: The statistic of :class:`Evidence` the rule thresholds (a field name): RANSAC inliers beyond
#: the pair's chance consensus.
ACCEPT_STATISTIC = "inlier_excess"
#: Accept a registration when ``ACCEPT_STATISTIC >= ACCEPT_THRESHOLD``: the smallest threshold
#: accepting at most 1 % of the calibration's non-overlapping pairs (6 of 600) while keeping
#: >= 99 % of its correct pairs (199 of 200); figures in the module docstring.
ACCEPT_THRESHOLD = 16


class Evidence(NamedTuple):
    """What a RANSAC result offers to judge it by.

    Attributes:
      num_inliers: RANSAC inliers of the final model.
      num_matches: putative matches (valid source keypoints).
      iterations: adaptive RANSAC iteration count.
      max_iterations: RANSAC's iteration cap.
      null_inliers: the pair's chance consensus: most inliers of the same RANSAC on the same
        matches with the target side randomly re-paired
        (:func:`featnet_jax.registration.null_inliers`).
    """

    num_inliers: int
    num_matches: int
    iterations: int
    max_iterations: int
    null_inliers: int

    @property
    def inlier_ratio(self) -> float:
        """Inliers / putative matches (0 without matches)."""
        return self.num_inliers / self.num_matches if self.num_matches else 0.0

    @property
    def hit_cap(self) -> bool:
        """RANSAC stopped at its iteration cap, not by its 99 % confidence rule."""
        return self.iterations >= self.max_iterations

    @property
    def inlier_excess(self) -> int:
        """Inliers beyond the pair's chance consensus: ``num_inliers - null_inliers``."""
        return self.num_inliers - self.null_inliers

    @property
    def inlier_lift(self) -> float:
        """Inliers over the pair's chance consensus: ``num_inliers / max(null_inliers, 1)``."""
        return self.num_inliers / max(self.null_inliers, 1)

    def statistic(self, name: str) -> float:
        """The value of the statistic ``name`` (one of :data:`STATISTICS`; ``not_hit_cap`` as
        0/1)."""
        if name == "not_hit_cap":
            return float(not self.hit_cap)
        return float(getattr(self, name))


#: The statistics the calibration compares (larger = more trustworthy).
STATISTICS = ("num_inliers", "inlier_ratio", "not_hit_cap", "inlier_excess", "inlier_lift")


def rejection_reason(evidence: Evidence, statistic: str = ACCEPT_STATISTIC,
                     threshold: float = ACCEPT_THRESHOLD) -> str | None:
    """Why ``evidence`` does not meet the calibrated rule, as a message for the user, or None."""
    value = evidence.statistic(statistic)
    if value >= threshold:
        return None
    cap = " at the iteration cap" if evidence.hit_cap else ""
    return (f"registration not trusted: {evidence.num_inliers} RANSAC inliers among "
            f"{evidence.num_matches} matches ({evidence.inlier_ratio:.1%}), {evidence.iterations} "
            f"iterations{cap}, against {evidence.null_inliers} by chance (the matches randomly "
            f"re-paired); the calibrated rule needs {statistic} >= {threshold:g}, here "
            f"{value:g} (clouds of different places score below it): the clouds may not overlap")
