"""Data parallelism: one train step on 8 (virtual CPU) devices equals the step on 1 device.

The 8 devices need ``XLA_FLAGS=--xla_force_host_platform_device_count=8`` before JAX starts, so
the comparison runs in a subprocess.
"""
import os
import subprocess
import sys
import textwrap
from pathlib import Path

import pytest

from _cli import xla_flags

ROOT = Path(__file__).resolve().parents[1]

SCRIPT = textwrap.dedent(r"""
    import json
    import jax, jax.numpy as jnp, numpy as np, optax
    from featnet_jax.config import FeatNetConfig
    from featnet_jax import sharding as shd
    from featnet_jax.training import create_train_state, make_train_step

    assert len(jax.devices()) == 8, jax.devices()
    cfg = FeatNetConfig(num_clusters=16, nsample=8)
    rng = np.random.default_rng(0)
    B, N = 8, 256
    base = rng.uniform(-6, 6, (B, N, 3)).astype(np.float32)
    batch = {"anchor": base,
             "positive": (base + rng.normal(0, 0.05, base.shape)).astype(np.float32),
             "negative": rng.uniform(-6, 6, (B, N, 3)).astype(np.float32),
             "T_pos_to_anchor": np.tile(np.eye(4, dtype=np.float32), (B, 1, 1)),
             "has_pose": np.ones(B, bool)}
    out = {}
    # SGD: the update is linear in the gradient. (Adam's first step, lr * g / (|g| + eps), turns
    # the float noise of gradients that are zero in exact arithmetic -- biases before a
    # BatchNorm -- into updates of +-lr, so it cannot be compared to float tolerance.)
    for mode, loss in (("full", "weak+pose"),):
        step = make_train_step(cfg, mode=mode, loss=loss)
        res = {}
        for ndev in (1, 8):
            mesh = shd.make_mesh(jax.devices()[:ndev])
            state = create_train_state(jax.random.key(1), cfg, optax.sgd(0.1), N)
            state = shd.replicate(state, mesh)
            before = [np.asarray(x) for x in jax.tree_util.tree_leaves(state.params)]
            b = shd.shard_batch(batch, mesh)
            assert len(b["anchor"].sharding.device_set) == ndev
            new, metrics = step(state, b, jax.random.key(2))
            new_leaves = jax.tree_util.tree_leaves(new.params)
            # parameters stay replicated (a full copy on every device)
            assert all(x.sharding.is_fully_replicated for x in new_leaves)
            res[ndev] = (float(metrics["loss"]),
                         [np.asarray(x) for x in new_leaves],
                         [np.asarray(x) for x in jax.tree_util.tree_leaves(new.batch_stats)],
                         before)   # the step donates (deletes) the old state
        (l1, p1, s1, _), (l8, p8, s8, _) = res[1], res[8]
        np.testing.assert_allclose(l8, l1, rtol=1e-5, atol=1e-6)
        # the step changed the parameters, identically on 1 and 8 devices
        moved = max(float(np.abs(a - b).max()) for a, b in zip(p1, res[1][3]))
        assert moved > 1e-4, moved
        for a, b in zip(p1, p8):
            np.testing.assert_allclose(b, a, rtol=1e-4, atol=1e-5)
        # BatchNorm statistics over the global batch (not per device)
        for a, b in zip(s1, s8):
            np.testing.assert_allclose(b, a, rtol=1e-4, atol=1e-5)
        out[mode] = {"loss_1": l1, "loss_8": l8, "param_change": moved}
    print("RESULT", json.dumps(out))
""")


@pytest.mark.slow
def test_eight_devices_equal_one():
    env = dict(os.environ, XLA_FLAGS=xla_flags(8),
               JAX_PLATFORMS="cpu")
    proc = subprocess.run([sys.executable, "-c", SCRIPT], cwd=ROOT, env=env,
                          capture_output=True, text=True, timeout=600)
    assert proc.returncode == 0, proc.stdout[-3000:] + proc.stderr[-3000:]
    assert "RESULT" in proc.stdout


def test_batch_must_split_over_devices():
    import jax
    from featnet_jax import sharding as shd
    from featnet_jax.errors import UserError
    mesh = shd.make_mesh()
    shd.check_batch_size(mesh.devices.size * 3, mesh)
    if mesh.devices.size > 1:
        with pytest.raises(UserError, match="not divisible"):
            shd.check_batch_size(mesh.devices.size + 1, mesh)
    assert shd.process_batch_slice(6) == slice(0, 6) or jax.process_count() > 1


def test_shard_and_replicate_single_process():
    import jax
    import numpy as np
    from featnet_jax import sharding as shd
    mesh = shd.make_mesh()
    b = shd.shard_batch({"x": np.arange(12.0).reshape(mesh.devices.size * 0 + 6, 2)}, mesh)
    np.testing.assert_array_equal(np.asarray(b["x"]), np.arange(12.0).reshape(6, 2))
    r = shd.replicate({"w": np.ones(3)}, mesh)
    assert r["w"].sharding.is_fully_replicated
    assert mesh.axis_names == ("data",) and mesh.devices.size == len(jax.devices())
