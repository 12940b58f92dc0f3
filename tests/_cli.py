"""Shared helpers of the command-line tests: run an entry point in a subprocess with a JAX
compilation cache shared by the test session, and randomly initialised weights on disk."""
from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
EXAMPLE = REPO.parent / "shared" / "data" / "3dfeatnet_example"
CACHE: dict[str, str] = {}

#: XLA:CPU flags of the test session (set in conftest.py before JAX starts; subprocesses inherit
#: them): the loop emitters instead of the newer fusion emitters compile a train step ~35 % faster
#: (11.8 -> 7.3 s for tests/test_mixed_precision.py's), and compiling is most of the suite's time
TEST_XLA_FLAGS = "--xla_cpu_use_fusion_emitters=false"


def xla_flags(devices: int | None = None) -> str:
    """``XLA_FLAGS`` for a test process: the caller's, the test flags, and ``devices`` host
    devices when given (``--xla_force_host_platform_device_count``)."""
    base = [f for f in os.environ.get("XLA_FLAGS", "").split()
            if not f.startswith("--xla_force_host_platform_device_count")]
    flags = base + [f for f in TEST_XLA_FLAGS.split() if f not in base]
    if devices is not None:
        flags.append(f"--xla_force_host_platform_device_count={devices}")
    return " ".join(flags)


def run_cli(module: str, *args: str, env: dict | None = None) -> subprocess.CompletedProcess:
    """``python -m experiments.<module> args...`` from the repository root."""
    e = dict(os.environ, JAX_PLATFORMS="cpu", **CACHE)
    e.update(env or {})
    return subprocess.run([sys.executable, "-m", f"experiments.{module}", *args], cwd=REPO,
                          capture_output=True, text=True, timeout=900, env=e)


def random_variables():
    """Randomly initialised FeatNet variables and their (default) config."""
    import jax
    import jax.numpy as jnp

    from featnet_jax.config import FeatNetConfig
    from featnet_jax.model import FeatNet

    cfg = FeatNetConfig()
    return FeatNet(cfg).init(jax.random.PRNGKey(0), jnp.zeros((1, 8, cfg.nsample, 3)), False), cfg
