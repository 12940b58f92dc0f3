"""Orbax checkpoints: exact round trip of a train state, retention (last few + best), and
``restore_variables`` of a run's workdir."""
import jax
import jax.numpy as jnp
import numpy as np
import optax
import pytest
from flax import linen as nn
from flax.training import train_state

from featnet_jax.checkpointing import (NO_VALIDATION, PhaseCheckpointer, phase_dir,
                                        restore_selected, restore_variables)
from featnet_jax.config import FeatNetConfig
from featnet_jax.errors import CheckpointError


class _State(train_state.TrainState):
    batch_stats: dict


class _Net(nn.Module):
    @nn.compact
    def __call__(self, x, train=True):
        x = nn.Dense(4)(x)
        return nn.BatchNorm(use_running_average=not train)(x)


def _state(seed):
    v = _Net().init(jax.random.key(seed), jnp.ones((2, 3)))
    return _State.create(apply_fn=None, params=v["params"], tx=optax.adam(1e-3),
                         batch_stats=v["batch_stats"])


def _leaves(tree):
    return [np.asarray(x) for x in jax.tree_util.tree_leaves(tree)]


def _advance(state, k):
    grads = jax.tree_util.tree_map(lambda p: jnp.full_like(p, 0.1 * k), state.params)
    return state.apply_gradients(grads=grads).replace(
        batch_stats=jax.tree_util.tree_map(lambda b: b + k, state.batch_stats))


def test_round_trip_and_retention(tmp_path):
    cfg = FeatNetConfig(nsample=8, num_clusters=16)
    ckpt = PhaseCheckpointer(phase_dir(tmp_path, "full"), keep=2)
    state = _state(0)
    fprs = {1: 0.5, 2: None, 3: 0.2, 4: None, 5: 0.6, 6: None}
    saved = {}
    for step, f in fprs.items():
        state = _advance(state, step)
        saved[step] = state
        ckpt.save(step, state, jax.random.key(step),
                  {"phase": "full", "model_config": cfg.to_dict()}, fpr95=f)
    ckpt.wait()
    assert ckpt.all_steps() == [3, 5, 6]   # last 2 + best (lowest FPR@95)
    assert ckpt.best_step() == 3 and ckpt.latest_step() == 6
    restored, rng, meta = ckpt.restore(5, _state(1))
    assert int(restored.step) == int(saved[5].step) == 5
    for a, b in zip(_leaves(restored), _leaves(saved[5])):
        np.testing.assert_array_equal(a, b)
    np.testing.assert_array_equal(jax.random.key_data(rng), jax.random.key_data(jax.random.key(5)))
    assert meta["phase"] == "full" and meta["step"] == 5 and meta["fpr95"] == 0.6
    ckpt.close()

    variables, config = restore_variables(tmp_path)          # best of the last phase
    assert config == cfg
    for a, b in zip(_leaves(variables["params"]), _leaves(saved[3].params)):
        np.testing.assert_array_equal(a, b)
    np.testing.assert_array_equal(_leaves(variables["batch_stats"])[0],
                                  _leaves(saved[3].batch_stats)[0])
    variables, _ = restore_variables(tmp_path, which="latest")
    np.testing.assert_array_equal(_leaves(variables["params"])[0], _leaves(saved[6].params)[0])
    variables, _ = restore_variables(tmp_path / "checkpoints" / "full" / "5")   # one step folder
    np.testing.assert_array_equal(_leaves(variables["params"])[0], _leaves(saved[5].params)[0])


def test_full_phase_preferred_over_pretrain(tmp_path):
    cfg = FeatNetConfig(nsample=8)
    for phase, seed in (("pretrain", 0), ("full", 1)):
        c = PhaseCheckpointer(phase_dir(tmp_path, phase), async_save=False)
        c.save(3, _state(seed), jax.random.key(0), {"phase": phase, "model_config": cfg.to_dict()})
        c.close()
    with pytest.warns(UserWarning, match="no checkpoint has a validation FPR@95"):
        variables, _ = restore_variables(tmp_path)
    np.testing.assert_array_equal(_leaves(variables["params"])[0], _leaves(_state(1).params)[0])


