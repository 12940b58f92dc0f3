"""Loop-closure candidates: scan pairs that the trajectory says may see the same place.

A drive's trajectory (odometry, or GPS/INS positions) drifts, so two scans of one place can
appear farther apart than they are; the search radius grows with the distance travelled
between them. Scans close in time are neighbours by construction, not revisits: a candidate
needs a minimum gap, in frames or in seconds.
"""
from __future__ import annotations

from typing import NamedTuple

import numpy as np
from scipy.spatial import cKDTree

#: Default search radius between two scans' positions by the trajectory, metres.
RADIUS_M = 10.0
#: Default expected drift of the trajectory per metre travelled (3 %: a hand-held
#: Lidar-inertial odometry's; KITTI's odometry benchmark ranks vehicle methods at 0.5-2 %
#: translation error). Too small, and revisits the odometry has drifted apart are missed (a
#: simulated hall walked there and back, 1.5-2.3 % drift: 15 of 68 revisits had no candidate at
#: 1 %); larger only adds candidates, and :data:`MAX_PER_SCAN` bounds them.
DRIFT_PER_M = 0.03
#: Default minimum gap between the two scans of a candidate, seconds (with stamps) or frames.
MIN_GAP = 30.0
#: Default most candidates kept per scan (the nearest by the trajectory): a revisit whose
#: nearest candidate is not trusted (a repeated structure leaves two answers) is often closed by
#: the next one.
MAX_PER_SCAN = 3


class Candidate(NamedTuple):
    """One candidate loop edge: scan ``j`` (earlier) against scan ``i`` (later).

    Attributes:
      i, j: scan indices, ``j < i``.
      distance_m: the two positions' distance by the trajectory, metres.
      radius_m: the radius the pair was searched within (``radius + drift * travelled``).
      travelled_m: distance travelled between the two scans by the trajectory, metres.
    """

    i: int
    j: int
    distance_m: float
    radius_m: float
    travelled_m: float


def travelled(positions: np.ndarray) -> np.ndarray:
    """Cumulative distance travelled, ``(N,)`` float64 metres, of ``positions (N, 3)``."""
    steps = np.linalg.norm(np.diff(np.asarray(positions, np.float64), axis=0), axis=1)
    return np.r_[0.0, np.cumsum(steps)]


def propose(positions: np.ndarray, stamps: np.ndarray, radius_m: float = RADIUS_M,
            drift_per_m: float = DRIFT_PER_M, min_gap: float = MIN_GAP,
            max_per_scan: int = MAX_PER_SCAN) -> list[Candidate]:
    """The candidate pairs of a trajectory.

    A pair ``(i, j)``, ``j < i``, is a candidate when ``stamps[i] - stamps[j] >= min_gap`` and
    the positions lie within ``radius_m + drift_per_m * travelled(j -> i)`` metres; of each
    scan ``i``'s candidates the ``max_per_scan`` nearest are kept (0: all).

    Args:
      positions: (N, 3) float64 metres, one per scan (the trajectory's translations).
      stamps: (N,) float64 seconds, or frame indices (then ``min_gap`` counts frames).
      radius_m, drift_per_m, min_gap, max_per_scan: as above (the module's constants).
    Returns:
      the candidates, ordered by ``i`` then distance.
    """
    positions = np.asarray(positions, np.float64)
    stamps = np.asarray(stamps, np.float64)
    if positions.ndim != 2 or positions.shape[1] != 3 or len(stamps) != len(positions):
        raise ValueError(f"positions (N, 3) and stamps (N,) expected, got {positions.shape} "
                         f"and {stamps.shape}")
    if not radius_m > 0 or drift_per_m < 0 or max_per_scan < 0:
        raise ValueError(f"radius_m > 0, drift_per_m >= 0 and max_per_scan >= 0 expected, got "
                         f"{radius_m}, {drift_per_m}, {max_per_scan}")
    s = travelled(positions)
    reach = radius_m + drift_per_m * float(s[-1]) if len(s) else radius_m
    tree = cKDTree(positions)
    out: list[Candidate] = []
    for i in range(len(positions)):
        near = [j for j in tree.query_ball_point(positions[i], reach) if j < i
                and stamps[i] - stamps[j] >= min_gap]
        found = []
        for j in near:
            d = float(np.linalg.norm(positions[i] - positions[j]))
            r = radius_m + drift_per_m * float(s[i] - s[j])
            if d <= r:
                found.append(Candidate(i, int(j), d, r, float(s[i] - s[j])))
        found.sort(key=lambda c: c.distance_m)
        out.extend(found[:max_per_scan] if max_per_scan else found)
    return out


def prior_radius(candidate: Candidate, drift_per_m: float, floor_m: float) -> float:
    """How far the trajectory's relative pose of a candidate may be off, metres: the drift
    accumulated between its scans (``drift_per_m * travelled``), at least ``floor_m``."""
    return max(floor_m, drift_per_m * candidate.travelled_m)
