"""Reader of the Oxford RobotCar layout of the original 3DFeat-Net (also the simulator's layout).

Layout under ``root`` (REFERENCE.md "Data formats", docs/ARCHITECTURE.md "Dataset layouts"):

* ``train/train.txt``: one cloud a line, ``relative/path.bin | p1 p2 ... | n1 n2 ...`` with the
  0-based line indices of its positives (< 5 m, paper Sec. 4) and non-negatives (< 50 m) from
  GPS/INS positions; negatives are all the other clouds. Paths are relative to ``train/``.
* ``train/poses.txt`` (simulator only, optional): a header, then ``idx`` + 12 numbers, the
  row-major 3x4 exact pose of the cloud's local frame in the world (enables pose supervision).
* ``train/metadata.txt`` (optional): a header, then ``idx x y z`` noisy positions.
* ``train/groups.txt`` (optional; the training mixture writes it): one label a line, in
  ``train.txt``'s order, e.g. ``vlp16/parking_garage``: the sensor x scene cell of each cloud,
  for sampling balanced over cells (``PipelineConfig.balance``).
* ``clusters/filenames.txt``: a header, then one line per pair whose last token is 1 (matching)
  or 0 (non-matching), e.g. ``0_0.bin 0_1.bin 1``; clusters ``clusters/{i}_{0,1}.bin`` named
  from the pair's line number (as the original), centred at the origin, 4 m radius.
* ``test_models/{idx}.bin`` + ``test_models/groundtruths.txt`` (tab separated, header
  ``idx1 idx2 t_1 t_2 t_3 q_1 q_2 q_3 q_4``, quaternion w x y z; maps cloud idx2 into idx1's frame).

Clouds are float32 ``x y z nx ny nz``. Every problem raises :class:`DatasetError` or
:class:`PointCloudError` naming the file (and line).
"""
from __future__ import annotations

import os
import threading
from collections import OrderedDict
from pathlib import Path
from typing import Iterator, NamedTuple

import numpy as np

from featnet_jax.datasets.base import (read_layout_bin, register, require_dir, require_file)
from featnet_jax.errors import DatasetError
from featnet_jax.geometry import make_transform, quat_to_matrix

#: A quaternion whose norm differs from 1 by more than this is rejected (groundtruths.txt).
QUAT_NORM_TOLERANCE = 1e-2
#: Optional per-cloud group labels under ``train/`` (see the module docstring).
GROUPS_FILE = "groups.txt"
GROUNDTRUTH_HEADER = ("idx1", "idx2", "t_1", "t_2", "t_3", "q_1", "q_2", "q_3", "q_4")


class TrainEntry(NamedTuple):
    """One line of ``train.txt``: ``path`` relative to ``train/``, index arrays (int64)."""

    path: str
    positives: np.ndarray
    non_negatives: np.ndarray


def _parse_indices(text: str, file: Path, lineno: int, what: str) -> np.ndarray:
    try:
        return np.array([int(t) for t in text.split()], dtype=np.int64)
    except ValueError:
        raise DatasetError(
            f"{file}:{lineno}: {what} must be whitespace-separated integers, got {text.strip()!r}"
        ) from None


