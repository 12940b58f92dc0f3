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

That count-only rule is now the guard of the trust rule (issue 26, the second half of this
module): on simulated cells of every sensor and scene kind it alone trusted 12.3 % of wrong
answers, most of them overlapping pairs registered one repetition off (aliasing) and clouds of
other places of one layout grid. :class:`TrustEvidence` adds the checks of
:mod:`featnet_jax.verification`; :func:`rule_for` picks the rule for what is known. With both
clouds' viewpoints (raw scans: :mod:`featnet_jax.free_space`), :data:`TRUST_RULE_VIEWPOINTS`, the
guard and a calibrated score of ten statistics, free space among them (held-out cells: 0.28 %
of wrong answers and 70.3 % of correct ones trusted; on fresh cells of seeds 11 and 12 0.5 % and
73.2 %, garages 1.9 %); without, :data:`TRUST_RULE`, bounds on two statistics (0.87 % and
70.9 %; seeds 11 and 12: 1.3 % and 73.9 %, garages 4.7 %). Both fitted by
``benchmarks/trust_calibration.py`` (docs/trust_calibration.md) at r_nms = 0.5 m; the counts
they read move with the keypoint budget, so :data:`TRUST_RULES` holds a pair of rules per
calibrated budget (also r_nms = 0.3 m: :data:`TRUST_RULE_R03`, :data:`TRUST_RULE_VIEWPOINTS_R03`)
and :func:`rule_for` takes the budget of the registration it judges.
"""
from __future__ import annotations

import dataclasses
import hashlib
import json
import math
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


# ---------------------------------------------------------------------------------------------
# The trust rule across sensors and scenes (issue 26): the evidence of featnet_jax.verification
# beside the chance consensus, calibrated with wrong-but-overlapping (aliased) pairs in the data.
# ---------------------------------------------------------------------------------------------

#: The statistics of :class:`TrustEvidence` a trust rule may bound, with their direction: +1 when
#: larger is more trustworthy (the rule needs ``value >= threshold``), -1 when smaller is
#: (``value <= threshold``).
TRUST_STATISTICS: dict[str, int] = {
    "inlier_excess": +1,     # keypoint inliers of the answer beyond the chance consensus
    "mode_lead": +1,         # inliers of the answer minus those of the best distinct mode
    "mode_ratio": -1,        # best distinct mode's inliers / the answer's
    "inlier_spread": +1,     # minor-axis spread of the inliers in x-y, metres
    "spread_share": +1,      # ... over that of all source keypoints (the scene's own width)
    "fitness": +1,           # share of source points within 1 m of the target after ICP
    "fitness_gain": -1,      # ICP's fitness minus RANSAC's: RANSAC's estimate was off
    "icp_shift_m": -1,       # how far the dense clouds' ICP moved RANSAC's estimate, metres
    "icp_shift_deg": -1,     # ... and degrees
    "free_space": -1,        # share of points in space the other sensor saw through (viewpoints)
    "free_space_lead": +1,   # ... of the best distinct mode minus the answer's
}
#: The statistics known only when both clouds' viewpoints are (a raw scan's own origin).
FREE_SPACE_STATISTICS = ("free_space", "free_space_lead")


class TrustEvidence(NamedTuple):
    """What the trust rule judges an answer by (:func:`trust_evidence`).

    Attributes:
      answer: ``"ransac"`` (RANSAC's transform) or ``"icp"`` (ICP's, ``register --icp``).
      num_inliers: putative matches within the RANSAC threshold under the answer.
      num_matches: putative matches.
      null_inliers: the pair's chance consensus.
      second_inliers: inliers of the best distinct RANSAC mode
        (:func:`featnet_jax.verification.distinct_mode`).
      inlier_spread: metres, :func:`featnet_jax.verification.inlier_spread` of RANSAC's inliers.
      keypoint_spread: metres, the same of all valid source keypoints.
      fitness_ransac, fitness_icp: dense overlap under RANSAC's and ICP's transform.
      icp_shift_m, icp_shift_deg: how far ICP moved RANSAC's estimate.
      free_space: :func:`featnet_jax.free_space.free_space_check`'s ``violation`` under the
        dense check's ICP transform (the answer refined): NaN when a viewpoint is unknown.
      free_space_second: the same under the best distinct mode's transform (NaN likewise).
    """

    answer: str
    num_inliers: int
    num_matches: int
    null_inliers: int
    second_inliers: int
    inlier_spread: float
    keypoint_spread: float
    fitness_ransac: float
    fitness_icp: float
    icp_shift_m: float
    icp_shift_deg: float
    free_space: float = float("nan")
    free_space_second: float = float("nan")

    def statistic(self, name: str) -> float:
        """The value of the statistic ``name`` of :data:`TRUST_STATISTICS`."""
        if name == "inlier_excess":
            return float(self.num_inliers - self.null_inliers)
        if name == "mode_lead":
            return float(self.num_inliers - self.second_inliers)
        if name == "mode_ratio":
            return self.second_inliers / max(self.num_inliers, 1)
        if name == "spread_share":
            return self.inlier_spread / max(self.keypoint_spread, 1e-6)
        if name == "fitness":
            return self.fitness_icp
        if name == "fitness_gain":
            return self.fitness_icp - self.fitness_ransac
        if name == "free_space_lead":
            return self.free_space_second - self.free_space
        return float(getattr(self, name))


def icp_answer(fitness_ransac: float, fitness_icp: float) -> str:
    """Which transform ``register --icp`` answers with: ICP's when its dense fitness is not
    below RANSAC's (however far it moved: the trust rule then judges that answer), else
    RANSAC's."""
    return "icp" if fitness_icp >= fitness_ransac else "ransac"


