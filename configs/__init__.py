"""Training configurations as code (big_vision style): ``get_config(arg=None) -> ConfigDict``.

``CONFIGS`` maps a ``--dataset`` name to its module; each module's docstring holds its command.
"""
from __future__ import annotations

import importlib

import ml_collections

from featnet_jax.errors import UserError

CONFIGS = {
    "oxford": "configs.oxford",
    "kitti": "configs.kitti",
    "synthetic": "configs.synthetic",
    "tiny": "configs.tiny",
}


def get_config(name: str, arg: str | None = None) -> ml_collections.ConfigDict:
    """The default config of dataset ``name`` (a key of :data:`CONFIGS`)."""
    if name not in CONFIGS:
        raise UserError(f"unknown dataset config {name!r}; known: {sorted(CONFIGS)}")
    return importlib.import_module(CONFIGS[name]).get_config(arg)
