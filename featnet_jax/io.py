"""Point cloud reading and writing (NumPy arrays in and out; no JAX computation).

Formats (by extension, case-insensitive):

* ``.bin``: raw float32, row-major, ``cols`` columns (3 ``x y z``, 4 ``x y z reflectance`` as
  raw KITTI velodyne, or 6 ``x y z nx ny nz`` as the original's Oxford / processed KITTI clouds;
  REFERENCE.md "Data formats"); without ``cols`` the count is inferred from the byte count and
  the data (:mod:`featnet_jax.bin_columns`).
* ``.npy``: a NumPy array of shape ``(N, C)``, ``C >= 3``, numeric dtype.
* ``.ply`` / ``.pcd``: read with Open3D; normals (when present) become ``extra``.
* ``.vtk``: legacy VTK, ASCII or binary, the ``POINTS`` of a ``POLYDATA`` (or unstructured /
  structured grid) data set (:mod:`featnet_jax.legacy_vtk`; neither Open3D nor meshio reads
  legacy POLYDATA).
* ``.las`` / ``.laz``: ASPRS LAS with laspy (``.laz`` through its lazrs backend), the optional
  extra ``featnet-jax[las]``; scaled coordinates, intensity as ``extra``.
* ``.csv`` / ``.txt`` / ``.xyz``: text, comma or whitespace separated, ``#`` comments; either a
  header line of column names (``x``, ``y``, ``z`` required, any order, e.g. ETH's CSVs) or
  headerless numeric columns (the first three are ``x y z``).

Coordinates are kept in float64 (float32 files convert exactly), so that georeferenced clouds
(UTM: ~1e6 m) keep millimetres until a caller subtracts an origin; ``read_point_cloud`` returns
the file's values unchanged (NaN/Inf included); call
:func:`clean_points` to drop non-finite rows and enforce a minimum point count (of distinct
points). A file whose coordinates are float32 values so large that float32 steps exceed
:data:`FLOAT32_STEP_WARNING` (e.g. ``.bin`` at UTM coordinates: 0.5 m at 5e6 m) gets a
:class:`PointCloudWarning` saying how coarse its points already are.
Every problem raises :class:`featnet_jax.errors.PointCloudError` naming the file and the problem.

:func:`write_point_cloud` writes ``(N, 3)`` points by extension (:data:`WRITE_EXTENSIONS`);
:func:`read_transform` reads a rigid 4x4 transform from a text matrix or JSON file
(``register --gt`` / ``--init``), its problems a :class:`featnet_jax.errors.UserError`.
"""
from __future__ import annotations

import os
import re
import warnings
from pathlib import Path
from typing import NamedTuple, Sequence

import numpy as np

from featnet_jax import legacy_vtk
from featnet_jax.bin_columns import BIN_COLUMNS, FLOAT32_BYTES, infer_columns
from featnet_jax.errors import PointCloudError, UserError
from featnet_jax.features import Features, valid_rows

TEXT_EXTENSIONS = (".csv", ".txt", ".xyz")
OPEN3D_EXTENSIONS = (".ply", ".pcd")
LAS_EXTENSIONS = (".las", ".laz")
SUPPORTED_EXTENSIONS = ((".bin", ".npy") + OPEN3D_EXTENSIONS + (".vtk",) + LAS_EXTENSIONS
                        + TEXT_EXTENSIONS)
LAS_EXTRA = "pip install 'featnet-jax[las]'"   # the optional dependencies of .las / .laz
#: Float32 coordinates whose steps (``np.spacing``) at the cloud's largest |coordinate| exceed
#: this many metres get a warning: 1 cm, 5 % of the 0.2 m VoxelGrid (float32 coordinates
#: beyond 131,072 m; UTM eastings and northings are 1e5-1e7 m).
FLOAT32_STEP_WARNING = 0.01
#: Points examined first when counting distinct points (enough distinct ones there: no sort of
#: the whole cloud).
DISTINCT_SAMPLE = 4096


