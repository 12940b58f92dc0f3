"""Trajectory files (NumPy in and out): KITTI pose files, TUM, CSV; read, write, relative poses.

A trajectory is ``poses (N, 4, 4) float64``, Lidar (sensor) frame -> world, metres, with
``stamps (N,)`` seconds. Formats (``fmt``; detected from the content when None):

* ``"kitti"``: KITTI odometry pose file, 12 numbers a line, the row-major 3x4 ``[R | t]`` of
  ``P_cam`` (camera ``cam_k`` -> ``cam_0``); no stamps (the frame index is used). With the
  calibration ``Tr`` (velodyne -> camera, :func:`read_kitti_calib`) the Lidar pose is
  ``inv(Tr) @ P_cam @ Tr``; writing with ``calib`` applies the inverse, so read(write(x)) is x.
* ``"tum"``: ``timestamp tx ty tz qx qy qz qw`` (TUM RGB-D), whitespace separated, ``#``
  comments; the quaternion is x y z w (scalar last).
* ``"csv"``: ``timestamp,x,y,z[,qw,qx,qy,qz]``, comma separated, an optional header line; the
  quaternion is w x y z (scalar first). A header naming ``qw qx qy qz`` (or ``x y z`` / ``tx ty
  tz``) in another order is read in its order. Four columns: positions only (below).
  Chosen for a ``.csv`` extension or a comma in the first data line.

Detection: a ``.csv`` extension or a comma in the first data line -> csv; else 12 numbers a
line -> kitti, 8 -> tum; anything else is refused (give ``fmt``). KITTI and TUM are parsed here
rather than with evo's ``file_interface`` readers, which check the first row's column count only,
need single spaces and give no line numbers; the files written are the layout evo's
``write_kitti_poses_file`` / ``write_tum_trajectory_file`` write (values in full float64
precision), so ``evo_ape`` and the KITTI devkit read them.

Positions only (a 4-column CSV): ``orientation`` is False and the rotations are a **guess**
from the direction of travel (:func:`travel_yaw`): level (no roll or pitch), the sensor's x axis
along the horizontal displacement between the scan's neighbours; a scan that has not moved keeps
the previous scan's yaw. Use them for an initial guess and plots, not as measured attitudes.

Every problem of a file raises :class:`TrajectoryError` (a :class:`featnet_jax.errors.UserError`)
naming the file, and the line where there is one: wrong column count, a value that is not a
number, NaN/Inf, a rotation that is not orthonormal, a quaternion far from unit length, an empty
file. Unit quaternions are normalised; rotations within :data:`ORTHONORMAL_TOLERANCE` are
projected onto the nearest rotation (text files round them to a few digits).
"""
from __future__ import annotations

import os
import re
from pathlib import Path
from typing import NamedTuple

import numpy as np

from featnet_jax.errors import UserError
from featnet_jax.geometry import matrix_to_quat

FORMATS = ("kitti", "tum", "csv")
KITTI_COLUMNS = 12          # row-major 3x4 [R | t]
TUM_COLUMNS = 8             # timestamp tx ty tz qx qy qz qw
CSV_COLUMNS = (4, 8)        # timestamp,x,y,z[,qw,qx,qy,qz]
CSV_HEADER_POSE = "timestamp,x,y,z,qw,qx,qy,qz"
CSV_HEADER_POSITION = "timestamp,x,y,z"
TUM_HEADER = "# timestamp tx ty tz qx qy qz qw"
#: Largest |R^T R - I| entry of a stored rotation still accepted (and then re-orthonormalised):
#: KITTI's files print 7 significant digits (errors ~1e-6); a scaled or sheared matrix is refused.
ORTHONORMAL_TOLERANCE = 1e-3
#: Largest | |q| - 1 | of a stored quaternion still accepted (and then normalised).
QUATERNION_NORM_TOLERANCE = 1e-2
#: Horizontal displacement (metres) between a scan's neighbours below which the scan counts as
#: not moved (:func:`travel_yaw` keeps the previous yaw).
STATIONARY_M = 1e-3
CALIB_KEYS = ("Tr", "Tr_velo_to_cam")


