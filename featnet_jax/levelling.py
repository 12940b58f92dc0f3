"""Levelling a tilted cloud: the rotation that makes its z axis point up (NumPy).

3DFeat-Net assumes gravity-aligned clouds: its descriptor's canonical frame is a yaw about z
(paper Sec. 3.2), and its training clouds were in INS frames, z up. Hand-held and tilted Lidars
give clouds tilted by ~10 deg and more. :func:`estimate_gravity_rotation` finds the rotation
that levels a cloud, from its ground plane (``method="ground"``: a seeded RANSAC restricted to
near-horizontal planes, the lowest of them, so that a wall, a ceiling or a table top is not taken
as ground) or from a gravity vector the user gives (``method="gravity"``, e.g. from an IMU). The
rotation is the minimal tilt (about the horizontal axis ``up x z``): it changes no yaw. A cloud
without an acceptable ground plane gives the identity with ``method="none"`` and the reason.
"""
from __future__ import annotations

import dataclasses
import math
import warnings

import numpy as np

from featnet_jax.errors import UserError

#: Candidate ground planes have a normal within this angle of the cloud's z axis, degrees: hand-
#: held and tilted Lidars give tilts of ~10 deg (more at times); walls (90 deg) stay out.
MAX_TILT_DEG = 30.0
#: Points within this distance of a plane are its inliers, metres: half the 0.2 m VoxelGrid of
#: the training clouds (paper Sec. 5.1), above Lidar range noise (~2-3 cm) and road camber.
PLANE_DISTANCE = 0.1
#: A ground plane must hold at least this share of the (sampled) points: streets give 0.2-0.6,
#: a room's floor ~0.15-0.3; a 0.2 m slab through a cloud without a plane holds a few percent.
MIN_INLIER_SHARE = 0.1
#: A point this far below a candidate plane (metres) counts against it: the ground has (almost)
#: nothing beneath it, a table top or a sidewalk kerb-high above the road has the road beneath.
BELOW_MARGIN = 0.3
#: Candidates whose share of points beneath them is within this of the lowest one's are equally
#: low; of them the one with the most inliers is the ground (multipath returns below ground, a
#: percent or so of a scan, do not decide).
BELOW_TOLERANCE = 0.02
#: Points (a seeded random subset) the plane is estimated on: the estimate's cost stays bounded
#: (~0.1 s) for raw scans of 10^5 points; the least-squares refit on its ~10^3 ground points
#: has an error far below 0.1 deg.
SAMPLE_POINTS = 4096
#: RANSAC hypotheses (random point triplets): a plane holding a share w of the points is hit by
#: ``HYPOTHESES * w^3`` of them: 2 at w = MIN_INLIER_SHARE, 16 at a typical street's 0.2.
HYPOTHESES = 2048
#: Hypotheses counted against the points at once (memory: SAMPLE_POINTS x this x 8 bytes).
CHUNK = 256
#: Least-squares refits of the chosen plane on its inliers.
REFINE_STEPS = 3
#: Twice the smallest triangle area (|cross product|, m^2) of a triplet used as a hypothesis:
#: smaller triangles give unstable normals.
MIN_CROSS = 1.0
#: Seed of the estimate's own generator (the estimate is deterministic, and it does not use the
#: caller's generator: clouds are levelled without changing their random subsets).
SEED = 0
#: What :attr:`Levelling.method` can be.
METHODS = ("ground", "gravity", "none")


