"""Shared helpers of the command-line tests: run an entry point in a subprocess with a JAX
compilation cache shared by the test session, and randomly initialised weights on disk."""
from __future__ import annotations

import os
import signal
import subprocess
import sys
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
EXAMPLE = REPO.parent / "shared" / "data" / "3dfeatnet_example"
CACHE: dict[str, str] = {}
#: the command-line entry points: ``python -m experiments.<name>``
ENTRY_POINTS = sorted(p.stem for p in (REPO / "experiments").glob("*.py")
                      if not p.stem.startswith("_"))


def xla_flags(devices: int) -> str:
    """``XLA_FLAGS`` for a subprocess with ``devices`` host devices: the test session's flags
    (XLA:CPU's loop emitters, conftest.py) with ``--xla_force_host_platform_device_count``."""
    flags = [f for f in os.environ.get("XLA_FLAGS", "").split()
             if not f.startswith("--xla_force_host_platform_device_count")]
    return " ".join(flags + [f"--xla_force_host_platform_device_count={devices}"])


def run_cli(module: str, *args: str, env: dict | None = None) -> subprocess.CompletedProcess:
    """``python -m experiments.<module> args...`` from the repository root."""
    e = dict(os.environ, JAX_PLATFORMS="cpu", **CACHE)
    e.update(env or {})
    return subprocess.run([sys.executable, "-m", f"experiments.{module}", *args], cwd=REPO,
                          capture_output=True, text=True, timeout=900, env=e)


def start_cli(module: str, *args: str, stderr, env: dict | None = None) -> subprocess.Popen:
    """Start ``python -m experiments.<module> args...`` in its own session (process group, as
    a terminal's foreground job: ``os.killpg`` reaches it and its workers), stdout discarded,
    stderr to the open file ``stderr``."""
    e = dict(os.environ, JAX_PLATFORMS="cpu", **CACHE)
    e.update(env or {})
    return subprocess.Popen([sys.executable, "-m", f"experiments.{module}", *args], cwd=REPO,
                            stdout=subprocess.DEVNULL, stderr=stderr, env=e,
                            start_new_session=True, preexec_fn=_foreground_signals)


def _foreground_signals() -> None:
    """In the child before exec: Ctrl-C with its default action, as a terminal's foreground job
    has it. A process started in the background by a script (``cmd &`` without job control)
    inherits SIGINT ignored, and Python then keeps it ignored: the Ctrl-C tests would see the
    command run on to the end (seen when the suite was started that way)."""
    signal.signal(signal.SIGINT, signal.SIG_DFL)


def random_variables():
    """Randomly initialised FeatNet variables and their (default) config."""
    import jax
    import jax.numpy as jnp

    from featnet_jax.config import FeatNetConfig
    from featnet_jax.model import FeatNet

    cfg = FeatNetConfig()
    return FeatNet(cfg).init(jax.random.PRNGKey(0), jnp.zeros((1, 8, cfg.nsample, 3)), False), cfg
