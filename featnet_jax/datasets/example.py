"""The real Oxford example pair of ``data/3dfeatnet_example`` (``oxford_{270,456}.bin``).

One registration test pair (REFERENCE.md: test case 26 of the Oxford test set), with its
ground truth; registered as ``"example"`` (``experiments.evaluate --dataset=example``).
"""
from __future__ import annotations

import os
from pathlib import Path
from typing import Iterator

import numpy as np

from featnet_jax.datasets.base import read_layout_bin, register, require_file
from featnet_jax.geometry import make_transform, quat_to_matrix

#: Cloud indices of the pair: ``oxford_<idx>.bin``; the ground truth maps the second into the
#: first one's frame.
EXAMPLE_INDICES = (270, 456)
#: Ground truth translation (metres) and quaternion ``(w, x, y, z)`` mapping oxford_456 into
#: oxford_270's frame (REFERENCE.md).
EXAMPLE_T = (11.2205663032545, 4.91111082490333, 0.113109519604)
EXAMPLE_Q = (0.949471387446567, -0.00459102089212152, -0.000201595593149864, -0.313819958426285)


@register("example")
class ExampleDataset:
    """The Oxford example pair: :meth:`test_pairs` and :meth:`load_test_cloud` of
    :class:`featnet_jax.datasets.Dataset`."""

    name = "example"

    def __init__(self, root: str | os.PathLike):
        self.root = Path(root)
        for i in EXAMPLE_INDICES:
            require_file(self.root / f"oxford_{i}.bin",
                         "the Oxford example pair; expected ../shared/data/3dfeatnet_example")

    def test_pairs(self) -> Iterator[tuple[int, int, np.ndarray]]:
        """Yields the one pair ``(270, 456, T (4, 4) float64)``."""
        i1, i2 = EXAMPLE_INDICES
        yield i1, i2, make_transform(quat_to_matrix(np.array(EXAMPLE_Q)), np.array(EXAMPLE_T))

    def load_test_cloud(self, idx: int) -> np.ndarray:
        """Cloud ``idx``: ``(N, 6)`` float32 ``x y z nx ny nz``, metres."""
        return read_layout_bin(self.root / f"oxford_{idx}.bin")
