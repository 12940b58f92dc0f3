"""featnet_jax.xla_options: XLA:CPU's loop emitters chosen in XLA_FLAGS before JAX starts."""
import os
import subprocess
import sys

import pytest

from featnet_jax import xla_options

PROBE = """
import os, jax, jax.numpy as jnp
from featnet_jax import xla_options
assert xla_options.use_loop_emitters()
print(os.environ["XLA_FLAGS"])
print(float(jax.jit(lambda x: jnp.tanh(x).sum())(jnp.ones(5))))
"""


def test_a_fresh_process_gets_the_flag_and_xla_accepts_it():
    env = {k: v for k, v in os.environ.items() if k != "XLA_FLAGS"}
    env["XLA_FLAGS"] = "--xla_force_host_platform_device_count=2"
    out = subprocess.run([sys.executable, "-c", PROBE], env=env, capture_output=True, text=True,
                         timeout=300)
    assert out.returncode == 0, out.stderr[-2000:]   # XLA aborts on a flag it does not know
    flags, value = out.stdout.split("\n")[:2]
    assert flags.split() == ["--xla_force_host_platform_device_count=2",
                             xla_options.LOOP_EMITTERS]
    assert abs(float(value) - 5 * 0.7615941559557649) < 1e-5


@pytest.mark.parametrize("value, loop", [("false", True), ("0", True), ("true", False)])
def test_a_value_in_xla_flags_is_kept(monkeypatch, value, loop):
    monkeypatch.setenv("XLA_FLAGS", f"--a=1 {xla_options.FLAG}={value}")
    assert xla_options.use_loop_emitters() is loop
    assert os.environ["XLA_FLAGS"] == f"--a=1 {xla_options.FLAG}={value}"


def test_too_late_or_disabled_changes_nothing(monkeypatch):
    import jax
    jax.devices()                                  # this process's backend has started
    monkeypatch.setenv("XLA_FLAGS", "--a=1")
    with pytest.warns(UserWarning, match="already started"):
        assert xla_options.use_loop_emitters() is False
    assert xla_options.use_loop_emitters(enabled=False) is False
    assert os.environ["XLA_FLAGS"] == "--a=1"
