"""Dataset readers (one module per layout, one interface) and the training input pipeline.

``DATASETS`` maps a name to its reader class: ``oxford`` and ``synthetic`` (the Oxford layout,
:mod:`.oxford`), ``kitti`` (the layout written by ``experiments.prepare_kitti``, :mod:`.kitti`),
``generic`` (a folder of scans in any format of :mod:`featnet_jax.io`, :mod:`.generic`),
``example`` (the real Oxford example pair, evaluation only, :mod:`.example`).
"""
from featnet_jax.datasets.base import (DATASETS, Dataset, TrainingDataset, get_dataset,
                                       read_layout_bin)
from featnet_jax.datasets.oxford import OxfordDataset
from featnet_jax.datasets.kitti import KittiDataset
from featnet_jax.datasets.generic import GenericDataset
from featnet_jax.datasets.example import ExampleDataset

__all__ = ["DATASETS", "Dataset", "TrainingDataset", "get_dataset", "read_layout_bin",
           "OxfordDataset", "KittiDataset", "GenericDataset",
           "ExampleDataset"]