class PointCloudWarning(UserWarning):
    """Emitted about a cloud's contents: points dropped (NaN/Inf rows), a ``.bin`` column count
    settled by ruling misreads out, coordinates too large for float32's precision."""


class PointCloud(NamedTuple):
    """A point cloud read from a file.

    Attributes:
      points: (N, 3) float64, metres, as stored (float32 files convert exactly); cast to
        float32 (after subtracting an origin, for georeferenced clouds) for the network.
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
    points = np.ascontiguousarray(arr[:, :3], dtype=np.float64)
    extra = np.ascontiguousarray(arr[:, 3:], dtype=np.float32) if arr.shape[1] > 3 else None
    return PointCloud(points, extra, path)


def _read_bin(path: str, cols: int | None) -> PointCloud:
    if cols is not None and cols not in BIN_COLUMNS:
        raise PointCloudError(
            f"{path}: unsupported column count cols={cols} for a .bin file; "
            f"use one of {list(BIN_COLUMNS)}")
    nbytes = os.path.getsize(path)
    if nbytes % FLOAT32_BYTES:
        raise PointCloudError(
            f"{path}: byte count {nbytes} is not a multiple of 4 (float32 x y z ...); no column "
            f"count in {list(BIN_COLUMNS)} fits; the file is truncated or not float32 point data")
    flat = np.fromfile(path, dtype="<f4")
    choice = infer_columns(flat, path, cols)
    if choice.note:
        warnings.warn(choice.note, PointCloudWarning, stacklevel=4)
    return _split(flat.reshape(-1, choice.cols), path)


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
    points = np.asarray(pcd.points, dtype=np.float64)
    if points.shape[0] == 0:
        raise PointCloudError(
            f"{path}: zero points read (empty file, or not a valid {Path(path).suffix} "
            "point cloud)")
    extra = np.asarray(pcd.normals, dtype=np.float32) if pcd.has_normals() else None
    return PointCloud(np.ascontiguousarray(points),
                      None if extra is None else np.ascontiguousarray(extra), path)


def _read_vtk(path: str) -> PointCloud:
    return _split(legacy_vtk.read_points(path), path)


def _read_las(path: str) -> PointCloud:
    try:
        import laspy  # an optional extra (featnet-jax[las]): imported only for .las / .laz
    except ImportError:
        raise PointCloudError(
            f"{path}: reading LAS/LAZ needs the optional package laspy, which is not installed "
            f"({LAS_EXTRA}, or pip install laspy lazrs)") from None
    if Path(path).suffix.lower() == ".laz" and not laspy.LazBackend.detect_available():
        raise PointCloudError(
            f"{path}: reading LAZ needs a decompression backend of laspy, and neither lazrs nor "
            f"laszip is installed ({LAS_EXTRA}, or pip install lazrs)")
    try:
        las = laspy.read(path)
    except (laspy.errors.LaspyException, ValueError, EOFError) as e:
        raise PointCloudError(f"{path}: not a readable LAS/LAZ file ({e})") from None
    xyz = np.stack([las.x, las.y, las.z], axis=1)   # scale and offset applied: float64
    return _split(np.concatenate([xyz, np.asarray(las.intensity, np.float64)[:, None]], axis=1),
                  path)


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


def float32_step(points: np.ndarray) -> tuple[float, float]:
    """How coarsely float32 stored ``points (N, 3)``: ``(step, top)``, the float32 step
    (``np.spacing``) at the largest finite |coordinate| ``top``, metres, when every finite
    coordinate is a float32 value (as a float32 file's are); step 0.0 otherwise (float64
    values) or without a finite point."""
    p = np.asarray(points)
    finite = p[np.isfinite(p).all(axis=1)]
    top = float(np.abs(finite).max()) if finite.size else 0.0
    if not finite.size or top > np.finfo(np.float32).max:
        return 0.0, top
    if p.dtype != np.float32 and not (finite.astype(np.float32) == finite).all():
        return 0.0, top                    # float64 values: not float32's grid
    return float(np.spacing(np.float32(top))), top


def _warn_float32_precision(pc: PointCloud) -> None:
    """A :class:`PointCloudWarning` when ``pc``'s coordinates are float32 values more than
    :data:`FLOAT32_STEP_WARNING` metres apart at its largest |coordinate|."""
    step, top = float32_step(pc.points)
    if step > FLOAT32_STEP_WARNING:
        warnings.warn(
            f"{pc.path}: its coordinates are float32 values as large as {top:.3g} m, where "
            f"float32 steps are {step:.3g} m: its points were rounded to {step:.3g} m when "
            f"stored, and registration errors of up to about {step:.3g} m follow; store such "
            "clouds in float64 (.npy, .ply, .las) or relative to a local origin",
            PointCloudWarning, stacklevel=3)


def read_point_cloud(path: str | os.PathLike, cols: int | None = None) -> PointCloud:
    """Read a point cloud file.

    Args:
      path: file path; the format is chosen by extension (see the module docstring).
      cols: column count of a ``.bin`` file (3, 4 or 6; None: inferred, see
        :func:`featnet_jax.bin_columns.infer_columns`, which also rejects a ``cols`` that the
        data clearly contradict). Ignored for other formats.

    Returns:
      ``PointCloud(points (N, 3) float64, extra (N, C-3) float32 or None, path)``; values as
      stored (use :func:`clean_points` to drop NaN/Inf rows). A :class:`PointCloudWarning`
      says when the coordinates are float32 values coarser than :data:`FLOAT32_STEP_WARNING`
      (:func:`float32_step`) and when a ``.bin`` column count was settled only by ruling the
      other counts out as misreads (:attr:`featnet_jax.bin_columns.ColumnChoice.note`).

    Raises:
      PointCloudError: missing file, a directory, unknown extension, empty file / zero points,
        a ``.bin`` byte count that does not fit ``cols`` or a column count that cannot be
        settled, wrong dtype or shape, unparsable text, a missing optional reader (LAS/LAZ).
    """
    path = os.fspath(path)
    ext = Path(path).suffix.lower()
    if not os.path.exists(path):
        raise PointCloudError(f"{path}: no such file")
    if os.path.isdir(path):
        raise PointCloudError(f"{path}: is a directory, not a point cloud file")
    if ext not in SUPPORTED_EXTENSIONS:
        raise PointCloudError(
            f"{path}: unknown point cloud extension '{ext or '(none)'}'; supported: "
            f"{', '.join(SUPPORTED_EXTENSIONS)}")
    if os.path.getsize(path) == 0:
        raise PointCloudError(f"{path}: the file is empty (0 bytes, zero points)")
    try:
        pc = _read(path, ext, cols)
    except PermissionError as e:
        raise PointCloudError(f"{path}: cannot be read ({e.strerror})") from None
    except UnicodeDecodeError:
        raise PointCloudError(f"{path}: not a text file") from None
    _warn_float32_precision(pc)
    return pc


def _read(path: str, ext: str, cols: int | None) -> PointCloud:
    """The reader of the extension ``ext`` (lower case, supported) on ``path``."""
    if ext == ".bin":
        return _read_bin(path, cols)
    if ext == ".npy":
        return _read_npy(path)
    if ext in OPEN3D_EXTENSIONS:
        return _read_open3d(path)
    if ext == ".vtk":
        return _read_vtk(path)
    if ext in LAS_EXTENSIONS:
        return _read_las(path)
    return _read_text(path)


def distinct_points(points: np.ndarray, enough: int) -> int:
    """The number of distinct rows of ``points (N, 3)``, or a number of them that is at least
    ``enough`` when there are that many (counted on the first :data:`DISTINCT_SAMPLE` rows
    then, without sorting the whole cloud)."""
    p = np.asarray(points)
    seen = len(np.unique(p[:DISTINCT_SAMPLE], axis=0))
    if seen >= enough or len(p) <= DISTINCT_SAMPLE:
        return seen
    return len(np.unique(p, axis=0))


def clean_points(points: np.ndarray, extra: np.ndarray | None, path: str | os.PathLike,
                 min_points: int = 1) -> tuple[np.ndarray, np.ndarray | None]:
    """Drop rows with NaN/Inf coordinates and check that enough (distinct) points remain.

    Args:
      points: (N, 3) float, metres.
      extra: (N, C) further columns or None (rows kept/dropped with ``points``; non-finite
        values in ``extra`` alone do not drop a row).
      path: file name used in messages.
      min_points: fewest valid points required (e.g. ``FeatNetConfig.min_points``), and fewest
        distinct ones (duplicates are kept, but a cloud of copies of a few points is refused).

    Returns:
      ``(points (N', 3), extra (N', C) or None)``; a :class:`PointCloudWarning` says how many
      rows were removed from which file when any were.

    Raises:
      PointCloudError: fewer than ``min_points`` valid points remain, or fewer than
        ``min_points`` distinct ones (``"FILE: its 20,000 points are copies of 1 distinct
        point; ..."``).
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
    distinct = distinct_points(points, min_points) if min_points > 1 else min_points
    if distinct < min_points:
        raise PointCloudError(
            f"{path}: its {points.shape[0]:,} points are copies of {distinct} distinct "
            f"point{'' if distinct == 1 else 's'}; the model needs at least {min_points} "
            "distinct points")
    return points, extra


def write_bin(path: str | os.PathLike, array: np.ndarray) -> None:
    """Write an ``(N, C)`` array as raw little-endian float32 row-major ``.bin``: the project's
    one ``.bin`` writer (clouds, features, the dataset layouts, the simulator).

    The file is written atomically (a temporary file in the same folder, then ``os.replace``),
    so an interrupted run never leaves a truncated file under its final name; parent folders are
    created.

    Args:
      path: the ``.bin`` file.
      array: (N, C) numbers, e.g. ``x y z`` metres then per-point columns.

    Raises:
      PointCloudError: ``array`` is not two-dimensional.
    """
    array = np.asarray(array)
    if array.ndim != 2:
        raise PointCloudError(f"{os.fspath(path)}: write_bin expects an (N, C) array, got shape "
                              f"{array.shape}")
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(f"{path.name}.tmp{os.getpid()}")   # per process: parallel writers
    np.ascontiguousarray(array, dtype="<f4").tofile(tmp)
    os.replace(tmp, path)


#: Extensions :func:`write_point_cloud` writes (``.pcd`` and ``.bin`` in float32, the others
#: in full float64 precision).
WRITE_EXTENSIONS = (".ply", ".pcd", ".npy", ".bin") + TEXT_EXTENSIONS


def write_point_cloud(path: str | os.PathLike, points: np.ndarray) -> None:
    """Write ``points (N, 3)`` metres as a point cloud file, by extension (parents created):
    ``.ply`` (Open3D, float64), ``.pcd`` (Open3D, float32: what its and PCL's readers read),
    ``.npy`` (float64), ``.bin`` (float32 ``x y z`` rows: :func:`write_bin`; read back with
    ``cols=3``), ``.csv`` (header ``x,y,z``), ``.txt`` / ``.xyz`` (``x y z`` rows; text in
    full float64 precision). A float32 format whose steps at these coordinates exceed
    :data:`FLOAT32_STEP_WARNING` gets a :class:`PointCloudWarning`.

    Raises:
      PointCloudError: an extension not in :data:`WRITE_EXTENSIONS`, or ``points`` not (N, 3).
    """
    path = Path(path)
    ext = path.suffix.lower()
    if ext not in WRITE_EXTENSIONS:
        raise PointCloudError(f"{path}: cannot write a point cloud with extension "
                              f"'{ext or '(none)'}'; supported: {', '.join(WRITE_EXTENSIONS)}")
    points = np.asarray(points, np.float64)
    if points.ndim != 2 or points.shape[1] != 3:
        raise PointCloudError(f"{path}: expected (N, 3) points to write, got shape "
                              f"{points.shape}")
    if ext in (".pcd", ".bin"):
        step = float32_step(points.astype(np.float32))[0]
        if step > FLOAT32_STEP_WARNING:
            warnings.warn(f"{path}: {ext} stores float32, whose steps at these coordinates are "
                          f"{step:.3g} m: write .ply or .npy to keep float64", PointCloudWarning,
                          stacklevel=2)
    path.parent.mkdir(parents=True, exist_ok=True)
    if ext == ".bin":
        write_bin(path, points)
    elif ext == ".npy":
        np.save(path, points)
    elif ext in TEXT_EXTENSIONS:
        csv = ext == ".csv"
        np.savetxt(path, points, fmt="%.17g", delimiter="," if csv else " ",
                   header="x,y,z" if csv else "", comments="")
    else:
        import open3d as o3d  # imported lazily: only .ply/.pcd need it
        pc = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(points))
        if not o3d.io.write_point_cloud(str(path), pc):
            raise PointCloudError(f"{path}: Open3D could not write it")


