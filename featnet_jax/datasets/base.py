"""The dataset interface, the registry of dataset readers and shared file helpers.

A dataset reader is a small class constructed from its root folder (``cls(root)``) that serves
some of these parts of the original's layouts (REFERENCE.md "Data formats"):

* training clouds and their weak labels (``train/train.txt``) -> :class:`TrainingDataset`;
* registration test pairs (``test_models/``) -> :class:`Dataset` (every reader has them);
* cluster pairs (``clusters/``), for descriptor validation (optional).

``DATASETS`` maps a name (``"oxford"``, ``"synthetic"``, ``"kitti"``, ``"generic"``,
``"example"``) to its class; training and evaluation commands look readers up here.
"""
from __future__ import annotations

import os
from pathlib import Path
from typing import Iterator, Protocol, runtime_checkable

import numpy as np

from featnet_jax.errors import DatasetError, PointCloudError

#: name -> reader class; filled by the dataset modules (see ``featnet_jax.datasets``).
DATASETS: dict[str, type] = {}

#: Columns of a cloud of the layouts: float32 ``x y z nx ny nz``.
LAYOUT_COLUMNS = 6


@runtime_checkable
class Dataset(Protocol):
    """What every dataset reader offers: registration test pairs and their clouds."""

    root: Path

    def test_pairs(self) -> Iterator[tuple[int, int, np.ndarray]]:
        """Yields ``(idx1, idx2, T (4, 4) float64)``, T maps cloud idx2 into idx1's frame."""
        ...

    def load_test_cloud(self, idx: int) -> np.ndarray:
        """Cloud ``idx``: ``(N, 6)`` float32 ``x y z nx ny nz``, metres."""
        ...


@runtime_checkable
class TrainingDataset(Protocol):
    """A dataset with training clouds and weak labels (what ``pipeline.TripletPipeline`` needs)."""

    root: Path

    @property
    def num_train(self) -> int: ...

    def train_path(self, index: int) -> Path: ...

    def load_train_cloud(self, index: int) -> np.ndarray:
        """Training cloud ``index`` (0-based line of train.txt): ``(N, 6)`` float32."""
        ...

    def valid_anchors(self) -> np.ndarray:
        """Indices ``(A,)`` int64 of clouds with at least one positive and one negative."""
        ...

    def sample_triplet(self, anchor: int, rng: np.random.Generator) -> tuple[int, int, int]:
        """``(anchor, positive, negative)`` line indices."""
        ...

    @property
    def train_poses(self) -> np.ndarray | None:
        """``(N, 4, 4)`` float64 exact poses of the clouds' frames in the world, or None."""
        ...


def register(*names: str):
    """Class decorator: ``DATASETS[name] = cls`` for each name."""

    def deco(cls):
        for name in names:
            DATASETS[name] = cls
        return cls

    return deco


def get_dataset(name: str, root: str | os.PathLike):
    """``DATASETS[name](root)`` with a clear error for an unknown name."""
    if name not in DATASETS:
        raise DatasetError(f"unknown dataset {name!r}; known: {sorted(DATASETS)}")
    return DATASETS[name](root)


def require_dir(path: Path, what: str) -> Path:
    """``path`` if it is a folder, else a :class:`DatasetError` naming it and ``what`` it holds."""
    if not path.is_dir():
        raise DatasetError(f"{path}: missing folder ({what})")
    return path


def require_file(path: Path, what: str) -> Path:
    if not path.is_file():
        raise DatasetError(f"{path}: missing file ({what})")
    return path


def read_layout_bin(path: str | os.PathLike, cols: int = LAYOUT_COLUMNS) -> np.ndarray:
    """A float32 ``.bin`` cloud of the layouts -> ``(N, cols)`` float32.

    Raises :class:`PointCloudError` naming the file for a missing, empty or truncated file
    (size not a multiple of ``4 * cols`` bytes) and for non-finite coordinates.
    """
    path = str(path)
    try:
        nbytes = os.path.getsize(path)
    except OSError:
        raise PointCloudError(f"{path}: point cloud file not found") from None
    if nbytes == 0:
        raise PointCloudError(f"{path}: empty point cloud (0 bytes)")
    if nbytes % (4 * cols):
        raise PointCloudError(
            f"{path}: truncated or not a {cols}-column float32 .bin "
            f"({nbytes} bytes is not a multiple of {4 * cols})")
    arr = np.fromfile(path, dtype=np.float32).reshape(-1, cols)
    if not np.isfinite(arr[:, :3]).all():
        bad = int((~np.isfinite(arr[:, :3]).all(axis=1)).sum())
        raise PointCloudError(f"{path}: {bad} of {len(arr)} points have NaN/Inf coordinates")
    return arr