class TrajectoryError(UserError, ValueError):
    """A trajectory or calibration file that cannot be read, or whose contents are unusable."""


class Trajectory(NamedTuple):
    """A trajectory read from (or to be written to) a file.

    Attributes:
      poses: (N, 4, 4) float64, Lidar (sensor) frame -> world, metres.
      stamps: (N,) float64 seconds; the frame index 0..N-1 for KITTI pose files (no stamps).
      orientation: False when the file held positions only (rotations guessed from the
        direction of travel, :func:`travel_yaw`).
      format: ``"kitti"``, ``"tum"`` or ``"csv"``: the file's format, written again by
        :func:`write_trajectory` unless it is given another.
    """

    poses: np.ndarray
    stamps: np.ndarray
    orientation: bool
    format: str


# --------------------------------------------------------------------------------- helpers


def _rigid_inverse(T: np.ndarray) -> np.ndarray:
    """Inverse of rigid transforms ``T (..., 4, 4)``: ``[R^T | -R^T t]``."""
    T = np.asarray(T, dtype=np.float64)
    out = np.zeros_like(T)
    Rt = np.swapaxes(T[..., :3, :3], -1, -2)
    out[..., :3, :3] = Rt
    out[..., :3, 3] = -(Rt @ T[..., :3, 3, None])[..., 0]
    out[..., 3, 3] = 1.0
    return out


def relative(poses: np.ndarray, i: int, j: int) -> np.ndarray:
    """The relative pose ``inv(P_i) @ P_j`` of scans ``i`` and ``j``.

    Args:
      poses: (N, 4, 4) float64, sensor -> world, metres. i, j: scan indices.
    Returns:
      (4, 4) float64: maps scan ``j``'s points (its sensor frame) into scan ``i``'s frame.
    """
    poses = np.asarray(poses, dtype=np.float64)
    return _rigid_inverse(poses[i]) @ poses[j]


def _nearest_rotations(R: np.ndarray) -> np.ndarray:
    """The rotations nearest to ``R (..., 3, 3)`` (Frobenius; SVD), det +1."""
    u, _, vt = np.linalg.svd(R)
    d = np.sign(np.linalg.det(u @ vt))
    u = u.copy()
    u[..., :, 2] *= d[..., None]
    return u @ vt


def _check_rotations(R: np.ndarray, where: list[str]) -> np.ndarray:
    """``R (N, 3, 3)`` re-orthonormalised, or a :class:`TrajectoryError` at the first bad
    one's ``where[k]`` (``"FILE, line L"``)."""
    R = np.asarray(R, dtype=np.float64).reshape(-1, 3, 3)
    err = np.abs(np.swapaxes(R, 1, 2) @ R - np.eye(3)).max(axis=(1, 2))
    det = np.linalg.det(R)
    bad = (err > ORTHONORMAL_TOLERANCE) | (det <= 0)
    if bad.any():
        k = int(np.argmax(bad))
        raise TrajectoryError(
            f"{where[k]}: the rotation (the 3x3 block) is not orthonormal (largest |R^T R - I| "
            f"entry {err[k]:.3g}, det {det[k]:.4g}; tolerance {ORTHONORMAL_TOLERANCE:g}): not a "
            "rigid pose")
    return _nearest_rotations(R)


def _quaternion_rotations(q_wxyz: np.ndarray, where: list[str]) -> np.ndarray:
    """``q (N, 4)`` (w, x, y, z) normalised -> rotations (N, 3, 3), or a
    :class:`TrajectoryError` at the first far from unit length."""
    q = np.asarray(q_wxyz, dtype=np.float64).reshape(-1, 4)
    norm = np.linalg.norm(q, axis=1)
    bad = np.abs(norm - 1.0) > QUATERNION_NORM_TOLERANCE
    if bad.any():
        k = int(np.argmax(bad))
        raise TrajectoryError(
            f"{where[k]}: the quaternion has length {norm[k]:.4g}, not a unit quaternion "
            f"(tolerance {QUATERNION_NORM_TOLERANCE:g})")
    w, x, y, z = (q / norm[:, None]).T
    return np.stack([
        np.stack([1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)], -1),
        np.stack([2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)], -1),
        np.stack([2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)], -1),
    ], axis=1)


