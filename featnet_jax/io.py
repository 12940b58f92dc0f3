"""Point cloud reading and writing (NumPy; no JAX).

Formats (by extension, case-insensitive):

* ``.bin``: raw float32, row-major, ``cols`` columns (3 ``x y z``, 4 ``x y z reflectance`` as
  raw KITTI velodyne, or 6 ``x y z nx ny nz`` as the original's Oxford / processed KITTI clouds,
  the default; REFERENCE.md "Data formats").
* ``.npy``: a NumPy array of shape ``(N, C)``, ``C >= 3``, numeric dtype.
* ``.ply`` / ``.pcd``: read with Open3D; normals (when present) become ``extra``.
* ``.csv`` / ``.txt`` / ``.xyz``: text, comma or whitespace separated, ``#`` comments; either a
  header line of column names (``x``, ``y``, ``z`` required, any order, e.g. ETH's CSVs) or
  headerless numeric columns (the first three are ``x y z``).

``read_point_cloud`` returns the file's values unchanged (NaN/Inf included); call
:func:`clean_points` to drop non-finite rows and enforce a minimum point count.
Every problem raises :class:`featnet_jax.errors.PointCloudError` naming the file and the problem.
"""
from __future__ import annotations

import os
import re
import warnings
from pathlib import Path
from typing import NamedTuple

import numpy as np

from featnet_jax.errors import PointCloudError

BIN_COLUMNS = (3, 4, 6)
DEFAULT_BIN_COLUMNS = 6
TEXT_EXTENSIONS = (".csv", ".txt", ".xyz")
OPEN3D_EXTENSIONS = (".ply", ".pcd")
SUPPORTED_EXTENSIONS = (".bin", ".npy") + OPEN3D_EXTENSIONS + TEXT_EXTENSIONS


class PointCloudWarning(UserWarning):
    """Emitted when points are dropped from a cloud (e.g. NaN/Inf rows)."""


class PointCloud(NamedTuple):
    """A point cloud read from a file.

    Attributes:
      points: (N, 3) float32, metres.
      extra: (N, C - 3) float32 further columns (normals, reflectance, ...) or None.
      path: the file it was read from (str).
    """

    points: np.ndarray
    extra: np.ndarray | None
    path: str


def _split(arr: np.ndarray, path: str) -> PointCloud:
    """(N, C) array -> PointCloud, checking shape and dtype."""
    if arr.ndim != 2 or arr.shape[1] < 3:
        raise PointCloudError(
            f"{path}: expected an (N, C) array with C >= 3 columns (x y z ...), "
            f"got shape {tuple(arr.shape)}")
    if arr.shape[0] == 0:
        raise PointCloudError(f"{path}: the file holds zero points")
    arr = np.ascontiguousarray(arr, dtype=np.float32)
    points = np.ascontiguousarray(arr[:, :3])
    extra = np.ascontiguousarray(arr[:, 3:]) if arr.shape[1] > 3 else None
    return PointCloud(points, extra, path)


def _read_bin(path: str, cols: int | None) -> PointCloud:
    cols = DEFAULT_BIN_COLUMNS if cols is None else cols
    if cols not in BIN_COLUMNS:
        raise PointCloudError(
            f"{path}: unsupported column count cols={cols} for a .bin file; "
            f"use one of {list(BIN_COLUMNS)}")
    nbytes = os.path.getsize(path)
    if nbytes == 0:
        raise PointCloudError(f"{path}: the file is empty (0 bytes, zero points)")
    if nbytes % (4 * cols) != 0:
        fits = [c for c in BIN_COLUMNS if nbytes % (4 * c) == 0]
        hint = (f"column counts that would fit: {fits} (pass --cols / cols=...)" if fits else
                f"no column count in {list(BIN_COLUMNS)} fits; the file is truncated or not "
                "float32 point data")
        raise PointCloudError(
            f"{path}: byte count {nbytes} is not a multiple of 4 x {cols} columns "
            f"(float32 x y z ...); {hint}")
    data = np.fromfile(path, dtype="<f4").reshape(-1, cols)
    return _split(data, path)


def _read_npy(path: str) -> PointCloud:
    try:
        arr = np.load(path, allow_pickle=False)
    except Exception as e:  # corrupt header, pickled objects, .npz, ...
        raise PointCloudError(f"{path}: not a readable .npy array ({e})") from None
    if not isinstance(arr, np.ndarray):
        raise PointCloudError(f"{path}: expected a single array, got {type(arr).__name__}")
    if not (np.issubdtype(arr.dtype, np.floating) or np.issubdtype(arr.dtype, np.integer)):
        raise PointCloudError(
            f"{path}: expected a numeric (float or integer) array, got dtype {arr.dtype}")
    return _split(arr, path)


def _read_open3d(path: str) -> PointCloud:
    import open3d as o3d  # imported lazily: only .ply/.pcd need it

    pcd = o3d.io.read_point_cloud(path)
    points = np.asarray(pcd.points, dtype=np.float32)
    if points.shape[0] == 0:
        raise PointCloudError(
            f"{path}: zero points read (empty file, or not a valid {Path(path).suffix} "
            "point cloud)")
    extra = np.asarray(pcd.normals, dtype=np.float32) if pcd.has_normals() else None
    return PointCloud(np.ascontiguousarray(points),
                      None if extra is None else np.ascontiguousarray(extra), path)


def _is_number(tok: str) -> bool:
    try:
        float(tok)
        return True
    except ValueError:
        return False


