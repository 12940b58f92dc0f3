"""Weights saving/loading: round trip, shape check, clear errors for missing/corrupt files, and
weights by name (the registry of featnet_jax/weights, --weights, export_weights --name)."""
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


def _model_variables(seed):
    """Random values in the names/shapes of FeatNet(TINY)'s variables (no computation)."""
    from featnet_jax.model import FeatNet

    shapes = jax.eval_shape(lambda x: FeatNet(TINY).init(jax.random.key(0), x, False),
                            jax.ShapeDtypeStruct((1, TINY.nsample, 3), jnp.float32))
    rng = np.random.default_rng(seed)
    return jax.tree_util.tree_map(lambda s: rng.normal(size=s.shape).astype(np.float32),
                                  dict(shapes))


def test_named_weights_in_a_directory(tmp_path):
    assert pretrained.available_weights(tmp_path) == ()
    save_variables(tmp_path, _random_variables(0), TINY)
    save_variables(tmp_path, _random_variables(1), TINY, metadata={"run": "weak"}, name="weak")
    save_variables(tmp_path, _random_variables(2), TINY, name="b-2")
    (tmp_path / "orphan.msgpack").write_bytes((tmp_path / "weak.msgpack").read_bytes())
    (tmp_path / "notes.txt").write_text("not weights")
    assert (tmp_path / "weak.msgpack").is_file() and (tmp_path / "weak_config.json").is_file()
    # default first, then sorted; a .msgpack without its NAME_config.json is not listed
    assert pretrained.available_weights(tmp_path) == ("default", "b-2", "weak")
    for seed, name in enumerate(("default", "weak", "b-2")):
        v, cfg = pretrained.load_named(name, check=False, directory=tmp_path)
        _assert_trees_equal(v, _random_variables(seed))
        assert cfg == TINY
    assert read_metadata(tmp_path / "weak.msgpack") == {"run": "weak"}
    # a folder given as a path loads its default weights, as before
    _assert_trees_equal(load_variables(tmp_path, check=False)[0], _random_variables(0))


def test_unknown_or_bad_weights_name(tmp_path):
    with pytest.raises(CheckpointError, match=r"no pretrained weights shipped \(default\.msgpack "
                                              r"missing; available: none\)"):
        pretrained.load_named("default", directory=tmp_path)
    save_variables(tmp_path, _random_variables(), TINY)
    save_variables(tmp_path, _random_variables(), TINY, name="weak")
    for name in ("nope", "../weak", ""):
        with pytest.raises(CheckpointError, match=r"no weights named .* \(available: default, "
                                                  r"weak\)"):
            pretrained.load_named(name, directory=tmp_path)
    (tmp_path / "orphan.msgpack").write_bytes((tmp_path / "weak.msgpack").read_bytes())
    with pytest.raises(CheckpointError, match=r"orphan_config\.json: config file not found"):
        pretrained.load_named("orphan", directory=tmp_path)
    for name in ("../up", "a b", "", "-x"):
        with pytest.raises(CheckpointError, match=r"is not a plain name"):
            save_variables(tmp_path, _random_variables(), TINY, name=name)
    assert not (tmp_path.parent / "up.msgpack").exists()


def test_load_model_by_name(monkeypatch, tmp_path):
    monkeypatch.setattr(pretrained, "DEFAULT_WEIGHTS_DIR", tmp_path / "weights")
    save_variables(tmp_path / "weights", _model_variables(0), TINY)
    save_variables(tmp_path / "weights", _model_variables(1), TINY, name="weak")
    v, cfg, description = pretrained.load_model()
    _assert_trees_equal(v, _model_variables(0))
    assert description == pretrained.DEFAULT_WEIGHTS_NAME == "shipped default (featnet_jax/weights)"
    v, cfg, description = pretrained.load_model(weights="weak")   # names/shapes checked too
    _assert_trees_equal(v, _model_variables(1))
    assert cfg == TINY and description == "shipped weak (featnet_jax/weights)"
    assert pretrained.load_model(weights="default")[2] == pretrained.DEFAULT_WEIGHTS_NAME
    with pytest.raises(CheckpointError, match=r"no weights named 'strong' \(available: default, "
                                              r"weak\)"):
        pretrained.load_model(weights="strong")
    with pytest.raises(CheckpointError, match=r"both a checkpoint .* and shipped weights by name "
                                              r"\('weak'\) given .*pass one"):
        pretrained.load_model(tmp_path / "weights", weights="weak")


def test_shipped_names_load():
    names = pretrained.available_weights()
    if not names:
        pytest.skip("no weights shipped in featnet_jax/weights/ yet")
    assert ("default" in names) == (names[0] == "default")
    for name in names:
        v, cfg = pretrained.load_named(name)   # includes the names/shapes check
        assert set(v) == {"params", "batch_stats"} and isinstance(cfg, FeatNetConfig)