def track_poses(positions: np.ndarray, baseline_m: float, max_gap_m: float = 20.0
                ) -> np.ndarray:
    """Rough poses of a positions-only trajectory: ``(N, 4, 4)`` float64, the positions with a
    level attitude whose yaw is the direction of travel over ``baseline_m`` metres
    (:func:`travel_yaw`), taken within each stretch of the track between jumps of more than
    ``max_gap_m`` metres from one position to the next (drives put side by side, a GPS
    outage). What a GPS track says of a vehicle's pose: its errors are the fixes' (a couple of
    metres, less between fixes seconds apart) and the vehicle's crab angle; a hand-held or
    reversing sensor does not point where it travels."""
    p = np.asarray(positions, dtype=np.float64).reshape(-1, 3)
    jumps = np.flatnonzero(np.hypot(*np.diff(p[:, :2], axis=0).T) > max_gap_m) + 1
    return np.concatenate([_poses_from_positions(part, baseline_m)
                           for part in np.split(p, jumps)]) if len(p) else np.zeros((0, 4, 4))


def travel_yaw(positions: np.ndarray, baseline_m: float = 0.0) -> np.ndarray:
    """Yaw of a positions-only trajectory guessed from the direction of travel.

    Scan ``k``'s yaw is the direction of the horizontal displacement ``p[k+1] - p[k-1]`` (one
    neighbour at the ends); with ``baseline_m > 0``, of ``p[a] - p[b]`` for the nearest scans
    ``b`` before and ``a`` after ``k`` at least ``baseline_m / 2`` of horizontal travel away (the
    ends where there are none), so that a GPS position's noise of ``sigma`` metres tilts the
    yaw by about ``sigma / baseline_m`` radians instead of ``sigma / spacing``. A scan whose neighbours are less than :data:`STATIONARY_M` apart
    (it has not moved) keeps the previous scan's yaw; scans before the first move take the
    first move's yaw; a trajectory that never moves gets yaw 0. This is a guess: a vehicle's
    heading, not a measured attitude (no roll, pitch, crab angle or reversing).

    Args:
      positions: (N, 3) float64, metres, world frame (z up).
      baseline_m: horizontal travel, metres, between the two positions a yaw is taken from (0:
        the scan's two neighbours).
    Returns:
      (N,) float64 yaw, radians, counter-clockwise about z from the world x axis.
    """
    p = np.asarray(positions, dtype=np.float64).reshape(-1, 3)
    n = len(p)
    yaw = np.zeros(n)
    if n < 2:
        return yaw
    if baseline_m > 0:
        travelled = np.r_[0.0, np.cumsum(np.hypot(*np.diff(p[:, :2], axis=0).T))]
        half = baseline_m / 2
        after = np.minimum(np.searchsorted(travelled, travelled + half, "left"), n - 1)
        before = np.maximum(np.searchsorted(travelled, travelled - half, "right") - 1, 0)
    else:
        after = np.minimum(np.arange(n) + 1, n - 1)
        before = np.maximum(np.arange(n) - 1, 0)
    d = p[after, :2] - p[before, :2]
    moved = np.hypot(d[:, 0], d[:, 1]) >= STATIONARY_M
    if not moved.any():
        return yaw
    heading = np.arctan2(d[:, 1], d[:, 0])
    current = heading[np.argmax(moved)]
    for k in range(n):
        if moved[k]:
            current = heading[k]
        yaw[k] = current
    return yaw


def _poses_from_positions(positions: np.ndarray, baseline_m: float = 0.0) -> np.ndarray:
    """(N, 3) positions -> (N, 4, 4) poses, level, yaw from :func:`travel_yaw` (``baseline_m``
    as there)."""
    yaw = travel_yaw(positions, baseline_m)
    poses = np.tile(np.eye(4), (len(positions), 1, 1))
    c, s = np.cos(yaw), np.sin(yaw)
    poses[:, 0, 0], poses[:, 0, 1], poses[:, 1, 0], poses[:, 1, 1] = c, -s, s, c
    poses[:, :3, 3] = positions
    return poses