#: What :func:`read_transform` accepts, for its messages.
TRANSFORM_FORMATS = ("a 4x4 matrix (4 rows of 4 numbers), 3 rows of 4 (the last row 0 0 0 1 "
                     "implied), one line of 12 or 16 numbers, or a JSON object with a "
                     "\"transform\" key")
#: Largest |R^T R - I| entry (and |det R - 1|) of a rotation read from a file: a matrix written
#: with 5 decimals passes, a scaled or sheared one does not.
ROTATION_TOLERANCE = 1e-3


def read_transform(path: str | os.PathLike) -> np.ndarray:
    """A rigid transform from a file, ``(4, 4)`` float64: a plain text matrix (whitespace or
    comma separated, ``#`` comments; 4 rows of 4 numbers, 3 rows of 4, or one line of 12 or 16
    numbers, row-major: a KITTI pose line) or JSON (an object with a ``"transform"`` key, as
    ``register --output`` and ``register --save_pair``'s ``ground_truth.json`` write, or a bare
    nested list).

    Raises:
      UserError: a one-line message naming the file and the problem (missing, unparsable, the
        wrong number of numbers, non-finite values, a last row other than ``0 0 0 1``, a
        rotation part that is not a rotation within :data:`ROTATION_TOLERANCE`).
    """
    name = os.fspath(path)
    if not os.path.isfile(name):
        raise UserError(f"{name}: no such transform file" if not os.path.exists(name)
                        else f"{name}: is a directory, not a transform file")
    try:
        text = Path(name).read_text()
    except UnicodeDecodeError:
        raise UserError(f"{name}: not a text file (expected {TRANSFORM_FORMATS})") from None
    except OSError as e:
        raise UserError(f"{name}: cannot be read ({e.strerror})") from None
    if text.lstrip().startswith(("{", "[")):
        import json
        try:
            data = json.loads(text)
        except ValueError as e:
            raise UserError(f"{name}: not valid JSON ({e})") from None
        if isinstance(data, dict):
            if "transform" not in data:
                raise UserError(f"{name}: the JSON object has no \"transform\" key (keys: "
                                f"{', '.join(map(str, data)) or 'none'})")
            data = data["transform"]
        try:
            M = np.asarray(data, np.float64)
        except (TypeError, ValueError):
            raise UserError(f"{name}: the transform is not a matrix of numbers (expected "
                            f"{TRANSFORM_FORMATS})") from None
        if M.ndim == 1:
            M = M.reshape(1, -1)
    else:
        lines = [ln.split("#", 1)[0].replace(",", " ").split() for ln in text.splitlines()]
        lines = [ln for ln in lines if ln]
        try:
            values = [[float(v) for v in ln] for ln in lines]
        except ValueError as e:
            raise UserError(f"{name}: cannot parse the numbers ({e}; expected "
                            f"{TRANSFORM_FORMATS})") from None
        widths = {len(v) for v in values}
        if not values:
            raise UserError(f"{name}: no numbers in it (expected {TRANSFORM_FORMATS})")
        if len(widths) != 1:
            raise UserError(f"{name}: rows of {sorted(widths)} numbers (expected "
                            f"{TRANSFORM_FORMATS})")
        M = np.asarray(values, np.float64)
    if M.ndim != 2:
        raise UserError(f"{name}: not a matrix of numbers (expected {TRANSFORM_FORMATS})")
    if M.shape[0] == 1 and M.shape[1] in (12, 16):
        M = M.reshape(-1, 4)
    if M.shape not in ((3, 4), (4, 4)):
        raise UserError(f"{name}: {M.shape[0]} row(s) of {M.shape[1]} numbers (expected "
                        f"{TRANSFORM_FORMATS})")
    if not np.isfinite(M).all():
        raise UserError(f"{name}: the transform has NaN or Inf entries")
    if M.shape == (4, 4) and not np.allclose(M[3], [0, 0, 0, 1], rtol=0, atol=1e-9):
        raise UserError(f"{name}: the last row is {' '.join(f'{v:g}' for v in M[3])}, not "
                        "0 0 0 1: not a rigid transform")
    R = M[:3, :3]
    off = float(np.abs(R.T @ R - np.eye(3)).max())
    det = float(np.linalg.det(R))
    if off > ROTATION_TOLERANCE or abs(det - 1.0) > ROTATION_TOLERANCE:
        raise UserError(f"{name}: the upper-left 3x3 block is not a rotation (|R^T R - I| up to "
                        f"{off:.3g}, det {det:.4g}): not a rigid transform")
    T = np.eye(4)
    T[:3] = M[:3]
    return T


