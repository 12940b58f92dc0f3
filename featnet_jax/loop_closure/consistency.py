"""Loop edges checked against each other: a trusted edge that disagrees with most of the trusted
edges near it is refused before it enters the graph.

Two loop edges ``(i1, j1, T1)`` and ``(i2, j2, T2)`` (``T = inv(P_i) @ P_j``) of nearby scans
(``|i1 - i2|`` and ``|j1 - j2|`` at most ``window`` frames) predict the odometry between their
``j`` scans from the odometry between their ``i`` scans: ``inv(P_j1) P_j2 = inv(T1) O_i T2`` with
``O_i = inv(P_i1) P_i2``. Over a few frames the odometry is accurate, so two right edges agree
within their own errors; an aliased answer (a repeated facade or column a few metres along)
agrees with the edges that repeat its mistake and disagrees with the rest. This is the pairwise
consistency of PCM (Mangelson et al., ICRA 2018) decided by a local vote instead of a maximum
clique: an edge is refused when more of its neighbours disagree with it than agree.
"""
from __future__ import annotations

from typing import NamedTuple, Sequence

import numpy as np

from featnet_jax.geometry import rre_deg

#: Nearby edges: both scan indices within this many frames, and the agreement tolerance
#: (metres, degrees) of the predicted odometry: the success bounds (2 m, 5 deg) of one edge,
#: a little tighter in rotation since the frames are close.
WINDOW = 5
TOLERANCE_M = 2.0
TOLERANCE_DEG = 4.0


class Vote(NamedTuple):
    """What the nearby trusted edges say of one edge: ``agree`` and ``disagree`` counts."""

    agree: int
    disagree: int

    @property
    def refused(self) -> bool:
        """More neighbours disagree than agree."""
        return self.disagree > self.agree


def _inv(T: np.ndarray) -> np.ndarray:
    out = np.eye(4)
    out[:3, :3] = T[:3, :3].T
    out[:3, 3] = -T[:3, :3].T @ T[:3, 3]
    return out


def disagreement(e1: tuple[int, int, np.ndarray], e2: tuple[int, int, np.ndarray],
                 odometry: np.ndarray) -> tuple[float, float]:
    """``(metres, degrees)`` between the odometry ``inv(P_j1) P_j2`` and the one the two edges
    ``(i, j, T (4, 4))`` predict from ``inv(P_i1) P_i2``; ``odometry (N, 4, 4)`` sensor -> world."""
    (i1, j1, T1), (i2, j2, T2) = e1, e2
    O_i = _inv(odometry[i1]) @ odometry[i2]
    O_j = _inv(odometry[j1]) @ odometry[j2]
    predicted = _inv(T1) @ O_i @ T2
    return float(np.linalg.norm(predicted[:3, 3] - O_j[:3, 3])), rre_deg(predicted, O_j)


def votes(edges: Sequence[tuple[int, int, np.ndarray]], odometry: np.ndarray,
          window: int = WINDOW, tolerance_m: float = TOLERANCE_M,
          tolerance_deg: float = TOLERANCE_DEG) -> list[Vote]:
    """One :class:`Vote` per edge ``(i, j, T (4, 4))``: its neighbours (the other edges with
    both indices within ``window`` frames) that agree within ``tolerance_m`` / ``tolerance_deg``
    (:func:`disagreement`) and those that do not."""
    by_scan: dict[int, list[int]] = {}     # edges by their scan i: only neighbours are compared
    for k, e in enumerate(edges):
        by_scan.setdefault(int(e[0]), []).append(k)
    out = []
    for k, e in enumerate(edges):
        agree = disagree = 0
        near = (m for i in range(int(e[0]) - window, int(e[0]) + window + 1)
                for m in by_scan.get(i, ()))
        for m in near:
            f = edges[m]
            if m == k or abs(e[1] - f[1]) > window:
                continue
            d_m, d_deg = disagreement(e, f, odometry)
            if d_m <= tolerance_m and d_deg <= tolerance_deg:
                agree += 1
            else:
                disagree += 1
        out.append(Vote(agree, disagree))
    return out