def _as_calib(calib: np.ndarray, where: str) -> np.ndarray:
    """``calib`` (4, 4) or (3, 4) -> a checked rigid (4, 4)."""
    c = np.asarray(calib, dtype=np.float64)
    if c.shape == (3, 4):
        c = np.vstack([c, [0.0, 0.0, 0.0, 1.0]])
    if c.shape != (4, 4):
        raise TrajectoryError(f"{where}: calib must be a (4, 4) or (3, 4) transform, got shape "
                              f"{c.shape}")
    if not np.isfinite(c).all():
        raise TrajectoryError(f"{where}: calib holds NaN/Inf values")
    if not np.allclose(c[3], [0.0, 0.0, 0.0, 1.0]):
        raise TrajectoryError(f"{where}: calib's last row is {c[3].tolist()}, not 0 0 0 1")
    c[:3, :3] = _check_rotations(c[:3, :3], [f"{where} (calib)"])[0]
    return c


# --------------------------------------------------------------------------------- reading


def _data_lines(path: str) -> list[tuple[int, str]]:
    """``(line number (1-based), stripped text)`` of the non-blank, non-``#`` lines."""
    if not os.path.exists(path):
        raise TrajectoryError(f"{path}: no such file")
    if os.path.isdir(path):
        raise TrajectoryError(f"{path}: is a directory, not a trajectory file")
    try:
        with open(path, "r", encoding="utf-8-sig") as f:
            text = f.read()
    except UnicodeDecodeError:
        raise TrajectoryError(f"{path}: not a text file") from None
    except PermissionError as e:
        raise TrajectoryError(f"{path}: cannot be read ({e.strerror})") from None
    lines = [(k + 1, s.strip()) for k, s in enumerate(text.splitlines())]
    return [(k, s) for k, s in lines if s and not s.startswith("#")]


def _where(path: str, lines: list[tuple[int, str]]) -> list[str]:
    """``"FILE, line L"`` of each data line."""
    return [f"{path}, line {line}" for line, _ in lines]


def _tokens(text: str, comma: bool) -> list[str]:
    return [t.strip() for t in text.split(",")] if comma else text.split()


def _is_number(tok: str) -> bool:
    try:
        float(tok)
        return True
    except ValueError:
        return False


def _detect(path: str, first: str, line: int) -> str:
    if Path(path).suffix.lower() == ".csv" or "," in first:
        return "csv"
    n = len(first.split())
    if n == KITTI_COLUMNS:
        return "kitti"
    if n == TUM_COLUMNS:
        return "tum"
    raise TrajectoryError(
        f"{path}, line {line}: cannot tell the trajectory format from {n} values a line: KITTI "
        f"pose files have {KITTI_COLUMNS} (a row-major 3x4 matrix), TUM files {TUM_COLUMNS} "
        "(timestamp tx ty tz qx qy qz qw), CSV files are comma separated "
        "(timestamp,x,y,z[,qw,qx,qy,qz]); give the format (kitti, tum, csv)")


def _check_format(fmt: str | None, where: str) -> None:
    if fmt is not None and fmt not in FORMATS:
        raise TrajectoryError(f"{where}: unknown trajectory format '{fmt}'; use one of "
                              f"{', '.join(FORMATS)}")


def _matrix(path: str, lines: list[tuple[int, str]], comma: bool, columns: tuple[int, ...],
            layout: str) -> np.ndarray:
    """Parse ``lines`` into an (N, C) float64 array, C in ``columns`` and equal on every line."""
    expected = None
    rows = []
    for line, text in lines:
        toks = _tokens(text, comma)
        if expected is None:
            if len(toks) not in columns:
                want = " or ".join(str(c) for c in columns)
                raise TrajectoryError(f"{path}, line {line}: {len(toks)} values, expected {want} "
                                      f"({layout})")
            expected = len(toks)
        elif len(toks) != expected:
            raise TrajectoryError(
                f"{path}, line {line}: {len(toks)} values, but the first data line has "
                f"{expected} ({layout})")
        try:
            row = [float(t) for t in toks]
        except ValueError:
            bad = next(t for t in toks if not _is_number(t))
            raise TrajectoryError(f"{path}, line {line}: '{bad}' is not a number ({layout})") \
                from None
        finite = np.isfinite(row)
        if not finite.all():
            col = int(np.argmin(finite)) + 1
            raise TrajectoryError(f"{path}, line {line}: a NaN/Inf value (column {col})")
        rows.append(row)
    return np.array(rows, dtype=np.float64).reshape(len(rows), expected or 0)