def load_cloud(path: str | os.PathLike, cols: int | None = None, min_points: int = 1
               ) -> np.ndarray:
    """A point cloud file (any format of :func:`read_point_cloud`) as the network takes it.

    NaN/Inf rows are dropped with a :class:`PointCloudWarning` (:func:`clean_points`).

    Args:
      path: the file. cols: columns of a float32 ``.bin`` (3, 4 or 6; None: inferred, as
        :func:`read_point_cloud`).
      min_points: fewest valid points required (pass ``FeatNetConfig.min_points``).
    Returns:
      ``(N, 3)`` float32 C-contiguous points, metres.
    Raises:
      PointCloudError: unreadable file, or fewer than ``min_points`` valid points.
    """
    pc = read_point_cloud(path, cols=cols)
    points, _ = clean_points(pc.points, pc.extra, pc.path, min_points=min_points)
    return np.ascontiguousarray(points, np.float32)


def features_array(features: Features) -> np.ndarray:
    """Valid rows of ``features`` as float32 ``(K, 3 + d)``: ``x y z f_1 .. f_d`` (the
    original's output format of keypoints and descriptors)."""
    keypoints, descriptors = valid_rows(features)
    return np.concatenate([keypoints, descriptors], axis=1).astype(np.float32)


def save_features(out_dir: str | os.PathLike, features: Sequence[Features],
                  names: Sequence[str]) -> list[str]:
    """Write each cloud's features to ``out_dir/<stem of name>.bin`` (:func:`features_array`
    rows, float32); clashing stems get ``_0``, ``_1`` suffixes. Returns the paths written."""
    stems = [Path(n).stem for n in names]
    if len(set(stems)) < len(stems):
        stems = [f"{s}_{i}" for i, s in enumerate(stems)]
    paths = []
    for f, stem in zip(features, stems):
        path = os.path.join(out_dir, f"{stem}.bin")
        write_bin(path, features_array(f))
        paths.append(path)
    return paths
