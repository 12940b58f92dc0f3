"""How many float32 columns a headerless ``.bin`` point cloud has (NumPy; no JAX).

A ``.bin`` file stores no column count, and its byte count often fits several of 3 (``x y z``),
4 (``x y z reflectance``, raw KITTI velodyne) and 6 (``x y z nx ny nz``, the original's Oxford
and processed KITTI clouds; REFERENCE.md "Data formats"). Each fitting count is judged on what
its reading must look like:

* 6 columns: columns 4-6 are unit normals (or zero where a point has no normal estimate);
  unit normals do not appear by chance, so a reading with them is taken even when others fit;
* 4 columns: column 4 is a bounded reflectance / intensity (within [0, 1], [0, 255] or
  [0, 65535]) and the reading is row-coherent;
* 3 columns: the reading is row-coherent.

Row-coherent: a reading with ``c`` columns of a file that truly has ``t`` columns repeats with
period ``p = t / gcd(c, t)`` rows (read with 3 columns, a 6-column file alternates ``x y z`` rows
with ``nx ny nz`` rows; a 4-column file cycles x, reflectance, z, y through column 1), while a
true reading's rows ``k, k + p, k + 2p, ...`` all follow one distribution. A reading is
incoherent when, for one of those periods, the rows of some phase ``k`` differ from phase 0 in a
column by a two-sample Kolmogorov-Smirnov distance above both :data:`COHERENCE_DISTANCE` and the
distance two samples of one distribution exceed with probability 0.001.

Without a count from the user, a plausible reading is taken (6 with unit normals outright; else
the only plausible one). When none is plausible but every fitting count except one is
misaligned, the remaining one is taken with a note (:attr:`ColumnChoice.note`, one line): a
misaligned reading is a misread for certain, whatever the other's signature says. The
original's prepared KITTI clouds are read so: their normals are zero or not unit in ~20 % of the
rows (so 6 columns lack the unit-normal signature), while 3 columns would make rows that cycle
with period 2. Several candidates left (e.g. both 3 and 4 plausible) remain an error.

A count the user gives is taken unless its reading is implausible and another count is clearly
right: 6 with unit normals, the only plausible 4, the only plausible 3 while the given reading
is misaligned (3 columns have no signature of their own), or the only reading not misaligned
while the given one is. Reading the 6-column Oxford example with ``cols=4`` thus fails, naming
6; ``x y z r g b`` with ``cols=6`` is read as given.
"""
from __future__ import annotations

import math
from typing import NamedTuple

import numpy as np

from featnet_jax.errors import PointCloudError

BIN_COLUMNS = (3, 4, 6)
PREFERENCE = (6, 4, 3)            # strongest signature first (6: unit normals); 6 was the default
FLOAT32_BYTES = 4
NORMAL_TOLERANCE = 1e-2           # | |n| - 1 | allowed of a unit normal (float32: ~1e-7)
NORMAL_FRACTION = 0.9             # share of finite rows whose columns 4-6 are unit or zero normals
REFLECTANCE_RANGES = ((0.0, 1.0), (0.0, 255.0), (0.0, 65535.0))  # KITTI; 8-bit; 16-bit intensity
COHERENCE_DISTANCE = 0.2          # KS distance between row phases that marks a misaligned reading
KS_CRITICAL_FACTOR = 1.95         # c(alpha) of the two-sample KS test at alpha = 0.001
CHECKED_ROWS = 120_000            # rows of a reading judged (the file's first; a multiple of 12)


class Reading(NamedTuple):
    """One candidate column count of a ``.bin`` file and the verdict on it.

    Attributes:
      cols: the column count.
      plausible: whether the reading looks like point data of that layout.
      misaligned: whether its rows repeat with the period of a misreading (not row-coherent).
      why: for an implausible reading, what is wrong with it (one phrase); else "".
      period: the row period with which a misaligned reading cycles; 0 when it does not cycle
        (a 6-column reading whose rows hold two points of a 3-column file) or is not misaligned.
    """

    cols: int
    plausible: bool
    misaligned: bool
    why: str
    period: int = 0

    def misread(self) -> str:
        """What a misaligned reading would do, for a note: ``"3 columns would make rows that
        cycle with period 2"`` (or that each row holds two points)."""
        if self.period:
            return f"{self.cols} columns would make rows that cycle with period {self.period}"
        return f"{self.cols} columns would put two points of a 3-column file in each row"


