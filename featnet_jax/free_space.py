"""Free-space consistency of a registration: what each sensor saw through (issue 26).

A Lidar return at range ``r`` along a ray says that the ray crossed empty space up to ``r``. Two
scans registered correctly agree on that: the points of one, mapped into the other's frame, lie
on or behind what the other sensor saw, or where it did not look. A registration one repetition
off (a bay of a garage, a span of columns, a facade) aligns the repeated structure and puts the
rest (end walls, ramps, parked cars, the other scan's ground) in space the other sensor saw
through. The keypoint inliers and the dense fitness cannot see that; the viewpoints can. This is
the visibility check of map-merging and loop-closure verification, on two clouds with known
sensor positions (a raw scan's own origin; ``test_models/viewpoints.txt`` of the simulator).

:func:`depth_image` bins one cloud by direction from its viewpoint (azimuth x elevation cells of
:data:`BIN_DEG`, 2 deg) and keeps the nearest return per cell, then the nearest over each cell's
3 x 3 neighbourhood (a conservative free-space extent: a point near a depth edge is never counted
against the far side). :func:`violations` counts the points of another cloud that fall in
observed cells more than :data:`MARGIN_M` + :data:`RELATIVE_MARGIN` x depth in front of that
extent, beyond :data:`MIN_RANGE_M` (a sensor's blind zone sees nothing). :func:`free_space_check`
does both directions of a pair. NumPy only; a few milliseconds per pair.
"""
from __future__ import annotations

from typing import NamedTuple

import numpy as np

#: Angular cell of the depth image, degrees (azimuth and elevation). Chosen on the trust
#: calibration's seed-2 cells (docs/trust_calibration.md): 2 deg separates correct from aliased
#: answers well (AUC 0.845 against 0.816 at 1 deg, 0.855 at 1.5 deg, 0.809 at 2.5 deg, 0.794 at
#: 3 deg) and cuts the share of a VLP-16's correct pairs seen through to about a quarter (its
#: beams are 2 deg apart: median 1.8 % against 6.8 % at 1 deg, 2.3 % at 1.5 deg).
BIN_DEG = 2.0
#: A point counts as seen through when it lies this far (metres) in front of the free-space
#: extent of its cell, plus :data:`RELATIVE_MARGIN` of that extent: sensor noise, the 0.2 m
#: voxels and the spread of ranges inside one cell at grazing incidence.
MARGIN_M = 0.5
RELATIVE_MARGIN = 0.05
#: Points nearer the viewpoint than this (metres) are not judged: a sensor's blind zone.
MIN_RANGE_M = 2.0


class DepthImage(NamedTuple):
    """The free space one cloud's sensor saw (:func:`depth_image`).

    Attributes:
      viewpoint: (3,) float64, the sensor position in the cloud's frame, metres.
      extent: (H, W) float64, metres: per direction cell the nearest return over its 3 x 3
        neighbourhood (``inf`` where no return: no evidence).
      bin_deg: the cell size, degrees.
    """

    viewpoint: np.ndarray
    extent: np.ndarray
    bin_deg: float


def _cells(rel: np.ndarray, bin_deg: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Rows, columns and ranges of ``rel (N, 3)`` (points minus the viewpoint): elevation rows
    from -90 deg, azimuth columns from -180 deg."""
    r = np.linalg.norm(rel, axis=1)
    el = np.degrees(np.arcsin(np.clip(rel[:, 2] / np.maximum(r, 1e-9), -1.0, 1.0)))
    az = np.degrees(np.arctan2(rel[:, 1], rel[:, 0]))
    h, w = int(round(180.0 / bin_deg)), int(round(360.0 / bin_deg))
    row = np.clip(((el + 90.0) / bin_deg).astype(np.int64), 0, h - 1)
    col = np.clip(((az + 180.0) / bin_deg).astype(np.int64), 0, w - 1)
    return row, col, r


def depth_image(points: np.ndarray, viewpoint: np.ndarray, bin_deg: float = BIN_DEG
                ) -> DepthImage:
    """The nearest return per direction cell seen from ``viewpoint (3,)`` of ``points (N, 3)``
    (metres, one frame), dilated to the nearest over each cell's 3 x 3 neighbourhood (azimuth
    wraps round)."""
    vp = np.asarray(viewpoint, np.float64)
    row, col, r = _cells(np.asarray(points, np.float64)[:, :3] - vp, bin_deg)
    h, w = int(round(180.0 / bin_deg)), int(round(360.0 / bin_deg))
    near = np.full((h, w), np.inf)
    np.minimum.at(near, (row, col), r)
    padded = np.pad(near, ((1, 1), (0, 0)), constant_values=np.inf)
    extent = np.full((h, w), np.inf)
    for dr in (0, 1, 2):
        band = padded[dr:dr + h]
        for dc in (-1, 0, 1):
            extent = np.minimum(extent, np.roll(band, dc, axis=1))
    return DepthImage(vp, extent, float(bin_deg))


def violations(image: DepthImage, points: np.ndarray) -> tuple[int, int]:
    """``(seen through, judged)``: of ``points (N, 3)`` in the image's frame (metres), those
    beyond :data:`MIN_RANGE_M` in an observed cell (``judged``) and, of them, those more than
    ``MARGIN_M + RELATIVE_MARGIN * extent`` in front of the cell's free-space extent."""
    row, col, r = _cells(np.asarray(points, np.float64)[:, :3] - image.viewpoint, image.bin_deg)
    ext = image.extent[row, col]
    judged = np.isfinite(ext) & (r > MIN_RANGE_M)
    seen_through = judged & (r < ext - MARGIN_M - RELATIVE_MARGIN * np.where(judged, ext, 0.0))
    return int(seen_through.sum()), int(judged.sum())


