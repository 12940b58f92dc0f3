"""Fixtures shared by the command-line tests (helpers in tests/_cli.py)."""
from __future__ import annotations

import os

import pytest

from _cli import CACHE, random_variables

from featnet_jax import allocator, xla_options

# as the entry points do, before any test runs JAX; subprocesses inherit the XLA flag. The loop
# emitters compile a train step ~35 % faster, and compiling is most of the suite's time.
allocator.retain_freed_memory()
xla_options.use_loop_emitters()


@pytest.fixture(scope="session", autouse=True)
def compilation_cache(tmp_path_factory):
    """One persistent JAX compilation cache per test worker, used by the tests' own process and
    by the entry points they start (``CACHE`` in their environment): many tests build the same
    jitted step again (a new ``jax.jit`` object, or a new optimiser in the state's static
    fields), and a cache hit replaces a compile of up to ~10 s. Results do not depend on it."""
    import jax

    path = os.environ.get("JAX_COMPILATION_CACHE_DIR",
                          str(tmp_path_factory.getbasetemp() / "jax_cache"))
    CACHE.setdefault("JAX_COMPILATION_CACHE_DIR", path)
    # every subprocess (entry points default to $JAX_COMPILATION_CACHE_DIR) uses it, not ~/.cache
    os.environ["JAX_COMPILATION_CACHE_DIR"] = CACHE["JAX_COMPILATION_CACHE_DIR"]
    jax.config.update("jax_compilation_cache_dir", CACHE["JAX_COMPILATION_CACHE_DIR"])


@pytest.fixture(scope="module")
def checkpoint(tmp_path_factory) -> str:
    """Random weights saved with pretrained.save_variables (a folder --checkpoint accepts)."""
    from featnet_jax import pretrained

    v, cfg = random_variables()
    d = tmp_path_factory.mktemp("weights")
    pretrained.save_variables(d, v, cfg)
    return str(d)