def test_best_without_validation_falls_back_to_latest(tmp_path):
    """A run without a validation set (real Oxford data without val_dir) records no FPR@95:
    which="best" restores the latest checkpoint and warns; a validated run does not warn."""
    import warnings

    cfg = FeatNetConfig(nsample=8)
    c = PhaseCheckpointer(phase_dir(tmp_path, "full"), async_save=False)
    for step in (2, 4):
        c.save(step, _state(step), jax.random.key(0), {"phase": "full",
                                                       "model_config": cfg.to_dict()})
    c.close()
    with pytest.warns(UserWarning, match="no checkpoint has a validation FPR@95.*latest, step 4"):
        variables, _, sel = restore_selected(tmp_path)
    assert sel.step == 4 and sel.selected_by == NO_VALIDATION and sel.fpr95 is None
    np.testing.assert_array_equal(_leaves(variables["params"])[0], _leaves(_state(4).params)[0])
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        _, _, sel = restore_selected(tmp_path, which="latest")
        assert (sel.step, sel.selected_by) == (4, "latest")
        _, _, sel = restore_selected(tmp_path / "checkpoints" / "full" / "2")
        assert (sel.step, sel.selected_by) == (2, "step")
    c = PhaseCheckpointer(phase_dir(tmp_path, "full"), async_save=False)
    c.save(6, _state(6), jax.random.key(0), {"phase": "full", "model_config": cfg.to_dict()},
           fpr95=0.4)
    c.save(8, _state(8), jax.random.key(0), {"phase": "full", "model_config": cfg.to_dict()})
    c.close()
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        _, _, sel = restore_selected(tmp_path)
    assert (sel.step, sel.selected_by, sel.fpr95) == (6, "fpr95", 0.4)
    with pytest.raises(CheckpointError, match="which='first'"):
        restore_selected(tmp_path, which="first")


def test_missing(tmp_path):
    with pytest.raises(CheckpointError, match="not found"):
        restore_variables(tmp_path / "nope")
    with pytest.raises(CheckpointError, match="no training checkpoint"):
        restore_variables(tmp_path)


def test_mismatched_structure(tmp_path):
    c = PhaseCheckpointer(phase_dir(tmp_path, "full"), async_save=False)
    c.save(1, _state(0), jax.random.key(0), {"phase": "full"})
    other = _State.create(apply_fn=None, params={"w": jnp.ones((7,))}, tx=optax.sgd(1.0),
                          batch_stats={})
    with pytest.raises(CheckpointError, match="does not fit"):
        c.restore(1, other)
    c.close()


def test_export_weights_cli_writes_loadable_weights(tmp_path):
    """experiments.export_weights: a run's checkpoint -> the msgpack + JSON pair that ships."""
    import subprocess
    import sys
    from pathlib import Path

    from featnet_jax import pretrained

    cfg = FeatNetConfig(nsample=8, orientation="pca")
    c = PhaseCheckpointer(phase_dir(tmp_path / "run", "full"), async_save=False)
    state = _state(2)
    c.save(7, state, jax.random.key(0), {"phase": "full", "model_config": cfg.to_dict()})
    c.close()
    repo = Path(__file__).resolve().parents[1]
    out = tmp_path / "weights"
    r = subprocess.run([sys.executable, "-m", "experiments.export_weights",
                        f"--workdir={tmp_path / 'run'}", f"--out={out}", "--note=test"],
                       cwd=repo, capture_output=True, text=True, timeout=300)
    assert r.returncode == 0, r.stderr
    variables, config = pretrained.load_variables(out, check=False)
    assert config == cfg
    np.testing.assert_array_equal(_leaves(variables["params"])[0], _leaves(state.params)[0])
    meta = pretrained.read_metadata(out)
    assert meta["note"] == "test" and (meta["step"], meta["phase"]) == (7, "full")
    assert meta["selected_by"] == NO_VALIDATION and "no checkpoint has a validation" in r.stderr
    r = subprocess.run([sys.executable, "-m", "experiments.export_weights",
                        f"--workdir={tmp_path / 'missing'}", f"--out={out}"],
                       cwd=repo, capture_output=True, text=True, timeout=300)
    assert r.returncode == 2 and "not found" in r.stderr and "Traceback" not in r.stderr