def _csv_columns(path: str, header: list[str], line: int) -> list[int]:
    """Column order ``[t, x, y, z(, qw, qx, qy, qz)]`` given by a CSV header line."""
    names = [re.sub(r"[^a-z0-9_]", "", h.lower()) for h in header]
    if len(names) not in CSV_COLUMNS:
        raise TrajectoryError(
            f"{path}, line {line}: the header has {len(names)} columns, expected 4 "
            f"({CSV_HEADER_POSITION}) or 8 ({CSV_HEADER_POSE})")
    order = list(range(len(names)))

    def place(groups: tuple[tuple[str, ...], ...], slots: list[int]) -> None:
        for group in groups:
            if all(g in names for g in group):
                for slot, g in zip(slots, group):
                    order[slot] = names.index(g)
                return

    place((("x", "y", "z"), ("tx", "ty", "tz")), [1, 2, 3])
    if len(names) == 8:
        place((("qw", "qx", "qy", "qz"),), [4, 5, 6, 7])
    if sorted(order) != list(range(len(names))):
        raise TrajectoryError(f"{path}, line {line}: cannot map the header {header} to "
                              f"{CSV_HEADER_POSE if len(names) == 8 else CSV_HEADER_POSITION}")
    return order


def read_trajectory(path: str | os.PathLike, fmt: str | None = None,
                    calib: np.ndarray | None = None) -> Trajectory:
    """Read a trajectory file (KITTI pose file, TUM or CSV; see the module docstring).

    Args:
      path: the file. fmt: ``"kitti"``, ``"tum"``, ``"csv"`` or None (detected).
      calib: KITTI only: ``Tr (4, 4)`` (or (3, 4)) velodyne -> camera
        (:func:`read_kitti_calib`); the poses become Lidar poses ``inv(Tr) @ P_cam @ Tr``.
        None: the file's poses as they are.

    Returns:
      :class:`Trajectory`: ``poses (N, 4, 4)`` float64 sensor -> world, metres; ``stamps (N,)``
      seconds (KITTI: frame index); ``orientation`` False for a positions-only CSV (yaw guessed
      from the travel, :func:`travel_yaw`); ``format``.

    Raises:
      TrajectoryError: missing / empty file, unknown format, a wrong or inconsistent column
        count, a non-number, NaN/Inf, a non-orthonormal rotation or non-unit quaternion (each
        with the file and line), ``calib`` with a non-KITTI file or a non-rigid ``calib``.
    """
    path = os.fspath(path)
    _check_format(fmt, path)
    lines = _data_lines(path)
    if not lines:
        raise TrajectoryError(f"{path}: the file is empty (no data lines, zero poses)")
    fmt = fmt or _detect(path, lines[0][1], lines[0][0])
    if calib is not None and fmt != "kitti":
        raise TrajectoryError(f"{path}: calib (velodyne -> camera) applies to KITTI pose files "
                              f"only, this is read as {fmt}")
    if fmt == "kitti":
        return _read_kitti(path, lines, calib)
    if fmt == "tum":
        return _read_tum(path, lines)
    return _read_csv(path, lines)


def _read_kitti(path: str, lines: list[tuple[int, str]],
                calib: np.ndarray | None) -> Trajectory:
    m = _matrix(path, lines, False, (KITTI_COLUMNS,), "KITTI: 12 numbers, a row-major 3x4 "
                "matrix")
    poses = np.tile(np.eye(4), (len(m), 1, 1))
    poses[:, :3, :] = m.reshape(-1, 3, 4)
    poses[:, :3, :3] = _check_rotations(poses[:, :3, :3], _where(path, lines))
    if calib is not None:
        tr = _as_calib(calib, path)
        poses = _rigid_inverse(tr) @ poses @ tr
    return Trajectory(poses, np.arange(len(poses), dtype=np.float64), True, "kitti")


