"""How many keypoints a cloud gets, chosen from the cloud (issue 19): the keypoint budget.

The paper keeps ``M = 1,024`` keypoints after NMS with ``r_nms = 0.5 m`` on every Oxford / KITTI
cloud (:data:`REFERENCE_KEYPOINTS`, :data:`REFERENCE_NMS_RADIUS`; ``FeatNetConfig`` defaults).
Clouds of other scenes cover very different areas: a corridor scan occupies ~150 m^2 of floor
plan, a street scan ~1,300 m^2, a forest survey ~2,000 m^2 (1 m cells,
``data/sensor_tests``). The rules below derive a budget ``(M, r_nms)`` from the cloud:

- ``"area"``: keypoints per square metre of occupied floor plan as on a street cloud at the
  reference budget: ``M = REFERENCE_KEYPOINTS * area / REFERENCE_AREA``, ``r_nms`` unchanged;
- ``"spacing"``: ``M`` unchanged and ``r_nms`` scaled with the keypoints' mean spacing,
  ``sqrt(area / M)``, relative to the street cloud's: a compact scene packs its ``M``
  keypoints closer, a large one spreads them out;
- ``"probability"`` (:func:`probability_budget`): ``M`` = the NMS survivors whose calibrated
  probability ``1 - exp(-attention)`` (the shipped detector's ``detector_loss="match"``:
  probability that the keypoint's nearest descriptor is within 1 m of its true match) reaches
  :data:`PROBABILITY_LEVEL`.

Every budget is clipped to ``[MIN_BUDGET_KEYPOINTS, MAX_BUDGET_KEYPOINTS]`` keypoints, rounded
to a multiple of :data:`KEYPOINT_QUANTUM`, and ``[MIN_NMS_RADIUS, MAX_NMS_RADIUS]`` metres.
NumPy only; the study that judged the rules is ``benchmarks/keypoint_budget.py``.
"""
from __future__ import annotations

from typing import NamedTuple

import numpy as np

from featnet_jax.errors import UserError

#: The paper's fixed budget (Oxford / KITTI; ``FeatNetConfig.max_keypoints``, ``nms_radius``).
REFERENCE_KEYPOINTS = 1024
REFERENCE_NMS_RADIUS = 0.5
#: Side of the floor-plan cells of :func:`occupied_area`, metres (0.2 m voxels: a 1 m cell holds
#: up to 25 voxel columns, so one wall or one scan ring occupies it).
AREA_CELL = 1.0
#: Occupied floor plan of a street cloud at :data:`AREA_CELL`, m^2: the median over the street
#: cells of ``data/sensor_tests`` (vehicle Lidars, 30 m crop, 10 pairs each; cell medians
#: 717-1,690 m^2), the scene the reference budget was set for.
REFERENCE_AREA = 1300.0
#: Bounds of a derived budget: below 256 keypoints RANSAC's inlier count falls to chance level;
#: 2,048 is twice the reference (matching and RANSAC cost grow with M).
MIN_BUDGET_KEYPOINTS, MAX_BUDGET_KEYPOINTS = 256, 2048
#: Derived M is rounded to a multiple of this (few compiled shapes).
KEYPOINT_QUANTUM = 64
#: Bounds of a derived r_nms, metres (ETH's 0.3 m and twice the reference).
MIN_NMS_RADIUS, MAX_NMS_RADIUS = 0.25, 1.0
#: ``"probability"``: keypoints whose ``1 - exp(-attention)`` reaches this level count.
PROBABILITY_LEVEL = 0.5
#: The rules of :func:`keypoint_budget` (``"fixed"``: the reference budget).
BUDGET_RULES = ("fixed", "area", "spacing")


class Budget(NamedTuple):
    """A keypoint budget: ``max_keypoints`` M (int) and ``nms_radius`` r_nms (metres)."""

    max_keypoints: int
    nms_radius: float


def occupied_area(points: np.ndarray, cell: float = AREA_CELL) -> float:
    """Floor plan a cloud occupies: distinct ``cell x cell`` squares of x-y holding a point,
    times ``cell**2``.

    Args:
      points: (N, 3) metres (z up; extra columns ignored). cell: metres, > 0.
    Returns:
      m^2 (0.0 for an empty cloud).
    """
    xy = np.asarray(points, np.float64).reshape(-1, np.shape(points)[-1])[:, :2]
    if len(xy) == 0:
        return 0.0
    cells = np.unique(np.floor(xy / cell).astype(np.int64), axis=0)
    return float(len(cells) * cell * cell)


def clip_keypoints(m: float) -> int:
    """``m`` rounded to a multiple of :data:`KEYPOINT_QUANTUM`, clipped to the budget bounds."""
    q = KEYPOINT_QUANTUM * int(np.floor(m / KEYPOINT_QUANTUM + 0.5))
    return int(np.clip(q, MIN_BUDGET_KEYPOINTS, MAX_BUDGET_KEYPOINTS))


def clip_radius(r: float) -> float:
    """``r`` metres clipped to ``[MIN_NMS_RADIUS, MAX_NMS_RADIUS]``."""
    return float(np.clip(r, MIN_NMS_RADIUS, MAX_NMS_RADIUS))


def keypoint_budget(points: np.ndarray, rule: str = "area",
                    reference: Budget = Budget(REFERENCE_KEYPOINTS, REFERENCE_NMS_RADIUS),
                    reference_area: float = REFERENCE_AREA) -> Budget:
    """The budget of one cloud by ``rule`` (one of :data:`BUDGET_RULES`; module docstring).

    Args:
      points: (N, 3) metres, the cloud as the detector receives it.
      rule: ``"fixed"`` (``reference``), ``"area"`` (M proportional to the occupied area) or
        ``"spacing"`` (r_nms proportional to ``sqrt(area / M)``).
      reference: the budget of a cloud of ``reference_area`` m^2.
    Returns:
      :class:`Budget`; ``"area"``: ``(clip_keypoints(M_ref * A / A_ref), r_ref)``,
      ``"spacing"``: ``(M_ref, clip_radius(r_ref * sqrt(A / A_ref)))``.
    Raises:
      UserError: an unknown rule.
    """
    if rule not in BUDGET_RULES:
        raise UserError(f"keypoint budget {rule!r}: choose one of {', '.join(BUDGET_RULES)}")
    if rule == "fixed":
        return Budget(int(reference.max_keypoints), float(reference.nms_radius))
    share = occupied_area(points) / reference_area
    if rule == "area":
        return Budget(clip_keypoints(reference.max_keypoints * share),
                      float(reference.nms_radius))
    return Budget(int(reference.max_keypoints),
                  clip_radius(reference.nms_radius * np.sqrt(share)))


def probability_budget(attention: np.ndarray, level: float = PROBABILITY_LEVEL,
                       nms_radius: float = REFERENCE_NMS_RADIUS) -> Budget:
    """``"probability"``: M = how many candidates reach the calibrated probability ``level``.

    Args:
      attention: (K,) attention of the keypoint candidates that survive NMS at ``nms_radius``
        and the ``beta`` threshold (non-finite entries, padding, are ignored).
      level: probability in (0, 1); a candidate counts when ``1 - exp(-attention) >= level``.
    Returns:
      ``Budget(clip_keypoints(count), nms_radius)``.
    """
    if not 0.0 < level < 1.0:
        raise UserError(f"probability level {level}: must lie in (0, 1)")
    a = np.asarray(attention, np.float64)
    a = a[np.isfinite(a)]
    count = int(np.sum(-np.expm1(-a) >= level))
    return Budget(clip_keypoints(count), float(nms_radius))
