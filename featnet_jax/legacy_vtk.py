"""The points of a legacy VTK file (``.vtk``, "simple legacy format", ASCII or binary; NumPy).

Layout read (VTK file formats, legacy): a ``# vtk DataFile Version x.y`` line, a title line,
``ASCII`` or ``BINARY``, ``DATASET POLYDATA`` (or ``UNSTRUCTURED_GRID`` / ``STRUCTURED_GRID``,
whose points are stored the same way), optional ``FIELD`` data and ``DIMENSIONS``, then
``POINTS n float|double`` and ``3 n`` values: whitespace-separated text, or big-endian binary
right after the ``POINTS`` line. Only the points are read; cells (``VERTICES``, ...) and point
data after them are ignored. Neither Open3D (0.20) nor meshio (5.3, no ``POLYDATA``) reads these
files, and VTK itself is a large dependency for one section.
"""
from __future__ import annotations

import numpy as np

from featnet_jax.errors import PointCloudError

MAGIC = b"# vtk DataFile Version"
POINT_DATASETS = ("POLYDATA", "UNSTRUCTURED_GRID", "STRUCTURED_GRID")
BINARY_TYPES = {"float": ">f4", "double": ">f8"}        # legacy binary data are big-endian
FIELD_TYPES = {"bit": ">u1", "unsigned_char": ">u1", "char": ">i1", "unsigned_short": ">u2",
               "short": ">i2", "unsigned_int": ">u4", "int": ">i4", "unsigned_long": ">u8",
               "long": ">i8", "vtktypeint64": ">i8", "vtktypeuint64": ">u8", "float": ">f4",
               "double": ">f8"}


class _Cursor:
    """Reads the lines and values of a legacy VTK file held in memory."""

    def __init__(self, data: bytes, path: str):
        self.data, self.path, self.pos = data, path, 0

    def fail(self, problem: str) -> PointCloudError:
        return PointCloudError(f"{self.path}: {problem} (legacy VTK)")

    def line(self, what: str) -> str:
        """The next line, stripped (blank lines skipped)."""
        while self.pos < len(self.data):
            end = self.data.find(b"\n", self.pos)
            end = len(self.data) if end < 0 else end
            text = self.data[self.pos:end].strip()
            self.pos = end + 1
            if text:
                return text.decode("ascii", errors="replace")
        raise self.fail(f"the file ends before {what}")

    def ascii_values(self, count: int, what: str) -> np.ndarray:
        """The next ``count`` whitespace-separated numbers, float64."""
        tokens = self.data[self.pos:].split(maxsplit=count)
        if len(tokens) < count:
            raise self.fail(f"{what}: {count} values expected, the file holds {len(tokens)}")
        rest = tokens[count] if len(tokens) > count else b""
        self.pos = len(self.data) - len(rest)
        try:
            return np.array(tokens[:count], dtype=np.float64)
        except ValueError as e:
            raise self.fail(f"{what}: not numbers ({e})") from None

    def binary_values(self, count: int, dtype: str, what: str) -> np.ndarray:
        """The next ``count`` big-endian values of ``dtype``, then the line end."""
        nbytes = count * np.dtype(dtype).itemsize
        if self.pos + nbytes > len(self.data):
            raise self.fail(f"{what}: {nbytes} bytes expected, the file holds "
                            f"{len(self.data) - self.pos}; truncated")
        values = np.frombuffer(self.data, dtype=dtype, count=count, offset=self.pos)
        self.pos += nbytes
        return values


def _skip_field(cur: _Cursor, header: list[str], binary: bool) -> None:
    """Skip ``FIELD name n`` and its ``n`` arrays (``name components tuples type`` + values)."""
    try:
        arrays = int(header[2])
    except (IndexError, ValueError):
        raise cur.fail(f"bad FIELD line {' '.join(header)!r}") from None
    for _ in range(arrays):
        toks = cur.line("a FIELD array").split()
        try:
            count, dtype = int(toks[1]) * int(toks[2]), FIELD_TYPES[toks[3].lower()]
        except (IndexError, ValueError, KeyError):
            raise cur.fail(f"bad FIELD array line {' '.join(toks)!r}") from None
        if binary:
            cur.binary_values(count, dtype, f"FIELD array {toks[0]}")
        else:
            cur.ascii_values(count, f"FIELD array {toks[0]}")


def read_points(path: str) -> np.ndarray:
    """The ``POINTS`` of a legacy VTK file.

    Args:
      path: the ``.vtk`` file.

    Returns:
      ``(N, 3)`` float64 points, as stored.

    Raises:
      PointCloudError: not a legacy VTK file, a data set without points, a points type other
        than float / double, or truncated / unparsable values.
    """
    with open(path, "rb") as f:
        data = f.read()
    cur = _Cursor(data, path)
    if not data.startswith(MAGIC):
        raise cur.fail(f"not a legacy VTK file (the first line is not '{MAGIC.decode()} x.y')")
    title_end = data.find(b"\n", data.find(b"\n") + 1)   # line 2, the title, may be blank
    if title_end < 0:
        raise cur.fail("the file ends in its header")
    cur.pos = title_end + 1
    mode = cur.line("ASCII / BINARY").upper()
    if mode not in ("ASCII", "BINARY"):
        raise cur.fail(f"third line {mode!r}: expected ASCII or BINARY")
    binary = mode == "BINARY"
    toks = cur.line("the DATASET line").split()
    if len(toks) != 2 or toks[0].upper() != "DATASET":
        raise cur.fail(f"expected 'DATASET POLYDATA', got {' '.join(toks)!r}")
    if toks[1].upper() not in POINT_DATASETS:
        raise cur.fail(f"DATASET {toks[1]} stores no point list; supported: "
                       f"{', '.join(POINT_DATASETS)}")
    while True:
        toks = cur.line("the POINTS section").split()
        key = toks[0].upper()
        if key == "POINTS":
            break
        if key == "FIELD":
            _skip_field(cur, toks, binary)
        elif key != "DIMENSIONS":
            raise cur.fail(f"expected POINTS, got {' '.join(toks)!r}")
    try:
        n, kind = int(toks[1]), toks[2].lower()
    except (IndexError, ValueError):
        raise cur.fail(f"bad POINTS line {' '.join(toks)!r}: expected 'POINTS n float'") from None
    if kind not in BINARY_TYPES:
        raise cur.fail(f"POINTS of type {kind!r}: only float and double are read")
    if binary:
        values = cur.binary_values(3 * n, BINARY_TYPES[kind], "POINTS")
    else:
        values = cur.ascii_values(3 * n, "POINTS")
    return values.astype(np.float64).reshape(n, 3)