@dataclasses.dataclass(frozen=True)
class Levelling:
    """How a cloud is levelled (:func:`estimate_gravity_rotation`).

    Attributes:
      rotation: (3, 3) float64, det +1: maps the cloud's frame into the levelled frame (z up),
        ``p_levelled = rotation @ p``; the minimal tilt (about ``normal x z``, no yaw change);
        the identity for ``method == "none"``.
      tilt_deg: angle between the estimated up direction and the cloud's z axis, degrees (NaN
        when nothing was estimated).
      normal: (3,) float64 unit up direction in the cloud's frame (the ground plane's normal,
        on the +z side, or ``-gravity``); the cloud's z when nothing was estimated.
      inlier_share: share of the sampled points on the ground plane (NaN for ``"gravity"``).
      method: one of :data:`METHODS`: ``"ground"``, ``"gravity"`` or ``"none"`` (not levelled).
      reason: with ``"none"``: why the cloud is not levelled; else ''.
      height: the frame origin's height above the ground plane along ``normal``, metres (the
        sensor's, for a raw scan); NaN without a ground plane.
    """

    rotation: np.ndarray
    tilt_deg: float
    normal: np.ndarray
    inlier_share: float
    method: str
    reason: str = ""
    height: float = math.nan

    @property
    def levelled(self) -> bool:
        """Whether :attr:`rotation` levels the cloud (``method != "none"``)."""
        return self.method != "none"

    def transform(self) -> np.ndarray:
        """(4, 4) float64: :attr:`rotation` as a transform (about the frame's origin)."""
        T = np.eye(4)
        T[:3, :3] = self.rotation
        return T

    def describe(self) -> str:
        """``"levelled: tilt 9.87 deg (ground plane, 41% of points)"``, ``"levelled: tilt
        3.00 deg (gravity)"`` or ``"not levelled: REASON"``."""
        if self.method == "ground":
            return (f"levelled: tilt {self.tilt_deg:.2f} deg (ground plane, "
                    f"{self.inlier_share:.0%} of points)")
        if self.method == "gravity":
            return f"levelled: tilt {self.tilt_deg:.2f} deg (gravity)"
        return f"not levelled: {self.reason}"

    def to_dict(self) -> dict:
        """JSON-able: ``method``, ``levelled``, ``tilt_deg``, ``normal``, ``inlier_share``,
        ``height``, ``reason``, ``rotation`` (3x3 list)."""
        return {"method": self.method, "levelled": self.levelled, "tilt_deg": self.tilt_deg,
                "normal": np.asarray(self.normal).tolist(), "inlier_share": self.inlier_share,
                "height": self.height, "reason": self.reason,
                "rotation": np.asarray(self.rotation).tolist()}


def not_levelled(reason: str, tilt_deg: float = math.nan, normal=(0.0, 0.0, 1.0),
                 inlier_share: float = math.nan, height: float = math.nan) -> Levelling:
    """A :class:`Levelling` that leaves the cloud as it is (identity, ``method="none"``), with
    ``reason``; an estimate that was not applied may keep its tilt, normal, inlier share and
    height."""
    return Levelling(np.eye(3), float(tilt_deg), np.asarray(normal, np.float64),
                     float(inlier_share), "none", reason, float(height))


# ------------------------------------------------------------------------------ rotations

def tilt_deg(up: np.ndarray) -> float:
    """Angle between the unit vector ``up (3,)`` and +z, degrees (``atan2``: exact near 0)."""
    u = np.asarray(up, np.float64)
    return math.degrees(math.atan2(math.hypot(u[0], u[1]), u[2]))


def tilt_rotation(up: np.ndarray) -> np.ndarray:
    """The minimal rotation taking the direction ``up (3,)`` (any length > 0) to +z: ``(3, 3)``
    float64, det +1, about the horizontal axis ``up x z`` (Rodrigues), so that it changes no
    yaw; ``up`` along -z: 180 deg about x."""
    u = np.asarray(up, np.float64)
    u = u / np.linalg.norm(u)
    v = np.array([u[1], -u[0], 0.0])          # u x z
    c = u[2]
    if c <= -1.0 + 1e-12:
        return np.diag([1.0, -1.0, -1.0])
    vx = np.array([[0.0, -v[2], v[1]], [v[2], 0.0, -v[0]], [-v[1], v[0], 0.0]])
    return np.eye(3) + vx + vx @ vx / (1.0 + c)


# ------------------------------------------------------------------------------ gravity

def parse_vector(text: str, flag: str) -> tuple[float, float, float]:
    """``"gx,gy,gz"`` -> three floats; a :class:`UserError` naming ``flag`` otherwise."""
    parts = [s.strip() for s in str(text).split(",")]
    try:
        values = tuple(float(s) for s in parts)
    except ValueError:
        values = ()
    if len(values) != 3:
        raise UserError(f"{flag}={text!r}: expected three numbers gx,gy,gz (the gravity "
                        f"vector in the cloud's frame, pointing down, e.g. 0,0,-9.81)")
    check_gravity(values, flag, shown=repr(text))
    return values