class ColumnChoice(NamedTuple):
    """The column count :func:`infer_columns` settled on.

    Attributes:
      cols: the column count to read the file with.
      note: one line for the user when the data settled it only by ruling the other fitting
        counts out as misreads (``"FILE: read as 6 float32 columns (x y z + 3 more); ..."``);
        "" otherwise.
    """

    cols: int
    note: str = ""


def fitting_columns(nbytes: int) -> list[int]:
    """Column counts of :data:`BIN_COLUMNS` whose float32 rows fill ``nbytes`` exactly."""
    return [c for c in BIN_COLUMNS if nbytes % (FLOAT32_BYTES * c) == 0]


def _ks_distance(a: np.ndarray, b: np.ndarray) -> float:
    """Two-sample Kolmogorov-Smirnov distance: max |ECDF_a - ECDF_b| (1-D samples)."""
    a, b = np.sort(a), np.sort(b)
    grid = np.concatenate([a, b])
    cdf_a = np.searchsorted(a, grid, side="right") / a.size
    cdf_b = np.searchsorted(b, grid, side="right") / b.size
    return float(np.max(np.abs(cdf_a - cdf_b)))


def _periods(cols: int) -> dict[int, list[int]]:
    """Row period of a ``cols``-column reading -> the true column counts that give it."""
    periods: dict[int, list[int]] = {}
    for t in BIN_COLUMNS:
        p = t // math.gcd(cols, t)
        if t != cols and p > 1:
            periods.setdefault(p, []).append(t)
    return periods


def _differ(a: np.ndarray, b: np.ndarray) -> bool:
    """Whether 1-D samples ``a`` and ``b`` come from different distributions: KS distance
    above :data:`COHERENCE_DISTANCE` and above the two-sample critical value at alpha 0.001."""
    critical = KS_CRITICAL_FACTOR * math.sqrt((a.size + b.size) / (a.size * b.size))
    return _ks_distance(a, b) > max(COHERENCE_DISTANCE, critical)


def _misread_period(rows: np.ndarray) -> int:
    """The misreading period with which the rows ``(R, c)`` of a reading cycle, or 0."""
    for p in sorted(_periods(rows.shape[1])):
        phases = [rows[k::p] for k in range(p)]
        phases = [ph[np.isfinite(ph).all(axis=1)] for ph in phases]
        if min(len(ph) for ph in phases) < 2:
            continue
        if any(_differ(phases[0][:, j], ph[:, j]) for ph in phases[1:]
               for j in range(rows.shape[1])):
            return p
    return 0


def _judge_6(finite: np.ndarray, period: int) -> Reading:
    norm = np.linalg.norm(finite[:, 3:6].astype(np.float64), axis=1)
    unit = ((np.abs(norm - 1.0) <= NORMAL_TOLERANCE) | (norm == 0.0)).mean()
    if unit >= NORMAL_FRACTION:
        return Reading(6, True, False, "")
    why = f"columns 4-6 are unit normals in only {unit:.0%} of the rows"
    if period:
        return Reading(6, False, True, f"{why}, and its rows cycle with period {period}", period)
    if len(finite) >= 2 and not any(_differ(finite[:, j], finite[:, j + 3]) for j in range(3)):
        return Reading(6, False, True, f"{why}, and columns 4-6 are distributed as columns 1-3: "
                                       "each row holds two points of a 3-column file")
    return Reading(6, False, False, why)


def judge(flat: np.ndarray, cols: int) -> Reading:
    """Judge the reading of ``flat`` (the file's float32 values) with ``cols`` columns."""
    rows = flat[:CHECKED_ROWS * cols].reshape(-1, cols)
    finite = rows[np.isfinite(rows).all(axis=1)]
    if len(finite) == 0:
        return Reading(cols, False, False, "no row without NaN/Inf")
    period = _misread_period(rows)
    if cols == 6:
        return _judge_6(finite, period)
    problems = []
    if cols == 4:
        r = finite[:, 3]
        if not any(lo <= r.min() and r.max() <= hi for lo, hi in REFLECTANCE_RANGES):
            ranges = ", ".join(f"[{lo:g}, {hi:g}]" for lo, hi in REFLECTANCE_RANGES)
            problems.append(f"column 4 spans [{r.min():.4g}, {r.max():.4g}], not a reflectance "
                            f"within {ranges}")
    if period:
        problems.append(f"its rows cycle with period {period}, as a misread file's do")
    return Reading(cols, not problems, bool(period), "; ".join(problems), period)


