"""Weights saving/loading: round trip, shape check, and clear errors for missing/corrupt files."""
import json

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from featnet_jax import pretrained
from featnet_jax.config import FeatNetConfig
from featnet_jax.errors import CheckpointError
from featnet_jax.pretrained import (CONFIG_FILE, WEIGHTS_FILE, load_default, load_variables,
                                    read_metadata, save_variables)

# A tiny model so that init is fast.
TINY = FeatNetConfig(nsample=8, descriptor_dim=4, detector_mlp=(4, 8), detector_head=(4,),
                     descriptor_mlp=(4, 8), descriptor_mid=8)


def _random_variables(seed=0):
    rng = np.random.default_rng(seed)
    return {"params": {"detector": {"dense": {"kernel": rng.normal(size=(3, 4)).astype(np.float32),
                                              "bias": rng.normal(size=4).astype(np.float32)}},
                       "descriptor": {"out": {"kernel": rng.normal(size=(4, 2)).astype(
                           np.float32)}}},
            "batch_stats": {"detector": {"bn": {"mean": rng.normal(size=4).astype(np.float32),
                                                "var": rng.uniform(size=4).astype(np.float32)}}}}


def _assert_trees_equal(a, b):
    la, ta = jax.tree_util.tree_flatten(a)
    lb, tb = jax.tree_util.tree_flatten(b)
    assert ta == tb
    for x, y in zip(la, lb):
        np.testing.assert_array_equal(np.asarray(x), np.asarray(y))


def test_round_trip_random_variables(tmp_path):
    v = _random_variables()
    save_variables(tmp_path / "w", v, TINY, metadata={"step": 12, "fpr95": 0.4})
    assert (tmp_path / "w" / WEIGHTS_FILE).is_file() and (tmp_path / "w" / CONFIG_FILE).is_file()
    loaded, cfg = load_variables(tmp_path / "w", check=False)
    assert cfg == TINY
    _assert_trees_equal(loaded, v)
    assert all(isinstance(x, jax.Array) for x in jax.tree_util.tree_leaves(loaded))
    assert read_metadata(tmp_path / "w") == {"step": 12, "fpr95": 0.4}
    # The .msgpack file itself is accepted too.
    loaded2, cfg2 = load_variables(tmp_path / "w" / WEIGHTS_FILE, check=False)
    _assert_trees_equal(loaded2, v)
    assert cfg2 == TINY


def test_round_trip_real_model_with_shape_check(tmp_path):
    from featnet_jax.model import FeatNet

    # The model's variable names/shapes (no computation), filled with random values.
    shapes = jax.eval_shape(lambda x: FeatNet(TINY).init(jax.random.key(0), x, False),
                            jax.ShapeDtypeStruct((1, TINY.nsample, 3), jnp.float32))
    rng = np.random.default_rng(1)
    v = jax.tree_util.tree_map(lambda s: rng.normal(size=s.shape).astype(np.float32), shapes)
    save_variables(tmp_path, v, TINY)
    loaded, cfg = load_variables(tmp_path)  # check=True
    _assert_trees_equal(loaded, jax.tree_util.tree_map(np.asarray, dict(v)))
    # Same weights, but a config with another descriptor size: the check names the mismatch.
    doc = json.loads((tmp_path / CONFIG_FILE).read_text())
    doc["config"]["descriptor_dim"] = 5
    (tmp_path / CONFIG_FILE).write_text(json.dumps(doc))
    with pytest.raises(CheckpointError, match=r"default\.msgpack: weights do not match.*"
                                              r"wrong shapes"):
        load_variables(tmp_path)


def test_flat_config_json_accepted(tmp_path):
    save_variables(tmp_path, _random_variables(), TINY)
    (tmp_path / CONFIG_FILE).write_text(TINY.to_json())
    _, cfg = load_variables(tmp_path, check=False)
    assert cfg == TINY


def test_missing(tmp_path):
    with pytest.raises(CheckpointError, match=r"nothing_here: weights not found"):
        load_variables(tmp_path / "nothing_here")
    (tmp_path / "empty").mkdir()
    with pytest.raises(CheckpointError, match=r"empty: no default\.msgpack"):
        load_variables(tmp_path / "empty")
    save_variables(tmp_path / "w", _random_variables(), TINY)
    (tmp_path / "w" / CONFIG_FILE).unlink()
    with pytest.raises(CheckpointError, match=r"default_config\.json: config file not found"):
        load_variables(tmp_path / "w")
    (tmp_path / "x.txt").write_text("hi")
    with pytest.raises(CheckpointError, match=r"x\.txt: not a weights file"):
        load_variables(tmp_path / "x.txt")


def test_corrupt(tmp_path):
    save_variables(tmp_path, _random_variables(), TINY)
    good = (tmp_path / WEIGHTS_FILE).read_bytes()
    (tmp_path / WEIGHTS_FILE).write_bytes(good[: len(good) // 2])  # truncated
    with pytest.raises(CheckpointError, match=r"default\.msgpack: corrupt weights file"):
        load_variables(tmp_path, check=False)
    (tmp_path / WEIGHTS_FILE).write_bytes(b"\x93\x01\x02\x03")  # valid msgpack, wrong content
    with pytest.raises(CheckpointError, match=r"default\.msgpack: weights file does not hold"):
        load_variables(tmp_path, check=False)
    (tmp_path / WEIGHTS_FILE).write_bytes(good)
    (tmp_path / CONFIG_FILE).write_text("{not json")
    with pytest.raises(CheckpointError, match=r"default_config\.json: corrupt config file"):
        load_variables(tmp_path, check=False)
    (tmp_path / CONFIG_FILE).write_text(json.dumps({"config": {"no_such_field": 1}}))
    with pytest.raises(CheckpointError, match=r"invalid FeatNetConfig.*no_such_field"):
        load_variables(tmp_path, check=False)


def test_load_default(monkeypatch, tmp_path):
    monkeypatch.setattr(pretrained, "DEFAULT_WEIGHTS_DIR", tmp_path / "weights")
    with pytest.raises(CheckpointError, match=r"weights: no pretrained weights shipped"):
        load_default()
    save_variables(tmp_path / "weights", _random_variables(), TINY)
    v, cfg = load_default(check=False)
    _assert_trees_equal(v, _random_variables())
    assert cfg == TINY


def test_shipped_weights_load_if_present():
    if not (pretrained.DEFAULT_WEIGHTS_DIR / WEIGHTS_FILE).is_file():
        pytest.skip("no default weights shipped in featnet_jax/weights/ yet")
    v, cfg = load_default()  # includes the names/shapes check against FeatNet(cfg)
    assert set(v) == {"params", "batch_stats"}