def check_gravity(gravity, flag: str = "gravity", shown: str | None = None) -> np.ndarray:
    """``gravity`` as a ``(3,)`` float64 vector; a :class:`UserError` naming ``flag`` (and the
    value as ``shown``, default its repr) when it is not three finite numbers or is zero."""
    shown = repr(gravity) if shown is None else shown
    try:
        g = np.asarray(gravity, np.float64)
    except (TypeError, ValueError):
        g = np.full(0, np.nan)
    if g.shape != (3,) or not np.isfinite(g).all():
        raise UserError(f"{flag}={shown}: the gravity vector must be three finite numbers "
                        f"gx,gy,gz")
    if not np.linalg.norm(g) > 0:
        raise UserError(f"{flag}={shown}: the gravity vector is zero (it gives the direction "
                        f"down in the cloud's frame, e.g. 0,0,-9.81)")
    return g


def levelling_from_gravity(gravity, flag: str = "gravity") -> Levelling:
    """The levelling of a cloud whose gravity vector ``gravity (3,)`` (any length, pointing
    down, in the cloud's frame: e.g. an IMU's, negated accelerometer reading at rest) is known:
    the minimal rotation taking ``-gravity`` to +z. A :class:`UserError` naming ``flag`` for a
    vector that is not finite or zero; a warning when it points up (a tilt above 90 deg: an
    accelerometer at rest reads the opposite of gravity)."""
    g = check_gravity(gravity, flag)
    up = -g / np.linalg.norm(g)
    tilt = tilt_deg(up)
    if tilt > 90.0:
        warnings.warn(f"{flag}={tuple(g.tolist())} points up in the cloud's frame: the cloud is "
                      f"levelled by {tilt:.1f} deg (turned over); an accelerometer at rest "
                      f"reads the opposite of gravity: pass its negation if that was meant",
                      stacklevel=2)
    return Levelling(tilt_rotation(up), tilt, up, math.nan, "gravity")


# ------------------------------------------------------------------------------ ground

def _hypotheses(p: np.ndarray, rng: np.random.Generator, cos_max: float, count: int
                ) -> tuple[np.ndarray, np.ndarray]:
    """Planes through random triplets of ``p (N, 3)``: ``(normals (H, 3) unit, +z side;
    offsets (H,))`` with ``n . x + d = 0``, only those within the tilt limit (``n_z >= cos_max``)
    and of triangles not too small (:data:`MIN_CROSS`)."""
    a, b, c = (p[i] for i in rng.integers(0, len(p), size=(3, count)))
    n = np.cross(b - a, c - a)
    length = np.linalg.norm(n, axis=1)
    n = n / np.maximum(length, MIN_CROSS)[:, None]
    n *= np.where(n[:, 2] < 0, -1.0, 1.0)[:, None]
    keep = (length > MIN_CROSS) & (n[:, 2] >= cos_max)
    return n[keep], -np.einsum("ij,ij->i", n[keep], a[keep])


def _counts(p: np.ndarray, normals: np.ndarray, offsets: np.ndarray, distance: float
            ) -> tuple[np.ndarray, np.ndarray]:
    """Per plane: ``(inliers (H,), points more than BELOW_MARGIN beneath it (H,))``."""
    inl = np.empty(len(normals), np.int64)
    below = np.empty(len(normals), np.int64)
    for s in range(0, len(normals), CHUNK):
        dist = p @ normals[s:s + CHUNK].T + offsets[s:s + CHUNK]       # (N, chunk) signed
        inl[s:s + CHUNK] = (np.abs(dist) <= distance).sum(axis=0)
        below[s:s + CHUNK] = (dist < -BELOW_MARGIN).sum(axis=0)
    return inl, below


def _refit(p: np.ndarray, normal: np.ndarray, offset: float, distance: float
           ) -> tuple[np.ndarray, float, int]:
    """Least-squares plane (SVD) of the inliers of ``(normal, offset)``, :data:`REFINE_STEPS`
    times: ``(normal (3,) unit on the +z side, offset, inliers of the last plane)``."""
    for _ in range(REFINE_STEPS):
        on = np.abs(p @ normal + offset) <= distance
        if on.sum() < 3:
            break
        q = p[on]
        centre = q.mean(axis=0)
        normal = np.linalg.svd(q - centre, full_matrices=False)[2][2]
        normal = normal if normal[2] >= 0 else -normal
        offset = -float(normal @ centre)
    return normal, offset, int((np.abs(p @ normal + offset) <= distance).sum())


