"""Fixtures shared by the command-line tests (helpers in tests/_cli.py)."""
from __future__ import annotations

import os

import pytest

from _cli import CACHE, random_variables


@pytest.fixture(scope="module", autouse=True)
def compilation_cache(tmp_path_factory):
    CACHE.setdefault("JAX_COMPILATION_CACHE_DIR", os.environ.get(
        "JAX_COMPILATION_CACHE_DIR", str(tmp_path_factory.getbasetemp() / "jax_cache")))


@pytest.fixture(scope="module")
def checkpoint(tmp_path_factory) -> str:
    """Random weights saved with pretrained.save_variables (a folder --checkpoint accepts)."""
    from featnet_jax import pretrained

    v, cfg = random_variables()
    d = tmp_path_factory.mktemp("weights")
    pretrained.save_variables(d, v, cfg)
    return str(d)