def trust_evidence(num_inliers: int, num_matches: int, null_inliers: int, verification,
                   answer: str = "ransac") -> TrustEvidence:
    """:class:`TrustEvidence` of RANSAC's (``answer="ransac"``, ``num_inliers`` its inliers) or
    ICP's answer (``"icp"``: the matches ICP's transform explains) from a
    :class:`featnet_jax.verification.Verification`."""
    v = verification
    return _evidence(answer, num_inliers, v.icp_inliers, num_matches, null_inliers,
                     v.second_inliers, v.inlier_spread, v.keypoint_spread, v.fitness_ransac,
                     v.fitness_icp, v.icp_shift_m, v.icp_shift_deg, v.free_space_icp,
                     v.free_space_second)


def _evidence(answer, num_inliers, icp_inliers, num_matches, null_inliers, second_inliers,
              inlier_spread, keypoint_spread, fitness_ransac, fitness_icp, icp_shift_m,
              icp_shift_deg, free_space=float("nan"), free_space_second=float("nan")
              ) -> TrustEvidence:
    """The one place an answer's evidence is assembled. ICP's answer is judged by its own
    keypoint support (``icp_inliers``) and by everything else as measured: how far ICP moved
    from RANSAC's estimate and how much dense fitness it gained (keypoints and dense clouds that
    disagree speak against either answer: on the held-out cells of docs/trust_calibration.md,
    ``register --icp`` under :data:`TRUST_RULE_VIEWPOINTS`, judging ICP's answer as its own
    fixed point (no move) trusted 1.3 % of wrong answers, as measured 0.5 %)."""
    if answer == "icp":
        num_inliers = icp_inliers
    return TrustEvidence(answer, int(num_inliers), int(num_matches), int(null_inliers),
                         int(second_inliers), float(inlier_spread), float(keypoint_spread),
                         float(fitness_ransac), float(fitness_icp), float(icp_shift_m),
                         float(icp_shift_deg), float(free_space), float(free_space_second))


def evidence_of_record(record: dict, mode: str = "ransac") -> TrustEvidence:
    """:class:`TrustEvidence` of one JSON line of ``benchmarks/trust_calibration.py``, for the
    answer of ``register`` (``mode="ransac"``) or of ``register --icp`` (``"icp"``)."""
    r = record
    answer = icp_answer(r["fitness_ransac"], r["fitness_icp"]) if mode == "icp" else "ransac"

    def violation(key):
        fs = r.get(key)   # a FreeSpace as a dict, or absent (a viewpoint unknown)
        return (max(fs["violation_src"], fs["violation_tgt"]) if isinstance(fs, dict)
                else float("nan"))
    return _evidence(answer, r["num_inliers"], r["icp_inliers"], r["num_matches"],
                     r["null_inliers"], r["second_inliers"], r["inlier_spread"],
                     r["keypoint_spread"], r["fitness_ransac"], r["fitness_icp"],
                     r["icp_shift_m"], r["icp_shift_deg"], violation("free_space_icp"),
                     violation("free_space_second"))