class FreeSpace(NamedTuple):
    """Free-space consistency of one registration, both ways (:func:`free_space_check`).

    Attributes:
      violation_src: share of the judged target points (mapped into the source frame) that lie in
        space the source sensor saw through.
      violation_tgt: the same of the source points in the target's depth image.
      judged_src, judged_tgt: how many points each share is of.
    """

    violation_src: float
    violation_tgt: float
    judged_src: int
    judged_tgt: int

    @property
    def violation(self) -> float:
        """The larger of the two shares (0 when neither side judged a point)."""
        return max(self.violation_src, self.violation_tgt)


def _share(seen: int, judged: int) -> float:
    return seen / judged if judged else 0.0


def free_space_check(points_src: np.ndarray, viewpoint_src: np.ndarray, points_tgt: np.ndarray,
                     viewpoint_tgt: np.ndarray, T: np.ndarray, bin_deg: float = BIN_DEG
                     ) -> FreeSpace:
    """How far the registration ``T (4, 4)`` (source -> target frame) puts each cloud in space
    the other sensor saw through.

    Args:
      points_src, points_tgt: (N1, >=3), (N2, >=3) the clouds, metres, their own frames.
      viewpoint_src, viewpoint_tgt: (3,) where each sensor stood in its cloud's frame, metres.
      T: (4, 4) source -> target.
    Returns:
      :class:`FreeSpace`.
    """
    T = np.asarray(T, np.float64)
    ps = np.asarray(points_src, np.float64)[:, :3]
    pt = np.asarray(points_tgt, np.float64)[:, :3]
    Rinv, tinv = T[:3, :3].T, -T[:3, :3].T @ T[:3, 3]
    s_src, n_src = violations(depth_image(ps, viewpoint_src, bin_deg), pt @ Rinv.T + tinv)
    s_tgt, n_tgt = violations(depth_image(pt, viewpoint_tgt, bin_deg), ps @ T[:3, :3].T + T[:3, 3])
    return FreeSpace(_share(s_src, n_src), _share(s_tgt, n_tgt), n_src, n_tgt)


#: :func:`seen_from`'s direction cell, degrees, and how much farther than the nearest return of
#: its cell a point must lie (relative, plus :data:`MARGIN_M`) to count as hidden behind it.
HIDDEN_BIN_DEG = 0.5
HIDDEN_RELATIVE = 0.1
#: A cloud is taken as one scan seen from a point when at most this share of its points hides
#: behind another point of its direction cell. Measured (prepared clouds, 2026-12-18): simulated
#: scans from their true sensor positions 0.2-3.2 % (VLP-16 to OS0-128, HDL-64E, terrestrial,
#: Livox, garages, halls, streets, forest; the same clouds from 3 m off 2.2-5.7 %); the real
#: Oxford example submaps from their frame origin 9.9 % and 13.7 %, simulated push-broom
#: windows 14.5-15.2 %.
SCAN_HIDDEN_MAX = 0.05


def hidden_share(points: np.ndarray, viewpoint: np.ndarray, bin_deg: float = HIDDEN_BIN_DEG
                 ) -> float:
    """Share of ``points (N, 3)`` lying more than ``HIDDEN_RELATIVE`` x range + ``MARGIN_M``
    behind the nearest point of their direction cell seen from ``viewpoint (3,)`` (metres): near
    0 for one scan from there (each ray returns once), large for a map accumulated along a
    path."""
    p = np.asarray(points, np.float64)[:, :3]
    if not len(p):
        return 0.0
    row, col, r = _cells(p - np.asarray(viewpoint, np.float64), bin_deg)
    h, w = int(round(180.0 / bin_deg)), int(round(360.0 / bin_deg))
    near = np.full((h, w), np.inf)
    np.minimum.at(near, (row, col), r)
    return float(np.mean(r > near[row, col] * (1.0 + HIDDEN_RELATIVE) + MARGIN_M))


def seen_from(points: np.ndarray, viewpoint: np.ndarray) -> bool:
    """Whether ``points (N, 3)`` look like one scan seen from ``viewpoint (3,)`` (metres):
    :func:`hidden_share` at most :data:`SCAN_HIDDEN_MAX`."""
    return hidden_share(points, viewpoint) <= SCAN_HIDDEN_MAX