def ground_levelling(points: np.ndarray, max_tilt_deg: float = MAX_TILT_DEG,
                     distance: float = PLANE_DISTANCE,
                     min_inlier_share: float = MIN_INLIER_SHARE, seed: int = SEED) -> Levelling:
    """The levelling of a cloud by its ground plane (``method="ground"``), or ``"none"``.

    On a seeded random subset of :data:`SAMPLE_POINTS` points: :data:`HYPOTHESES` planes through
    random triplets, kept when their normal lies within ``max_tilt_deg`` of the cloud's z, they
    hold ``min_inlier_share`` of the points within ``distance`` and the points' centroid is not
    below them (by more than ``distance``: a ceiling is not ground); of those, the lowest
    (fewest points more than :data:`BELOW_MARGIN` beneath it, up to :data:`BELOW_TOLERANCE`)
    with the most inliers, refitted by least squares on its inliers, its normal turned to the
    +z side.

    Args:
      points: (N, 3) float64 (or float32), metres, the cloud's frame (z roughly up).
      max_tilt_deg, distance, min_inlier_share: see :data:`MAX_TILT_DEG`,
        :data:`PLANE_DISTANCE`, :data:`MIN_INLIER_SHARE`. seed: the subset's and the
        hypotheses' generator (the caller's generators are not used).
    Returns:
      :class:`Levelling`: ``"ground"`` with the minimal rotation taking the normal to +z, or
      ``"none"`` (identity) with the reason.
    """
    p = np.asarray(points, np.float64)
    if len(p) < 3:
        return not_levelled(f"{len(p)} points: too few for a ground plane")
    rng = np.random.default_rng(seed)
    if len(p) > SAMPLE_POINTS:
        p = p[rng.choice(len(p), SAMPLE_POINTS, replace=False)]
    centroid = p.mean(axis=0)
    p = p - centroid                           # centroid at 0: its height above a plane is d
    normals, offsets = _hypotheses(p, rng, math.cos(math.radians(max_tilt_deg)), HYPOTHESES)
    inl, below = _counts(p, normals, offsets, distance)
    ok = (inl >= min_inlier_share * len(p)) & (offsets > -distance)
    if not ok.any():
        best = int(inl.max()) / len(p) if len(inl) else 0.0
        return not_levelled(f"no ground plane: the largest plane within {max_tilt_deg:g} deg "
                            f"of the z axis holds {best:.0%} of the points (at least "
                            f"{min_inlier_share:.0%} needed)")
    low = below[ok] <= below[ok].min() + BELOW_TOLERANCE * len(p)
    pick = np.flatnonzero(ok)[low][np.argmax(inl[ok][low])]
    normal, offset, count = _refit(p, normals[pick], float(offsets[pick]), distance)
    tilt, share = tilt_deg(normal), count / len(p)
    height = offset - float(normal @ centroid)
    if tilt > max_tilt_deg or share < min_inlier_share or offset <= -distance:
        return not_levelled(f"no ground plane: the refitted plane (tilt {tilt:.1f} deg, "
                            f"{share:.0%} of the points) is not acceptable", tilt, normal, share,
                            height)
    return Levelling(tilt_rotation(normal), tilt, normal, share, "ground", height=height)


def estimate_gravity_rotation(points: np.ndarray, gravity=None, *,
                              max_tilt_deg: float = MAX_TILT_DEG,
                              distance: float = PLANE_DISTANCE,
                              min_inlier_share: float = MIN_INLIER_SHARE, seed: int = SEED,
                              flag: str = "gravity") -> Levelling:
    """The rotation that levels ``points (N, 3)`` (metres, float64): from ``gravity (3,)`` when
    given (:func:`levelling_from_gravity`, ``method="gravity"``; a :class:`UserError` naming
    ``flag`` for a bad vector), else from the ground plane (:func:`ground_levelling`,
    ``"ground"``, or ``"none"`` with the reason)."""
    if gravity is not None:
        return levelling_from_gravity(gravity, flag)
    return ground_levelling(points, max_tilt_deg, distance, min_inlier_share, seed)