def parse_train_txt(path: str | os.PathLike) -> list[TrainEntry]:
    """``train.txt`` -> one :class:`TrainEntry` per line (trailing blank lines ignored).

    The cloud itself is removed from its own positives / non-negatives if listed.
    Raises :class:`DatasetError` naming file and 1-based line number for a line without exactly
    three ``|``-separated fields, an empty path, non-integer or out-of-range indices.
    """
    path = Path(path)
    require_file(path, "training index train.txt")
    lines = path.read_text().splitlines()
    while lines and not lines[-1].strip():
        lines.pop()
    if not lines:
        raise DatasetError(f"{path}: the training index is empty")
    n = len(lines)
    entries = []
    for i, line in enumerate(lines):
        lineno = i + 1
        fields = line.split("|")
        if len(fields) != 3:
            raise DatasetError(
                f"{path}:{lineno}: expected 'path.bin | positives | non-negatives' "
                f"(3 fields separated by '|'), got {len(fields)} field(s): {line.strip()!r}")
        rel = fields[0].strip()
        if not rel:
            raise DatasetError(f"{path}:{lineno}: empty cloud path")
        pos = _parse_indices(fields[1], path, lineno, "positives")
        nonneg = _parse_indices(fields[2], path, lineno, "non-negatives")
        for what, idx in (("positive", pos), ("non-negative", nonneg)):
            bad = idx[(idx < 0) | (idx >= n)]
            if bad.size:
                raise DatasetError(
                    f"{path}:{lineno}: {what} index {int(bad[0])} out of range "
                    f"(the file has {n} clouds, indices 0..{n - 1})")
        entries.append(TrainEntry(rel, np.unique(pos[pos != i]), np.unique(nonneg[nonneg != i])))
    return entries


def _data_rows(path: Path, ncols: int, what: str) -> list[tuple[int, list[str]]]:
    """Rows of a whitespace-separated table with a header line: ``[(lineno, tokens)]``."""
    lines = path.read_text().splitlines()
    rows = []
    for i, line in enumerate(lines):
        toks = line.split()
        if not toks or toks[0].startswith("#"):
            continue
        if i == 0 or not _is_number(toks[0]):
            if rows:
                raise DatasetError(f"{path}:{i + 1}: unexpected non-numeric line in {what}")
            continue  # header
        if len(toks) < ncols:
            raise DatasetError(
                f"{path}:{i + 1}: expected {ncols} columns in {what}, got {len(toks)}")
        rows.append((i + 1, toks))
    return rows


def _is_number(tok: str) -> bool:
    try:
        float(tok)
        return True
    except ValueError:
        return False


def _floats(toks: list[str], path: Path, lineno: int) -> np.ndarray:
    try:
        v = np.array([float(t) for t in toks], dtype=np.float64)
    except ValueError:
        raise DatasetError(f"{path}:{lineno}: non-numeric value in {toks}") from None
    if not np.isfinite(v).all():
        raise DatasetError(f"{path}:{lineno}: NaN/Inf value in {toks}")
    return v


def _index(tok: str, n: int | None, path: Path, lineno: int) -> int:
    try:
        idx = int(float(tok))
    except ValueError:
        raise DatasetError(f"{path}:{lineno}: index {tok!r} is not an integer") from None
    if idx < 0 or (n is not None and idx >= n):
        raise DatasetError(f"{path}:{lineno}: index {idx} out of range (0..{(n or 1) - 1})")
    return idx


def read_poses_txt(path: str | os.PathLike, num_clouds: int) -> np.ndarray:
    """``poses.txt`` -> ``(num_clouds, 4, 4)`` float64 poses (cloud frame -> world).

    Every cloud must have exactly one pose; rotations must be orthonormal to 1e-3.
    """
    path = Path(path)
    poses = np.full((num_clouds, 4, 4), np.nan)
    for lineno, toks in _data_rows(path, 13, "poses.txt (idx + 12 numbers)"):
        idx = _index(toks[0], num_clouds, path, lineno)
        if len(toks) != 13:
            raise DatasetError(f"{path}:{lineno}: expected idx + 12 numbers, got {len(toks)} values")
        m = _floats(toks[1:13], path, lineno).reshape(3, 4)
        R = m[:, :3]
        if np.abs(R @ R.T - np.eye(3)).max() > 1e-3:
            raise DatasetError(f"{path}:{lineno}: the 3x3 rotation part is not orthonormal")
        poses[idx] = make_transform(R, m[:, 3])
    missing = np.flatnonzero(np.isnan(poses[:, 0, 0]))
    if missing.size:
        raise DatasetError(f"{path}: no pose for cloud {int(missing[0])} "
                           f"({missing.size} of {num_clouds} missing)")
    return poses