#: The trust rule: every bound must hold (``name: threshold``; the direction per
#: :data:`TRUST_STATISTICS`). Fitted by ``benchmarks/trust_calibration.py analyse`` for the
#: shipped default (the 4 m cluster ball) on the seed-3 and -4 per-sensor cells collected with
#: the fixed preparation (``PREPARATION_REVISION`` 2; 2,760 pairs; the statistics chosen by
#: two-fold cross-validation there; six significant digits); on the seed-5 and -6 cells it
#: trusts 70.9 % of the correct answers and 0.87 % of the wrong ones (BUILD_NOTES.md section 9,
#: "The re-check with the fixed preparation"; docs/trust_calibration.md). With the 4 m ball the
#: right answer stands far above the chance consensus, so a high count (``inlier_excess``)
#: does the work; ``icp_shift_m`` catches an answer the dense clouds do not hold.
TRUST_RULE: dict[str, float] = {"inlier_excess": 46, "icp_shift_m": 0.709562}


@dataclasses.dataclass(frozen=True)
class TrustScore:
    """A linear score of an answer's statistics (a logistic regression of correct against wrong
    answers, fitted by ``benchmarks/trust_calibration.py analyse``):
    ``bias + sum_i weight_i * clip((direction_i * value_i - mean_i) / scale_i, +-CLIP)``; an
    answer is trusted when the score reaches ``threshold``.

    Attributes:
      names: the statistics (:data:`TRUST_STATISTICS`). mean, scale: their standardisation
        (signed values, calibration set). weights, bias: the regression. threshold: the cut.
    """

    names: tuple[str, ...]
    mean: tuple[float, ...]
    scale: tuple[float, ...]
    weights: tuple[float, ...]
    bias: float
    threshold: float

    #: Standardised values are clipped to this many scales (an ICP that diverged 300 m away
    #: or 500 inliers weigh as much as a clear case, no more).
    CLIP = 4.0

    def contributions(self, evidence: TrustEvidence) -> dict[str, float]:
        """Each statistic's term of the score (``weight * clipped standardised value``)."""
        out = {}
        for n, m, sc, w in zip(self.names, self.mean, self.scale, self.weights):
            z = (TRUST_STATISTICS[n] * evidence.statistic(n) - m) / sc
            out[n] = w * min(max(z, -self.CLIP), self.CLIP)
        return out

    def value(self, evidence: TrustEvidence) -> float:
        """The score of ``evidence`` (log-odds that the answer is correct, as calibrated)."""
        return self.bias + sum(self.contributions(evidence).values())

    def to_dict(self) -> dict:
        return dataclasses.asdict(self)


class ScoredRule(NamedTuple):
    """A trust rule of bounds that must all hold (``guard``, as :data:`TRUST_RULE`) and then a
    :class:`TrustScore` that must reach its threshold."""

    guard: dict[str, float]
    score: TrustScore


#: The trust rule when both viewpoints are known (raw scans in their sensor frames), so that the
#: free-space statistics are: fitted as :data:`TRUST_RULE` with ``--viewpoints_only`` (2,600
#: pairs of seeds 3 and 4); on seeds 5 and 6 it trusts 70.3 % of the correct answers and 0.28 %
#: of the wrong ones.
TRUST_RULE_VIEWPOINTS: dict[str, float] | ScoredRule = ScoredRule(
    {"inlier_excess": 16},
    TrustScore(names=("inlier_excess", "mode_lead", "mode_ratio", "inlier_spread",
                      "spread_share", "fitness_gain", "icp_shift_m", "icp_shift_deg",
                      "free_space", "free_space_lead"),
               mean=(51.188, 37.9771, -0.480647, 5.82534, 0.624156, -0.036522, -0.724816,
                     -2.7496, -0.0453966, 0.0676028),
               scale=(43.6327, 42.6025, 0.28135, 3.53545, 0.316783, 0.0760597, 0.914138,
                      3.59239, 0.0455749, 0.087453),
               weights=(-0.253116, 2.18312, 0.297111, 0.857788, 0.686836, -0.0273031, 1.99525,
                        0.725777, 1.3204, 0.510696),
               bias=-0.0127122, threshold=2.75213))