def test_register_cli_lists_and_checks_weights_names():
    from _cli import run_cli

    r = run_cli("register", "--help")
    assert r.returncode == 0, r.stderr
    names = pretrained.available_weights()
    # absl wraps the help text: compare with whitespace collapsed
    assert "--weights: Shipped weights by name" in " ".join(r.stdout.split())
    assert f"shipped: {', '.join(names) or 'none'}." in " ".join(r.stdout.split())
    r = run_cli("register", "--demo", "--weights=no_such_weights")
    assert r.returncode == 2 and "Traceback" not in r.stderr, r.stderr
    assert (f"no weights named 'no_such_weights' (available: {', '.join(names) or 'none'})"
            in r.stderr), r.stderr


def test_export_weights_cli_name(tmp_path):
    """export_weights --name=weak writes weak.msgpack + weak_config.json that load by name."""
    from _cli import run_cli

    v = _tiny_run(tmp_path / "run")
    out = tmp_path / "weights"
    r = run_cli("export_weights", f"--workdir={tmp_path / 'run'}", f"--out={out}",
                "--name=../weak")
    assert r.returncode == 2 and "is not a plain name" in r.stderr, r.stderr
    r = run_cli("export_weights", f"--workdir={tmp_path / 'run'}", f"--out={out}", "--name=weak")
    assert r.returncode == 0, r.stderr
    assert sorted(p.name for p in out.iterdir()) == ["weak.msgpack", "weak_config.json"]
    assert pretrained.available_weights(out) == ("weak",)
    loaded, cfg = pretrained.load_named("weak", directory=out)
    _assert_trees_equal(loaded, v)
    assert cfg == TINY and read_metadata(out / "weak.msgpack")["step"] == 5


def test_mixture_weights_register_a_hand_held_scan_pair():
    """The shipped ``mixture`` weights (issue 19) are a trained model, not a copy of the
    default: different parameters, and they register a simulated hand-held OS0-128 pair in an
    indoor hall (the per-sensor test sets' kind of pair, another seed) within the paper's success
    bounds."""
    if "mixture" not in pretrained.available_weights():
        pytest.skip("no mixture weights shipped in featnet_jax/weights/")
    import dataclasses as dc

    from featnet_jax import pipeline
    from featnet_jax.evaluation.metrics import is_success
    from featnet_jax.geometry import rre_deg, rte
    from featnet_jax.sim.scenes import SCENES
    from featnet_jax.sim.sensor_tests import HAND_HELD, Cell, _scan_pair, pair_transform

    v, cfg = pretrained.load_named("mixture")
    d, _ = pretrained.load_named("default")
    assert any(not np.array_equal(np.asarray(a), np.asarray(b)) for a, b in
               zip(jax.tree_util.tree_leaves(v), jax.tree_util.tree_leaves(d)))
    cell = Cell("os0_128", "indoor_hall", dc.replace(HAND_HELD, baselines=(2.0, 3.0)))
    (a, b), _ = _scan_pair(cell, SCENES["indoor_hall"], seed=123, pair=0)
    T_gt = pair_transform(a[1], a[2], b[1], b[2])     # maps b into a
    r = pipeline.register(b[0][:, :3].astype(np.float64), a[0][:, :3].astype(np.float64), v, cfg)
    assert r.success, r.failure
    assert is_success(rte(r.transform, T_gt), rre_deg(r.transform, T_gt)), (
        rte(r.transform, T_gt), rre_deg(r.transform, T_gt))


def _shipped_files() -> set[str]:
    """The file names of every weights shipped in featnet_jax/weights/."""
    return {f for name in pretrained.available_weights() for f in pretrained.weights_files(name)}


def test_shipped_files_match_their_digests():
    """featnet_jax/weights/SHA256SUMS holds the digest of every shipped file, and the files are
    those: re-exporting a shipped model (export_weights --overwrite) updates it consciously."""
    if not pretrained.available_weights():
        pytest.skip("no weights shipped in featnet_jax/weights/ yet")
    assert set(pretrained.read_digests()) == _shipped_files()
    for name in pretrained.available_weights():
        assert pretrained.modified_files(name) == (), name