def read_metadata_txt(path: str | os.PathLike, num_clouds: int) -> np.ndarray:
    """``metadata.txt`` (header, ``idx x y z``) -> ``(num_clouds, 3)`` float64, NaN if absent."""
    path = Path(path)
    pos = np.full((num_clouds, 3), np.nan)
    for lineno, toks in _data_rows(path, 4, "metadata.txt (idx x y z)"):
        pos[_index(toks[0], num_clouds, path, lineno)] = _floats(toks[1:4], path, lineno)
    return pos


def read_groundtruths(path: str | os.PathLike) -> list[tuple[int, int, np.ndarray]]:
    """``groundtruths.txt`` -> ``[(idx1, idx2, T (4, 4) float64)]``, T maps idx2 into idx1.

    Raises :class:`DatasetError` naming file and line for missing columns, non-numeric values
    or a quaternion whose norm is off 1 by more than ``QUAT_NORM_TOLERANCE``.
    """
    path = Path(path)
    require_file(path, "registration ground truth groundtruths.txt")
    pairs = []
    for lineno, toks in _data_rows(path, 9, "groundtruths.txt (" + " ".join(GROUNDTRUTH_HEADER) + ")"):
        i1 = _index(toks[0], None, path, lineno)
        i2 = _index(toks[1], None, path, lineno)
        v = _floats(toks[2:9], path, lineno)
        q = v[3:7]
        norm = float(np.linalg.norm(q))
        if abs(1.0 - norm) > QUAT_NORM_TOLERANCE:
            raise DatasetError(
                f"{path}:{lineno}: quaternion (w x y z) {q.tolist()} has norm {norm:.4f}, "
                f"not a unit quaternion (tolerance {QUAT_NORM_TOLERANCE})")
        pairs.append((i1, i2, make_transform(quat_to_matrix(q), v[:3])))
    if not pairs:
        raise DatasetError(f"{path}: no test pairs in the file")
    return pairs


def cluster_file_names(pair: int) -> tuple[str, str]:
    """The two cluster files of pair number ``pair`` (0-based): ``{pair}_0.bin``, ``{pair}_1.bin``."""
    return f"{pair}_0.bin", f"{pair}_1.bin"


def read_cluster_index(path: str | os.PathLike) -> list[tuple[str, str, int]]:
    """``clusters/filenames.txt`` -> ``[(file0, file1, label)]``, label 1 matching / 0 not.

    As the original reads it: after the header line, data line ``i`` (0-based; blank lines are
    skipped) is pair ``i``, its label is the line's *last* token, and its files are named from
    the line number (:func:`cluster_file_names`); the other tokens are ignored, so lines of one
    token (the original's own files) and of three (``0_0.bin 0_1.bin 1``, the simulator's) both
    work. Raises :class:`DatasetError` naming file and line for a last token other than 0 or 1.
    """
    path = Path(path)
    require_file(path, "cluster pair index filenames.txt")
    lines = path.read_text().splitlines()
    pairs = []
    for i, line in enumerate(lines[1:], start=2):
        toks = line.split()
        if not toks:
            continue
        if toks[-1] not in ("0", "1"):
            raise DatasetError(
                f"{path}:{i}: the last token of a pair line must be its label, 0 or 1, "
                f"got {line.strip()!r}")
        pairs.append((*cluster_file_names(len(pairs)), int(toks[-1])))
    if not pairs:
        raise DatasetError(f"{path}: no cluster pairs after the header line")
    return pairs


class _LRU:
    """A small thread-safe LRU cache ``key -> value`` (``maxsize=None``: keep everything)."""

    def __init__(self, maxsize: int | None):
        self.maxsize = maxsize
        self._d: OrderedDict = OrderedDict()
        self._lock = threading.Lock()

    def get(self, key, make):
        with self._lock:
            if key in self._d:
                self._d.move_to_end(key)
                return self._d[key]
        value = make()
        with self._lock:
            self._d[key] = value
            if self.maxsize is not None and len(self._d) > self.maxsize:
                self._d.popitem(last=False)
        return value