#: The keypoint budget (r_nms, metres) at which :data:`TRUST_RULE` and
#: :data:`TRUST_RULE_VIEWPOINTS` were fitted (the push-broom weights' 0.5 m).
RULE_NMS_RADIUS = 0.5

#: The trust rule without viewpoints for r_nms = 0.3 m, fitted for the earlier default (the
#: same weights with the paper's 2 m ball) before the preparation fix, not refitted since
#: (BUILD_NOTES.md section 9): bounds fitted by
#: ``benchmarks/trust_calibration.py analyse`` on the seed-2, -3 and -4 cells collected at
#: ``--nms_radius 0.3`` (4,140 pairs), read once on the seed-5 cells (BUILD_NOTES.md section 9:
#: 55.2 % of correct answers and 1.7 % of wrong ones trusted; with viewpoints, the rule below,
#: 66.7 % and 0.5 %).
#: The guard, the chance consensus, and the inlier counts the bounds read move with the number
#: and spacing of the keypoints, hence one rule per budget.
TRUST_RULE_R03: dict[str, float] = {"inlier_excess": 16, "mode_ratio": 0.450373,
                                    "spread_share": 0.545477, "icp_shift_m": 0.586317}

#: The trust rule with both viewpoints for r_nms = 0.3 m (fitted as :data:`TRUST_RULE_R03`,
#: ``--viewpoints_only``; six significant digits, so that it decides every calibration pair as
#: the fit did).
TRUST_RULE_VIEWPOINTS_R03: ScoredRule = ScoredRule(
    {"inlier_excess": 16},
    TrustScore(names=("inlier_excess", "mode_lead", "mode_ratio", "inlier_spread",
                      "spread_share", "fitness_gain", "icp_shift_m", "icp_shift_deg",
                      "free_space", "free_space_lead"),
               mean=(44.0874, 25.9078, -0.589859, 4.79384, 0.539338, -0.0455142, -1.37981,
                     -4.38977, -0.0541087, 0.0623306),
               scale=(31.9502, 29.2484, 0.27114, 3.6574, 0.335398, 0.0935632, 4.77161, 9.35947,
                      0.0577345, 0.104556),
               weights=(0.306668, -0.0528321, 0.4916, 1.10274, 1.00635, -0.0816304, 8.26606,
                        0.737948, 1.65099, 0.881425),
               bias=-2.91986, threshold=2.22439))

#: The calibrated rules per keypoint budget: r_nms (metres) -> (the rule without viewpoints,
#: the rule with both). A budget between two calibrated ones is judged by the nearest.
TRUST_RULES: dict[float, tuple[dict[str, float], dict[str, float] | ScoredRule]] = {
    RULE_NMS_RADIUS: (TRUST_RULE, TRUST_RULE_VIEWPOINTS),
    0.3: (TRUST_RULE_R03, TRUST_RULE_VIEWPOINTS_R03),
}


def rule_record(rule: dict[str, float] | ScoredRule) -> dict:
    """``rule`` as a JSON-ready dict (bounds as they are; a :class:`ScoredRule` as ``{"guard",
    "score"}``): what `register`'s output and the loop-closure caches record."""
    if isinstance(rule, dict):
        return dict(rule)
    return {"guard": dict(rule.guard), "score": rule.score.to_dict()}


def rules_record() -> dict[str, dict]:
    """Every rule of :data:`TRUST_RULES` as JSON-ready dicts, ``{"0.5": {"without": ...,
    "with_viewpoints": ...}, ...}``: what a cached verdict depends on (a change of the rules
    must not leave old verdicts in a cache)."""
    return {f"{r:g}": {"without": rule_record(without), "with_viewpoints": rule_record(with_vp)}
            for r, (without, with_vp) in sorted(TRUST_RULES.items())}


def rules_digest() -> str:
    """A short SHA-256 (16 hex digits) of :func:`rules_record`: what a cache of verdicts or an
    evaluation's ``settings.json`` records, so that results judged by other rules are not
    reused as if judged by these."""
    text = json.dumps(rules_record(), sort_keys=True)
    return hashlib.sha256(text.encode()).hexdigest()[:16]