def _poses_from_quaternions(path: str, lines: list[tuple[int, str]], xyz: np.ndarray,
                            q_wxyz: np.ndarray) -> np.ndarray:
    poses = np.tile(np.eye(4), (len(xyz), 1, 1))
    poses[:, :3, 3] = xyz
    poses[:, :3, :3] = _quaternion_rotations(q_wxyz, _where(path, lines))
    return poses


def _read_tum(path: str, lines: list[tuple[int, str]]) -> Trajectory:
    m = _matrix(path, lines, False, (TUM_COLUMNS,), "TUM: timestamp tx ty tz qx qy qz qw")
    q_wxyz = m[:, [7, 4, 5, 6]]
    return Trajectory(_poses_from_quaternions(path, lines, m[:, 1:4], q_wxyz), m[:, 0].copy(),
                      True, "tum")


def _read_csv(path: str, lines: list[tuple[int, str]]) -> Trajectory:
    first_line, first = lines[0]
    head = _tokens(first, True)
    order = None
    if not all(_is_number(t) for t in head):
        order = _csv_columns(path, head, first_line)
        lines = lines[1:]
        if not lines:
            raise TrajectoryError(f"{path}: the file holds a header line and no data (zero "
                                  "poses)")
    columns = CSV_COLUMNS if order is None else (len(order),)
    m = _matrix(path, lines, True, columns, f"CSV: {CSV_HEADER_POSE} or {CSV_HEADER_POSITION}")
    if order is not None:
        m = m[:, order]
    stamps = m[:, 0].copy()
    if m.shape[1] == 4:
        return Trajectory(_poses_from_positions(m[:, 1:4]), stamps, False, "csv")
    return Trajectory(_poses_from_quaternions(path, lines, m[:, 1:4], m[:, 4:8]), stamps, True,
                      "csv")


def read_kitti_calib(path: str | os.PathLike) -> np.ndarray:
    """Read KITTI's velodyne -> camera calibration ``Tr``.

    Accepts KITTI odometry's ``calib.txt`` (a line ``Tr: 12 numbers``, beside ``P0:`` ...
    ``P3:``), a line ``Tr_velo_to_cam: 12 numbers``, raw KITTI's ``calib_velo_to_cam.txt``
    (``R: 9 numbers`` and ``T: 3 numbers``), or a plain file of 12 (3x4) or 16 (4x4) numbers,
    row-major.

    Returns:
      (4, 4) float64 ``Tr``: maps velodyne points into the camera (``cam_0``) frame, metres.

    Raises:
      TrajectoryError: missing / empty file, no ``Tr`` entry, a wrong count, NaN/Inf, a
        non-rigid matrix.
    """
    path = os.fspath(path)
    lines = _data_lines(path)
    if not lines:
        raise TrajectoryError(f"{path}: the calibration file is empty")
    keyed: dict[str, tuple[int, str]] = {}
    for line, text in lines:
        key, sep, rest = text.partition(":")
        if sep and not _is_number(key.strip()):
            keyed[key.strip()] = (line, rest)

    def numbers(line: int, text: str, count: int, what: str) -> np.ndarray:
        toks = text.split()
        if len(toks) != count:
            raise TrajectoryError(f"{path}, line {line}: {what} has {len(toks)} values, "
                                  f"expected {count}")
        try:
            vals = np.array([float(t) for t in toks])
        except ValueError:
            raise TrajectoryError(f"{path}, line {line}: {what} holds a value that is not a "
                                  "number") from None
        if not np.isfinite(vals).all():
            raise TrajectoryError(f"{path}, line {line}: {what} holds a NaN/Inf value")
        return vals

    if keyed:
        key = next((k for k in CALIB_KEYS if k in keyed), None)
        if key is not None:
            line, text = keyed[key]
            tr = numbers(line, text, 12, f"'{key}:'").reshape(3, 4)
        elif "R" in keyed and "T" in keyed:
            r = numbers(*keyed["R"], 9, "'R:'").reshape(3, 3)
            t = numbers(*keyed["T"], 3, "'T:'")
            tr = np.c_[r, t]
        else:
            raise TrajectoryError(
                f"{path}: no velodyne -> camera entry ({', '.join(k + ':' for k in CALIB_KEYS)} "
                f"or R: and T:) among {sorted(keyed)}")
        return _as_calib(tr, path)
    toks = " ".join(t for _, t in lines).split()
    if len(toks) not in (12, 16):
        raise TrajectoryError(f"{path}: {len(toks)} numbers, expected 12 (a 3x4 matrix) or 16 "
                              "(4x4), or a line 'Tr: 12 numbers'")
    try:
        vals = np.array([float(t) for t in toks])
    except ValueError:
        raise TrajectoryError(f"{path}: a value that is not a number, expected 12 or 16 numbers "
                              "or a line 'Tr: 12 numbers'") from None
    return _as_calib(vals.reshape(-1, 4), path)