def _choice_note(path: str, cols: int, misreads: list[Reading]) -> str:
    """The one-line note of a count taken because every other fitting count is a misread."""
    what = "x y z" if cols == 3 else f"x y z + {cols - 3} more"
    return (f"{path}: read as {cols} float32 columns ({what}); "
            f"{'; '.join(r.misread() for r in misreads)} (pass --cols to choose another count)")


def infer_columns(flat: np.ndarray, path: str, cols: int | None = None) -> ColumnChoice:
    """The column count of a ``.bin`` file's float32 values ``flat`` (the whole file).

    Args:
      flat: (M,) float32, the file's values in order; ``M * 4`` is the byte count.
      path: the file, for messages.
      cols: the count the user gave (None: infer it).

    Returns:
      :class:`ColumnChoice`: ``cols`` when given and not clearly wrong, else the only plausible
      fitting count, or 6 when columns 4-6 of the 6-column reading are unit normals, or (with a
      ``note``) the only fitting count whose reading is not misaligned when none is plausible.
      A file without a finite value cannot be judged: the first fitting count of
      :data:`PREFERENCE` (its points are all invalid whatever the count;
      :func:`featnet_jax.io.clean_points` says so).

    Raises:
      PointCloudError: ``cols`` does not fit the byte count, or its reading is implausible while
        another fitting count is clearly right (naming it): 6 with unit normals, the only
        plausible 4, the only plausible 3 when the reading of ``cols`` is misaligned, or the
        only reading not misaligned when that of ``cols`` is; without ``cols``: no count fits,
        or none or several plausibly do and more than one reading is not misaligned or none is
        (naming the candidates and the likely one; pass ``--cols``).
    """
    nbytes = flat.size * FLOAT32_BYTES
    fits = fitting_columns(nbytes)
    if cols is not None and cols not in fits:
        hint = (f"column counts that would fit: {fits} (pass --cols / cols=...)" if fits else
                f"no column count in {list(BIN_COLUMNS)} fits; the file is truncated or not "
                "float32 point data")
        raise PointCloudError(
            f"{path}: byte count {nbytes} is not a multiple of {FLOAT32_BYTES} x {cols} columns "
            f"(float32 x y z ...); {hint}")
    if not fits:
        raise PointCloudError(
            f"{path}: byte count {nbytes} fits no column count in {list(BIN_COLUMNS)} "
            "(float32 x y z ...); the file is truncated or not float32 point data")
    if len(fits) == 1:
        return ColumnChoice(fits[0])
    if not np.isfinite(flat).any():
        return ColumnChoice(next(c for c in PREFERENCE if c in fits))
    if cols is not None:
        given = judge(flat, cols)
        if given.plausible:          # the usual case: the others need no judging
            return ColumnChoice(cols)
        readings = {c: given if c == cols else judge(flat, c) for c in fits}
    else:
        readings = {c: judge(flat, c) for c in fits}
    plausible = [c for c in PREFERENCE if c in fits and readings[c].plausible]
    # unit normals do not appear by chance: a 6-column reading with them wins outright
    likely = 6 if 6 in plausible else plausible[0] if len(plausible) == 1 else None
    aligned = [c for c in PREFERENCE if c in fits and not readings[c].misaligned]
    # a misaligned reading is a misread: the only one left is right even without a signature
    last_left = aligned[0] if likely is None and len(aligned) == 1 else None
    if cols is not None:
        if likely is None and last_left is not None and readings[cols].misaligned:
            likely = last_left
        # 3 columns have no signature of their own (see the module docstring)
        if likely is None or (likely == 3 and not readings[cols].misaligned):
            return ColumnChoice(cols)
        raise PointCloudError(
            f"{path}: read with cols={cols}, the data do not look like {cols}-column point "
            f"data ({readings[cols].why}); its {nbytes} bytes look like {likely} columns "
            f"(pass --cols {likely} / cols={likely})")
    if likely is not None:
        return ColumnChoice(likely)
    if last_left is not None:
        misreads = [readings[c] for c in fits if c != last_left]
        return ColumnChoice(last_left, _choice_note(path, last_left, misreads))
    guess = plausible[0] if plausible else next(c for c in PREFERENCE if c in fits)
    verdicts = "; ".join(f"{r.cols}: {'plausible' if r.plausible else r.why}"
                         for r in readings.values())
    raise PointCloudError(
        f"{path}: the byte count {nbytes} fits {fits} float32 columns and the data do not "
        f"settle which ({verdicts}); likely {guess}: pass --cols {guess} (cols={guess}), or "
        "the count the file was written with")