@register("oxford", "synthetic")
class OxfordDataset:
    """The Oxford layout (real RobotCar data prepared by the original, or the simulator's).

    Parts are read lazily: a root with only ``test_models/`` serves test pairs; asking for
    training clouds then raises a :class:`DatasetError` naming the missing folder.

    Args:
      root: dataset folder holding ``train/``, ``clusters/``, ``test_models/`` (any subset).
      cache_size: training clouds kept in memory by the reader (0: none, the default, since
        the training pipeline caches the cropped xyz itself; None: all; ~0.5 MB each).
    """

    name = "oxford"

    def __init__(self, root: str | os.PathLike, cache_size: int | None = 0):
        self.root = Path(root)
        if not self.root.is_dir():
            raise DatasetError(f"{self.root}: dataset folder not found")
        if not any((self.root / d).is_dir() for d in ("train", "clusters", "test_models")):
            raise DatasetError(
                f"{self.root}: not a dataset of the Oxford layout (none of the folders "
                f"train/, clusters/, test_models/ exist)")
        self._cache = _LRU(cache_size)
        self._entries: list[TrainEntry] | None = None
        self._poses: np.ndarray | None | bool = False  # False: not read yet
        self._lock = threading.Lock()

    # ---- training -------------------------------------------------------------------------
    @property
    def train_dir(self) -> Path:
        return require_dir(self.root / "train", "training clouds and train.txt")

    @property
    def entries(self) -> list[TrainEntry]:
        with self._lock:
            if self._entries is None:
                self._entries = parse_train_txt(self.train_dir / "train.txt")
                self._excluded_cache = [None] * len(self._entries)
            return self._entries

    @property
    def num_train(self) -> int:
        return len(self.entries)

    def train_path(self, index: int) -> Path:
        return self.train_dir / self.entries[index].path

    def positives(self, index: int) -> np.ndarray:
        return self.entries[index].positives

    def non_negatives(self, index: int) -> np.ndarray:
        """Clouds within tau_n (50 m) by the labels; may or may not list the positives."""
        return self.entries[index].non_negatives

    def _excluded(self, index: int) -> np.ndarray:
        """Sorted unique indices that are not negatives of ``index``: itself, its positives and
        non-negatives (cached)."""
        entries = self.entries
        ex = self._excluded_cache[index]
        if ex is None:
            e = entries[index]
            ex = np.union1d(np.union1d(e.positives, e.non_negatives), [index])
            self._excluded_cache[index] = ex
        return ex

    def negatives(self, index: int) -> np.ndarray:
        """All clouds that are neither the anchor, a positive nor a non-negative."""
        return np.setdiff1d(np.arange(self.num_train), self._excluded(index))

    def valid_anchors(self) -> np.ndarray:
        """``(A,)`` int64 indices of clouds with >= 1 positive and >= 1 negative."""
        n = self.num_train
        return np.array([i for i, e in enumerate(self.entries)
                         if e.positives.size and n - self._excluded(i).size > 0], dtype=np.int64)

    def sample_triplet(self, anchor: int, rng: np.random.Generator,
                       anchor_as_positive: bool = True) -> tuple[int, int, int]:
        """``(anchor, positive, negative)`` line indices.

        The positive is uniform over the anchor's positives and, with ``anchor_as_positive``
        (the original's rule: ``oxford_generate_train_cases.m`` takes every cloud with d < 5 m,
        the anchor itself included), the anchor itself: then both members of the pair are the
        same cloud, downsampled and augmented independently. The negative is uniform over the
        clouds that are neither the anchor, a positive nor a non-negative. An anchor still needs
        one positive other than itself (:meth:`valid_anchors`).
        """
        e = self.entries[anchor]
        if not e.positives.size:
            raise DatasetError(f"{self.train_dir / 'train.txt'}:{anchor + 1}: cloud has no positives")
        if anchor_as_positive:
            k = int(rng.integers(e.positives.size + 1))     # k == size: the anchor itself
            pos = int(anchor) if k == e.positives.size else int(e.positives[k])
        else:
            pos = int(e.positives[rng.integers(e.positives.size)])
        excluded = self._excluded(anchor)
        n = self.num_train
        if excluded.size >= n:
            raise DatasetError(f"{self.train_dir / 'train.txt'}:{anchor + 1}: cloud has no negatives")
        # uniform over the complement: draw a rank among the allowed clouds and map it
        # past the (sorted) excluded indices.
        r = int(rng.integers(n - excluded.size))
        neg = r + int(np.searchsorted(excluded - np.arange(excluded.size), r, side="right"))
        return int(anchor), pos, neg

    def load_train_cloud(self, index: int) -> np.ndarray:
        """Training cloud ``index``: ``(N, 6)`` float32, cached in memory."""
        return self._cache.get(("train", index), lambda: read_layout_bin(self.train_path(index)))

    @property
    def train_poses(self) -> np.ndarray | None:
        """``(N, 4, 4)`` float64 exact poses from ``train/poses.txt``, or None without it."""
        if self._poses is False:
            p = self.train_dir / "poses.txt"
            self._poses = read_poses_txt(p, self.num_train) if p.is_file() else None
        return self._poses

    @property
    def has_poses(self) -> bool:
        return self.train_poses is not None

    @property
    def train_groups(self) -> np.ndarray | None:
        """``(N,)`` str labels of the clouds' groups (sensor x scene cells) from
        ``train/groups.txt``, or None without it; ``DatasetError`` when its line count is not
        ``train.txt``'s."""
        p = self.train_dir / GROUPS_FILE
        if not p.is_file():
            return None
        labels = [ln.strip() for ln in p.read_text().splitlines()]
        while labels and not labels[-1]:
            labels.pop()
        if len(labels) != self.num_train or not all(labels):
            raise DatasetError(f"{p}: {len(labels)} labels (blank ones: "
                               f"{sum(not x for x in labels)}) for the {self.num_train} clouds "
                               "of train.txt; one non-blank label a cloud")
        return np.asarray(labels)

    def train_positions(self) -> np.ndarray | None:
        """``(N, 3)`` noisy positions from ``train/metadata.txt`` or None."""
        p = self.train_dir / "metadata.txt"
        return read_metadata_txt(p, self.num_train) if p.is_file() else None

    # ---- clusters -------------------------------------------------------------------------
    @property
    def clusters_dir(self) -> Path:
        return require_dir(self.root / "clusters", "cluster pairs and filenames.txt")

    def cluster_pairs(self) -> list[tuple[str, str, int]]:
        """``[(file0, file1, label)]`` from ``clusters/filenames.txt``."""
        return read_cluster_index(self.clusters_dir / "filenames.txt")

    def load_cluster(self, name: str) -> np.ndarray:
        """Cluster file ``name`` of ``clusters/``: ``(N, 6)`` float32, centred at the origin."""
        return read_layout_bin(self.clusters_dir / name)

    def iter_clusters(self) -> Iterator[tuple[np.ndarray, np.ndarray, int]]:
        """Yields ``(cluster0 (N0, 6), cluster1 (N1, 6), label)`` per pair."""
        for f0, f1, label in self.cluster_pairs():
            yield self.load_cluster(f0), self.load_cluster(f1), label

    # ---- registration test pairs ----------------------------------------------------------
    @property
    def test_dir(self) -> Path:
        return require_dir(self.root / "test_models", "registration test clouds")

    def test_pairs(self) -> Iterator[tuple[int, int, np.ndarray]]:
        """Yields ``(idx1, idx2, T (4, 4) float64)``; T maps cloud idx2 into idx1's frame."""
        yield from read_groundtruths(self.test_dir / "groundtruths.txt")

    def test_cloud_path(self, idx: int) -> Path:
        return self.test_dir / f"{idx}.bin"

    def load_test_cloud(self, idx: int) -> np.ndarray:
        """``test_models/{idx}.bin``: ``(N, 6)`` float32."""
        return read_layout_bin(self.test_cloud_path(idx))

    def __repr__(self) -> str:
        return f"{type(self).__name__}({str(self.root)!r})"