# --------------------------------------------------------------------------------- writing


def _fmt_row(row: np.ndarray, sep: str) -> str:
    """Numbers in full float64 precision (shortest round-trip repr)."""
    return sep.join(repr(float(v)) for v in row)


def write_trajectory(path: str | os.PathLike, traj: Trajectory, fmt: str | None = None,
                     calib: np.ndarray | None = None) -> None:
    """Write a trajectory file, atomically (temporary file, then ``os.replace``; parents made).

    Args:
      path: the file. traj: the trajectory (``poses (N, 4, 4)`` sensor -> world, metres;
        ``stamps (N,)`` seconds). fmt: ``"kitti"``, ``"tum"``, ``"csv"``; None:
        ``traj.format`` (the input's format). KITTI drops the stamps; CSV has the quaternion
        columns (w x y z) when ``traj.orientation`` is True, positions only when False.
      calib: KITTI only: ``Tr (4, 4)`` velodyne -> camera; the camera poses
        ``Tr @ P @ inv(Tr)`` are written (the inverse of :func:`read_trajectory`'s).

    Raises:
      TrajectoryError: unknown format, poses not (N, 4, 4), a count of stamps unlike that of
        poses, NaN/Inf, ``calib`` with a non-KITTI format.
    """
    path = Path(path)
    where = os.fspath(path)
    fmt = fmt or traj.format
    _check_format(fmt, where)
    if fmt is None:
        raise TrajectoryError(f"{where}: no format given and the trajectory has none")
    poses = np.asarray(traj.poses, dtype=np.float64)
    stamps = np.asarray(traj.stamps, dtype=np.float64).reshape(-1)
    if poses.ndim != 3 or poses.shape[1:] != (4, 4):
        raise TrajectoryError(f"{where}: poses must be (N, 4, 4), got shape {poses.shape}")
    if len(stamps) != len(poses):
        raise TrajectoryError(f"{where}: {len(poses)} poses but {len(stamps)} stamps")
    if not (np.isfinite(poses).all() and np.isfinite(stamps).all()):
        raise TrajectoryError(f"{where}: the trajectory holds NaN/Inf values")
    if calib is not None and fmt != "kitti":
        raise TrajectoryError(f"{where}: calib (velodyne -> camera) applies to KITTI pose files "
                              f"only, not {fmt}")
    if fmt == "kitti":
        if calib is not None:
            tr = _as_calib(calib, where)
            poses = tr @ poses @ _rigid_inverse(tr)
        rows = [_fmt_row(p[:3, :].reshape(-1), " ") for p in poses]
    else:
        quats = np.array([matrix_to_quat(p[:3, :3]) for p in poses]).reshape(-1, 4)  # w x y z
        if fmt == "tum":
            rows = [TUM_HEADER] + [_fmt_row(np.r_[s, p[:3, 3], q[1:], q[0]], " ")
                                   for s, p, q in zip(stamps, poses, quats)]
        elif traj.orientation:
            rows = [CSV_HEADER_POSE] + [_fmt_row(np.r_[s, p[:3, 3], q], ",")
                                        for s, p, q in zip(stamps, poses, quats)]
        else:
            rows = [CSV_HEADER_POSITION] + [_fmt_row(np.r_[s, p[:3, 3]], ",")
                                            for s, p in zip(stamps, poses)]
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(f"{path.name}.tmp{os.getpid()}")
    tmp.write_text("\n".join(rows) + "\n")
    os.replace(tmp, path)