def _read_text(path: str) -> PointCloud:
    first = None
    skip = 0
    with open(path, "r", errors="replace") as f:
        for line in f:
            s = line.strip()
            if s and not s.startswith("#"):
                first = s
                break
            skip += 1
    if first is None:
        raise PointCloudError(f"{path}: the file is empty (no data lines, zero points)")
    delimiter = "," if "," in first else None
    tokens = [t.strip() for t in (first.split(",") if delimiter else first.split())]
    has_header = not all(_is_number(t) for t in tokens if t)
    usecols = None
    if has_header:
        names = [re.sub(r"[^a-z0-9_]", "", t.lower()) for t in tokens]
        missing = [c for c in ("x", "y", "z") if c not in names]
        if missing:
            raise PointCloudError(
                f"{path}: header {tokens} lacks column(s) {missing}; a header needs x, y and z "
                "(or give headerless numeric columns, x y z first)")
        xyz = [names.index(c) for c in ("x", "y", "z")]
        usecols = xyz + [i for i in range(len(names)) if i not in xyz]
        skip += 1
    try:
        arr = np.loadtxt(path, delimiter=delimiter, skiprows=skip, comments="#",
                         usecols=usecols, ndmin=2, dtype=np.float64)
    except ValueError as e:
        if has_header:  # a non-numeric extra column (e.g. a label): keep x y z only
            try:
                arr = np.loadtxt(path, delimiter=delimiter, skiprows=skip, comments="#",
                                 usecols=usecols[:3], ndmin=2, dtype=np.float64)
            except ValueError as e2:
                raise PointCloudError(f"{path}: cannot parse x y z as numbers ({e2})") from None
        else:
            raise PointCloudError(f"{path}: cannot parse the text as numeric columns ({e})") \
                from None
    return _split(arr, path)


def read_point_cloud(path: str | os.PathLike, cols: int | None = None) -> PointCloud:
    """Read a point cloud file.

    Args:
      path: file path; the format is chosen by extension (see the module docstring).
      cols: column count of a ``.bin`` file (3, 4 or 6; default 6). Ignored for other formats.

    Returns:
      ``PointCloud(points (N, 3) float32, extra (N, C-3) float32 or None, path)``; values as
      stored (use :func:`clean_points` to drop NaN/Inf rows).

    Raises:
      PointCloudError: missing file, unknown extension, empty file / zero points, a ``.bin``
        byte count that does not fit ``cols``, wrong dtype or shape, unparsable text.
    """
    path = os.fspath(path)
    ext = Path(path).suffix.lower()
    if ext not in SUPPORTED_EXTENSIONS:
        raise PointCloudError(
            f"{path}: unknown point cloud extension '{ext or '(none)'}'; supported: "
            f"{', '.join(SUPPORTED_EXTENSIONS)}")
    if not os.path.exists(path):
        raise PointCloudError(f"{path}: no such file")
    if os.path.isdir(path):
        raise PointCloudError(f"{path}: is a directory, not a point cloud file")
    if os.path.getsize(path) == 0:
        raise PointCloudError(f"{path}: the file is empty (0 bytes, zero points)")
    try:
        if ext == ".bin":
            return _read_bin(path, cols)
        if ext == ".npy":
            return _read_npy(path)
        if ext in OPEN3D_EXTENSIONS:
            return _read_open3d(path)
        return _read_text(path)
    except PermissionError as e:
        raise PointCloudError(f"{path}: cannot be read ({e.strerror})") from None
    except UnicodeDecodeError:
        raise PointCloudError(f"{path}: not a text file") from None


def clean_points(points: np.ndarray, extra: np.ndarray | None, path: str | os.PathLike,
                 min_points: int = 1) -> tuple[np.ndarray, np.ndarray | None]:
    """Drop rows with NaN/Inf coordinates and check that enough points remain.

    Args:
      points: (N, 3) float, metres.
      extra: (N, C) further columns or None (rows kept/dropped with ``points``; non-finite
        values in ``extra`` alone do not drop a row).
      path: file name used in messages.
      min_points: fewest valid points required (e.g. ``FeatNetConfig.min_points``).

    Returns:
      ``(points (N', 3), extra (N', C) or None)``; a :class:`PointCloudWarning` says how many
      rows were removed from which file when any were.

    Raises:
      PointCloudError: fewer than ``min_points`` valid points remain.
    """
    path = os.fspath(path)
    points = np.asarray(points)
    if points.ndim != 2 or points.shape[1] != 3:
        raise PointCloudError(f"{path}: expected (N, 3) points, got shape {points.shape}")
    finite = np.isfinite(points).all(axis=1)
    n_bad = int(points.shape[0] - finite.sum())
    if n_bad:
        points = points[finite]
        extra = None if extra is None else np.asarray(extra)[finite]
        warnings.warn(
            f"{path}: removed {n_bad} of {finite.shape[0]} points with NaN/Inf coordinates",
            PointCloudWarning, stacklevel=2)
    if points.shape[0] < min_points:
        raise PointCloudError(
            f"{path}: only {points.shape[0]} valid (finite) points; the model needs at least "
            f"{min_points}")
    return points, extra


def write_bin(path: str | os.PathLike, array: np.ndarray) -> None:
    """Write an ``(N, C)`` array as raw float32 row-major ``.bin`` (creates parent folders)."""
    array = np.asarray(array)
    if array.ndim != 2:
        raise PointCloudError(f"{os.fspath(path)}: write_bin expects an (N, C) array, got shape "
                              f"{array.shape}")
    Path(path).parent.mkdir(parents=True, exist_ok=True)
    np.ascontiguousarray(array, dtype="<f4").tofile(os.fspath(path))