def test_a_modified_copy_of_the_shipped_weights_is_detected(tmp_path, monkeypatch):
    """A named file that differs from its shipped digest loads with one warning naming it, and
    load_model's description says "modified"; unchanged files load without a warning."""
    import shutil
    import warnings

    if "weak" not in pretrained.available_weights():
        pytest.skip("no weak weights shipped in featnet_jax/weights/")
    copy = tmp_path / "weights"
    shutil.copytree(pretrained.DEFAULT_WEIGHTS_DIR, copy)
    v, cfg = pretrained.load_named("weak", check=False, directory=copy)
    v["params"] = jax.tree_util.tree_map(lambda x: x + 1e-3, v["params"])
    save_variables(copy, v, cfg, metadata={"note": "re-exported"}, name="weak")
    with pytest.warns(pretrained.ModifiedWeightsWarning) as record:
        pretrained.load_named("weak", check=False, directory=copy)
    assert len(record) == 1
    assert str(record[0].message) == (
        f"{copy / 'weak.msgpack'}, {copy / 'weak_config.json'}: not the shipped files (SHA-256 "
        f"differs from {copy / 'SHA256SUMS'}: modified, e.g. written over by export_weights); "
        "loaded anyway")
    (copy / "weak.msgpack").write_bytes((pretrained.DEFAULT_WEIGHTS_DIR / "weak.msgpack")
                                        .read_bytes())
    assert pretrained.modified_files("weak", copy) == (copy / "weak_config.json",)
    with warnings.catch_warnings():
        warnings.simplefilter("error", pretrained.ModifiedWeightsWarning)
        pretrained.load_named("default", check=False, directory=copy)     # as shipped
    monkeypatch.setattr(pretrained, "DEFAULT_WEIGHTS_DIR", copy)
    with pytest.warns(pretrained.ModifiedWeightsWarning,
                      match=r"^featnet_jax/weights/weak_config\.json: not the shipped file "):
        description = pretrained.load_model(weights="weak")[2]
    assert description == "weak (featnet_jax/weights), modified: not the shipped files"
    assert pretrained.load_model()[2] == pretrained.DEFAULT_WEIGHTS_NAME


def _tiny_run(workdir, seed: int = 3) -> dict:
    """A training run's checkpoint (phase full, step 5) of FeatNet(TINY) variables in
    ``workdir``; returns the variables."""
    import optax
    from flax.training import train_state

    from featnet_jax.checkpointing import PhaseCheckpointer, phase_dir

    class State(train_state.TrainState):
        batch_stats: dict

    v = _model_variables(seed)
    state = State.create(apply_fn=None, params=v["params"], tx=optax.sgd(1.0),
                         batch_stats=v["batch_stats"])
    c = PhaseCheckpointer(phase_dir(workdir, "full"), async_save=False)
    c.save(5, state, jax.random.key(0), {"phase": "full", "model_config": TINY.to_dict()})
    c.close()
    return v


def test_export_weights_refuses_to_overwrite(tmp_path):
    """export_weights writes over existing weights files only with --overwrite (issue 27: the
    help's first example replaced the shipped default); into a copy of the shipped folder it
    says they are the shipped weights, and after --overwrite that they no longer match."""
    import shutil

    from _cli import run_cli

    v = _tiny_run(tmp_path / "run")
    out = tmp_path / "mine"
    (out / "default.msgpack").parent.mkdir()
    (out / "default.msgpack").write_bytes(b"mine")
    r = run_cli("export_weights", f"--workdir={tmp_path / 'run'}", f"--out={out}")
    assert r.returncode == 2 and "Traceback" not in r.stderr, r.stderr
    assert r.stderr.strip().splitlines()[-1] == (
        f"error: {out / 'default.msgpack'}: already exists; pass --overwrite to replace it, or "
        "a new --out folder")
    assert (out / "default.msgpack").read_bytes() == b"mine"
    r = run_cli("export_weights", f"--workdir={tmp_path / 'run'}", f"--out={out}", "--overwrite")
    assert r.returncode == 0, r.stderr
    _assert_trees_equal(pretrained.load_named("default", directory=out)[0], v)
    if not pretrained.available_weights():
        return
    shipped = tmp_path / "shipped"
    shutil.copytree(pretrained.DEFAULT_WEIGHTS_DIR, shipped)
    r = run_cli("export_weights", f"--workdir={tmp_path / 'run'}", f"--out={shipped}")
    assert r.returncode == 2, r.stderr
    assert (f"{shipped / 'default.msgpack'}: already exists (weights shipped with the package); "
            "pass --overwrite") in r.stderr
    assert pretrained.modified_files("default", shipped) == ()
    r = run_cli("export_weights", f"--workdir={tmp_path / 'run'}", f"--out={shipped}",
                "--overwrite")
    assert r.returncode == 0, r.stderr
    assert f"no longer match {shipped / 'SHA256SUMS'}" in r.stdout
    assert len(pretrained.modified_files("default", shipped)) == 2


def test_export_weights_help_examples_write_to_new_folders():
    """No example of export_weights --help writes into featnet_jax/weights."""
    import re

    from _cli import run_cli

    r = run_cli("export_weights", "--help")
    assert r.returncode == 0, r.stderr
    examples = re.findall(r"--out=(\S+)", r.stdout.split("flags:")[0])
    assert examples and not any("featnet_jax" in e for e in examples), examples


def test_model_digest_names_the_network():
    """model_digest (what trust_calibration's feature cache name and the loop closure's feature
    cache record) changes with the parameters and with any config field: the same weights with
    another ball radius never reuse another's features."""
    import dataclasses

    from featnet_jax.pretrained import model_digest
    variables, config = load_default()
    digest = model_digest(variables, config)
    assert digest == model_digest(variables, config) and len(digest) == 8
    assert model_digest(variables, dataclasses.replace(config, radius=config.radius * 2)) != digest
    other = jax.tree_util.tree_map(lambda x: x * 1.001, variables)
    assert model_digest(other, config) != digest