def calibrated_radius(nms_radius: float) -> float:
    """The r_nms of :data:`TRUST_RULES` nearest ``nms_radius`` (metres; ties: the larger)."""
    return min(TRUST_RULES, key=lambda r: (abs(r - nms_radius), -r))


def rule_for(evidence: TrustEvidence, nms_radius: float = RULE_NMS_RADIUS
             ) -> dict[str, float] | ScoredRule:
    """The shipped rule that judges ``evidence`` of a registration whose keypoints were
    suppressed at ``nms_radius`` (metres): of the budget :func:`calibrated_radius` picks, the
    rule with viewpoints when the free-space statistic is known, else the one without."""
    without, with_viewpoints = TRUST_RULES[calibrated_radius(nms_radius)]
    return with_viewpoints if math.isfinite(evidence.free_space) else without


def _bound_failure(evidence: TrustEvidence, bounds: dict[str, float]) -> str | None:
    for name, t in bounds.items():
        v = evidence.statistic(name)
        if (v >= t) if TRUST_STATISTICS[name] > 0 else (v <= t):
            continue
        return _why(evidence, name, f"the calibrated rule needs {name} "
                    f"{'>=' if TRUST_STATISTICS[name] > 0 else '<='} {t:.3g}, here {v:.3g}")
    return None


def trust_failure(evidence: TrustEvidence, rule: dict[str, float] | ScoredRule | None = None,
                  nms_radius: float = RULE_NMS_RADIUS) -> str | None:
    """Why ``evidence`` is not trusted under ``rule`` (default :func:`rule_for` at
    ``nms_radius``, metres: the shipped rule for the budget and what is known), as one line for
    the user naming the first bound that fails or, for a score, the statistic that weighs most
    against the answer; None when trusted."""
    rule = rule_for(evidence, nms_radius) if rule is None else rule
    if isinstance(rule, dict):
        return _bound_failure(evidence, rule)
    failed = _bound_failure(evidence, rule.guard)
    if failed is not None:
        return failed
    score = rule.score
    value = score.value(evidence)
    if value >= score.threshold:
        return None
    terms = score.contributions(evidence)
    worst = min(terms, key=terms.get)
    return _why(evidence, worst, f"the calibrated score of the evidence is {value:.2f}, it "
                f"needs {score.threshold:.2f}; {worst} = {evidence.statistic(worst):.3g} weighs "
                "most against it")


def _why(e: TrustEvidence, name: str, bound: str) -> str:
    """The user's line for a failed check of ``name`` (``bound``: what the rule needed)."""
    if name == "inlier_excess":
        return (f"registration not trusted: {e.num_inliers} inliers among {e.num_matches} "
                f"matches against {e.null_inliers} by chance (the matches randomly re-paired); "
                f"{bound}: the clouds may not overlap")
    if name in ("mode_lead", "mode_ratio"):
        return (f"registration not trusted: a second, distinct RANSAC answer has "
                f"{e.second_inliers} inliers against the best's {e.num_inliers} ({bound}): "
                "repeated structure (columns, racks, bays, facades) makes the answer ambiguous")
    if name in ("inlier_spread", "spread_share"):
        return (f"registration not trusted: the inliers lie along one line (spread "
                f"{e.inlier_spread:.1f} m of the keypoints' {e.keypoint_spread:.1f} m; {bound}): "
                "one row of a repeated structure, not the whole scene")
    if name in ("icp_shift_m", "icp_shift_deg", "fitness_gain"):
        return (f"registration not trusted: ICP on the dense clouds moved the estimate by "
                f"{e.icp_shift_m:.2f} m, {e.icp_shift_deg:.1f} deg, dense fitness "
                f"{e.fitness_ransac:.3f} -> {e.fitness_icp:.3f} ({bound}): the keypoints and "
                "the dense clouds disagree" + (", RANSAC's answer is off" if e.answer == "ransac"
                                               else " on the answer"))
    if name in FREE_SPACE_STATISTICS:
        return (f"registration not trusted: aligned so, {e.free_space:.1%} of the points lie in "
                f"space the other sensor saw through ({bound}): the answer contradicts what the "
                "sensors saw (repeated structure matched one period off, or other places)")
    return (f"registration not trusted: only {e.fitness_icp:.1%} of the source points lie within "
            f"1 m of the target once aligned ({bound}): the clouds barely overlap")
