"""A folder of scans in any format of :func:`featnet_jax.io.read_point_cloud`.

Every file whose extension the reader takes (:data:`featnet_jax.io.SUPPORTED_EXTENSIONS`:
``.bin`` with 3, 4 or 6 columns, ``.npy``, ``.ply``, ``.pcd``, ``.vtk``, ``.las`` / ``.laz``,
``.csv`` / ``.xyz`` / ``.txt`` with named columns, e.g. the ETH registration datasets). Scans
are sorted by file name and numbered from 0. An optional ``groundtruths.txt`` in the folder (the
Oxford test format, indices into that order) provides registration test pairs.
"""
from __future__ import annotations

import os
from pathlib import Path
from typing import Iterator

import numpy as np

from featnet_jax.datasets.base import register
from featnet_jax.datasets.oxford import read_groundtruths
from featnet_jax.errors import DatasetError
from featnet_jax.io import SUPPORTED_EXTENSIONS, read_point_cloud


@register("generic")
class GenericDataset:
    """Scans in a folder (not recursive).

    Args:
      root: the folder.
      cols: column count of ``.bin`` files (3, 4 or 6; None: inferred per file by the reader).
    """

    name = "generic"

    def __init__(self, root: str | os.PathLike, cols: int | None = None):
        self.root = Path(root)
        if not self.root.is_dir():
            raise DatasetError(f"{self.root}: scan folder not found")
        self.cols = cols
        self.paths = sorted(p for p in self.root.iterdir()
                            if p.is_file() and p.suffix.lower() in SUPPORTED_EXTENSIONS
                            and p.name != "groundtruths.txt")
        if not self.paths:
            raise DatasetError(
                f"{self.root}: no point cloud files (extensions {', '.join(SUPPORTED_EXTENSIONS)})")

    def __len__(self) -> int:
        return len(self.paths)

    def load(self, index: int) -> np.ndarray:
        """Scan ``index``: ``(N, 3 + C)`` float32, ``x y z`` then the file's further columns."""
        pc = read_point_cloud(self.paths[index], cols=self.cols)
        points = pc.points.astype(np.float32)   # the reader keeps float64 coordinates
        return points if pc.extra is None else np.concatenate([points, pc.extra], axis=1)

    def test_pairs(self) -> Iterator[tuple[int, int, np.ndarray]]:
        gt = self.root / "groundtruths.txt"
        if not gt.is_file():
            raise DatasetError(f"{gt}: no ground truth in this scan folder")
        for i1, i2, T in read_groundtruths(gt):
            for i in (i1, i2):
                if i >= len(self.paths):
                    raise DatasetError(f"{gt}: index {i} out of range ({len(self.paths)} scans)")
            yield i1, i2, T

    def load_test_cloud(self, idx: int) -> np.ndarray:
        return self.load(idx)
