"""Which cluster pairs validate a training run: never a test set (issue 21, section 2).

Validation FPR@95 is measured during training and picks the checkpoint that ``which="best"``
exports (``featnet_jax.checkpointing``), so its pairs must not be the pairs a figure is reported
on. The training config says where they come from (``configs/oxford.py`` documents the fields):

* ``val_dir``: a folder whose ``clusters/`` (the Oxford layout: ``filenames.txt`` and
  ``{i}_{0,1}.bin``) is not a test set, e.g. clusters cut from held-out training clouds. Used
  whenever it is set.
* ``val_source``, without ``val_dir``:

  - ``"auto"``: ``"data"`` for the simulator's layout (``dataset`` in :data:`SYNTHETIC_DATASETS`),
    ``"none"`` for real data: the ``clusters/`` of the Oxford data is the paper's Table 1 test set;
  - ``"data"``: ``data_dir/clusters/`` without its first ``val_skip_pairs`` pairs, which are left
    to the reported FPR@95 (``evaluate --task=descriptors --max_pairs=N`` reads the first N);
  - ``"none"``: no validation; ``which="best"`` then falls back to the latest checkpoint.
"""
from __future__ import annotations

import os
from pathlib import Path
from typing import NamedTuple

import numpy as np

from featnet_jax.datasets.oxford import OxfordDataset
from featnet_jax.errors import DatasetError

#: ``val_source`` values.
VAL_SOURCES = ("auto", "data", "none")
#: Dataset names (``config.dataset``) whose ``clusters/`` the simulator wrote from training
#: clouds, so that a part of it may validate; for the others (real data) it is a test set.
SYNTHETIC_DATASETS = ("synthetic",)


class ClusterPairs:
    """The cluster pairs of one ``clusters/`` folder, without its first ``skip`` pairs.

    Serves what ``ClusterValidation`` reads: ``root``, ``cluster_pairs()`` and
    ``load_cluster(name) -> (N, 6)`` float32, metres.
    """

    def __init__(self, dataset: OxfordDataset, skip: int = 0):
        self.dataset = dataset
        self.root = dataset.root
        self.skip = int(skip)

    def cluster_pairs(self) -> list[tuple[str, str, int]]:
        """``[(file0, file1, label)]`` of the pairs after the first ``skip``."""
        return self.dataset.cluster_pairs()[self.skip:]

    def load_cluster(self, name: str) -> np.ndarray:
        return self.dataset.load_cluster(name)


class ValidationSource(NamedTuple):
    """Where validation pairs come from: ``pairs`` (None: no validation) and a sentence saying
    which pairs, or why there are none."""

    pairs: ClusterPairs | None
    description: str


def _index_file(root: Path) -> Path:
    return root / "clusters" / "filenames.txt"


def validation_source(dataset: str, data_dir: str | os.PathLike, val_dir: str = "",
                      val_source: str = "auto", val_skip_pairs: int = 0) -> ValidationSource:
    """The validation pairs of a run (see the module docstring for the rules).

    Args:
      dataset: the config's dataset name (``oxford``, ``synthetic``, ``kitti``, ...).
      data_dir: the training data folder.
      val_dir: a folder with a ``clusters/`` that is not a test set ("": none).
      val_source: ``"auto"``, ``"data"`` or ``"none"`` (used without ``val_dir``).
      val_skip_pairs: with ``"data"``, the first pairs of ``data_dir/clusters/`` left out.

    Returns:
      :class:`ValidationSource`.

    Raises:
      DatasetError: an unknown ``val_source``, a negative ``val_skip_pairs``, or a ``val_dir``
        without ``clusters/filenames.txt`` (a folder the user named must be usable).
    """
    if val_source not in VAL_SOURCES:
        raise DatasetError(f"val_source {val_source!r}: choose one of {', '.join(VAL_SOURCES)}")
    if val_skip_pairs < 0:
        raise DatasetError(f"val_skip_pairs must be >= 0, got {val_skip_pairs}")
    if val_dir:
        root = Path(val_dir)
        if not _index_file(root).is_file():
            raise DatasetError(f"{_index_file(root)}: missing file (val_dir must hold the "
                               "validation cluster pairs: clusters/filenames.txt and "
                               "clusters/{i}_0.bin, {i}_1.bin)")
        return ValidationSource(ClusterPairs(OxfordDataset(root)),
                                f"the cluster pairs of {root / 'clusters'} (val_dir)")
    if val_source == "auto":
        val_source = "data" if dataset in SYNTHETIC_DATASETS else "none"
        if val_source == "none":
            return ValidationSource(None, (
                f"{Path(data_dir) / 'clusters'} of real data ({dataset}) is the paper's Table 1 "
                "test set and does not validate; pass --set val_dir=FOLDER (clusters/ made "
                "from held-out training clouds) for validation FPR@95 and which='best'"))
    if val_source == "none":
        return ValidationSource(None, "val_source is 'none'")
    root = Path(data_dir)
    if not _index_file(root).is_file():
        return ValidationSource(None, f"{_index_file(root)} does not exist")
    pairs = ClusterPairs(OxfordDataset(root), val_skip_pairs)
    if not pairs.cluster_pairs():
        return ValidationSource(None, (
            f"{_index_file(root)} has no pairs after the first {val_skip_pairs}, which are left "
            "to the reported FPR@95 (lower it: --set val_skip_pairs=N)"))
    return ValidationSource(
        pairs,
        f"the cluster pairs of {root / 'clusters'} after its first {val_skip_pairs} (those are "
        "left to the reported FPR@95)")


def config_validation_source(config) -> ValidationSource:
    """:func:`validation_source` of a training config (``configs/*.py``); configs written before
    these fields existed get the defaults."""
    return validation_source(str(config.dataset), str(config.data_dir),
                             str(config.get("val_dir", "")),
                             str(config.get("val_source", "auto")),
                             int(config.get("val_skip_pairs", 0)))
