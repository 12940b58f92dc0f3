"""The training loop: exact resume after a simulated kill, NaN stop, phase-2 initialisation,
validation, logs and the command line (tiny config on a tiny generated layout)."""
import json
import subprocess
import sys
import types
from pathlib import Path

import jax
import numpy as np
import pytest

import configs
from experiments.train import apply_override
from featnet_jax import optim, train_config, train_loop, warm_start
from featnet_jax.checkpointing import PhaseCheckpointer, phase_dir, restore_variables
from featnet_jax.errors import UserError

sys.path.insert(0, str(Path(__file__).parent))
import _layouts  # noqa: E402

ROOT = Path(__file__).resolve().parents[1]


@pytest.fixture(scope="module")
def data_dir(tmp_path_factory):
    root = tmp_path_factory.mktemp("layout")
    _layouts.write_train_layout(root, num_places=6, clouds_per_place=2, points_per_place=300)
    _layouts.write_clusters_layout(root, num_pairs=8, points=60)
    return root


def _config(data_dir, **overrides):
    c = configs.get_config("tiny")
    c.data_dir = str(data_dir)
    c.pretrain_steps, c.full_steps = 2, 4
    c.checkpoint_every_steps, c.eval_every_steps = 2, 2
    for k, v in overrides.items():
        apply_override(c, f"{k}={v!r}")
    return c


def _leaves(tree):
    return [np.asarray(x) for x in jax.tree_util.tree_leaves(tree)]


def _metrics(workdir):
    return [json.loads(line) for line in (Path(workdir) / "metrics.jsonl").read_text().splitlines()]


@pytest.mark.slow
def test_resume_after_kill_matches_uninterrupted(data_dir, tmp_path):
    cfg = _config(data_dir)
    a = train_loop.train_and_evaluate(cfg, tmp_path / "a", progress=False)
    assert a["phases"]["pretrain"]["final_step"] == 2 and a["phases"]["full"]["final_step"] == 4
    # "killed" after global step 5 (full step 3): the last checkpoint is full step 2
    b = train_loop.train_and_evaluate(cfg, tmp_path / "b", stop_at_step=5, save_at_stop=False,
                                      progress=False)
    assert b["phases"]["full"]["final_step"] == 3
    assert PhaseCheckpointer(phase_dir(tmp_path / "b", "full")).latest_step() == 2
    b = train_loop.train_and_evaluate(cfg, tmp_path / "b", progress=False)   # restart
    assert b["phases"]["full"]["start_step"] == 2 and b["phases"]["full"]["final_step"] == 4
    va, ca = restore_variables(tmp_path / "a", which="latest")
    vb, cb = restore_variables(tmp_path / "b", which="latest")
    assert ca == cb == train_config.model_config(cfg)
    for x, y in zip(_leaves(va), _leaves(vb)):
        np.testing.assert_allclose(y, x, rtol=1e-6, atol=1e-7)
    # optimiser state too: the resumed run's final state equals the uninterrupted one's
    for x, y in zip(_leaves(a["phases"]["full"]["state"].opt_state),
                    _leaves(b["phases"]["full"]["state"].opt_state)):
        np.testing.assert_allclose(y, x, rtol=1e-6, atol=1e-7)
    # logs: each global step once, same losses as the uninterrupted run, FPR@95 logged
    ma, mb = _metrics(tmp_path / "a"), _metrics(tmp_path / "b")
    assert [m["global_step"] for m in mb] == [m["global_step"] for m in ma] == list(range(1, 7))
    np.testing.assert_allclose([m["loss"] for m in mb], [m["loss"] for m in ma], rtol=1e-5)
    assert all(0.0 <= m["fpr95"] <= 1.0 for m in ma if m["step"] % 2 == 0)
    for key in ("loss", "d_pos", "d_neg", "learning_rate"):
        assert key in ma[-1]
    assert "attention_mean" in ma[-1]      # full phase: the detector's attention statistics
    assert list((tmp_path / "a" / "tensorboard").glob("events.out.tfevents.*"))
    saved = json.loads((tmp_path / "a" / "config.json").read_text())
    assert saved["model"]["num_clusters"] == 16 and saved["data_dir"] == str(data_dir)


def test_plan_packing_from_the_first_batches(data_dir):
    """Tiers of 8 and 4 slots for the tiny layout (its clusters hold ~4 of 8 points), planned
    from the phase's first batches and the step keys (the same on every resume), holding those
    batches; none when off, on several devices, or with one tier (the tiny config's step 8).
    The packed step itself: tests/test_packing.py."""
    from featnet_jax.datasets import get_dataset
    from featnet_jax.packing import pack_clusters
    from featnet_jax.sharding import make_mesh
    from featnet_jax.training import batch_clusters
    cfg = _config(data_dir, **{"packing.step": 4})
    model = train_config.model_config(cfg)
    pipeline = train_loop.make_pipeline(cfg, get_dataset(cfg.dataset, cfg.data_dir), "full")
    rng = jax.random.key(0)
    mesh = make_mesh(jax.devices()[:1])
    tiers = train_loop.plan_packing(cfg, pipeline, model, "weak+pose", rng, mesh)
    assert tiers and [c for c, _ in tiers] == [8, 4], tiers
    assert tiers == train_loop.plan_packing(cfg, pipeline, model, "weak+pose", rng, mesh)
    for i in range(int(cfg.packing.calibration_batches)):
        cl = batch_clusters(pipeline.batch_at(i), jax.random.fold_in(rng, i), model, True)
        assert bool(pack_clusters(cl["grouped"].reshape(-1, 8, 3), cl["counts"].ravel(),
                                  tiers)[2])
    off = _config(data_dir, **{"packing.enabled": False, "packing.step": 4})
    assert train_loop.plan_packing(off, pipeline, model, "weak", rng, mesh) is None
    one_tier = _config(data_dir)
    assert train_loop.plan_packing(one_tier, pipeline, model, "weak", rng, mesh) is None
    two_devices = types.SimpleNamespace(size=2)   # only the mesh size is read
    assert train_loop.plan_packing(cfg, pipeline, model, "weak", rng, two_devices) is None
    bad = _config(data_dir, **{"packing.step": 0})
    with pytest.raises(UserError, match="config.packing: plan_tiers: step must be"):
        train_loop.plan_packing(bad, pipeline, model, "weak", rng, mesh)


def test_full_phase_starts_from_pretrained_descriptor(data_dir, tmp_path):
    cfg = _config(data_dir, pretrain_steps=2)
    train_loop.train_and_evaluate(cfg, tmp_path, phase="pretrain", progress=False)
    pre, _ = restore_variables(tmp_path, which="latest")
    tx, _ = optim.make_optimizer(cfg.optimizer, 4)
    mcfg = train_config.model_config(cfg)
    key, _ = jax.random.split(jax.random.fold_in(jax.random.key(cfg.seed), 1))  # the loop's
    fresh = train_loop._initial_state(mcfg, key, tx, cfg.num_points)
    fresh_det = _leaves(fresh.params["detector"])
    state = warm_start.init_from_run(phase_dir(tmp_path, "pretrain"), fresh)
    for x, y in zip(_leaves(state.params["descriptor"]), _leaves(pre["params"]["descriptor"])):
        np.testing.assert_array_equal(x, y)
    for x, y in zip(_leaves(state.batch_stats["descriptor"]),
                    _leaves(pre["batch_stats"]["descriptor"])):
        np.testing.assert_array_equal(x, y)
    for x, y in zip(_leaves(state.params["detector"]), fresh_det):   # detector: fresh
        np.testing.assert_array_equal(x, y)
    assert any(not np.array_equal(x, y) for x, y in
               zip(_leaves(state.params["descriptor"]), _leaves(fresh.params["descriptor"])))


def test_init_from_a_weights_file_takes_the_whole_network(tmp_path):
    """``init_from`` may name a shipped ``.msgpack`` (configs/mixture.py starts from one)."""
    from featnet_jax import pretrained

    weights = pretrained.DEFAULT_WEIGHTS_DIR / pretrained.WEIGHTS_FILE
    shipped, mcfg = pretrained.load_variables(weights)
    tx, _ = optim.make_optimizer(_config(tmp_path).optimizer, 4)
    fresh = train_loop._initial_state(mcfg, jax.random.key(0), tx, 256)
    for source in (weights, weights.parent):     # the file, and its folder
        state = warm_start.init_from_run(source, fresh, parts="all")
        for x, y in zip(_leaves(state.params), _leaves(shipped["params"])):
            np.testing.assert_array_equal(x, y)
        for x, y in zip(_leaves(state.batch_stats), _leaves(shipped["batch_stats"])):
            np.testing.assert_array_equal(x, y)
    assert any(not np.array_equal(x, y) for x, y in
               zip(_leaves(fresh.params), _leaves(shipped["params"])))


def test_nan_stops_and_keeps_last_good_checkpoint(data_dir, tmp_path, monkeypatch):
    cfg = _config(data_dir, pretrain_steps=4)
    real = train_loop._train_step_fn

    def poisoned(cfg_, mode, loss, trainable="all", tiers=None):
        step = real(cfg_, mode, loss, trainable, tiers)

        def run(state, batch, key):
            bad = int(state.step) == 2          # the 3rd step
            new, metrics = step(state, batch, key)
            if bad:
                metrics = dict(metrics, loss=np.float32(np.nan))
            return new, metrics
        return run

    monkeypatch.setattr(train_loop, "_train_step_fn", poisoned)
    with pytest.raises(train_loop.TrainingDivergedError, match="step 3.*last good checkpoint is step 2"):
        train_loop.train_and_evaluate(cfg, tmp_path, phase="pretrain", progress=False)
    ckpt = PhaseCheckpointer(phase_dir(tmp_path, "pretrain"))
    assert ckpt.all_steps() == [2]


def test_schedules_and_phase_lengths():
    c = configs.get_config("oxford")
    assert (c.batch_size, c.num_points, c.model.num_clusters, c.model.nsample) == (6, 4096, 512, 64)
    assert c.optimizer.lr == 1e-5 and c.loss == "weak"
    assert train_config.phase_steps(c, "pretrain", steps_per_epoch=100) == 200   # 2 epochs
    c.pretrain_steps = 7
    assert train_config.phase_steps(c, "pretrain", steps_per_epoch=100) == 7
    o = configs.get_config("synthetic").optimizer
    s = optim.make_schedule(o, 1000)
    assert float(s(0)) == pytest.approx(o.lr / o.warmup_steps, rel=1e-4)
    assert float(s(o.warmup_steps)) == pytest.approx(o.lr, rel=1e-4)
    assert float(s(1000)) == pytest.approx(o.lr * o.final_lr_fraction, rel=1e-4)
    o.schedule, o.warmup_steps, o.decay_every, o.decay_rate = "step", 0, 10, 0.5
    s = optim.make_schedule(o, 1000)
    assert float(s(9)) == pytest.approx(o.lr, rel=1e-4)
    assert float(s(25)) == pytest.approx(o.lr / 4, rel=1e-4)


def test_configs_and_overrides():
    for name in configs.CONFIGS:
        c = configs.get_config(name)
        assert train_config.model_config(c).num_clusters == c.model.num_clusters
        assert "python -m experiments.train" in sys.modules[configs.CONFIGS[name]].__doc__
    c = configs.get_config("tiny")
    apply_override(c, "optimizer.lr=1e-4")
    apply_override(c, "full_steps=9")
    apply_override(c, "model.nsample=4")
    apply_override(c, "loss=weak")
    assert (c.optimizer.lr, c.full_steps, c.model.nsample, c.loss) == (1e-4, 9, 4, "weak")
    with pytest.raises(UserError, match="no config field"):
        apply_override(c, "optimizer.lrr=1")
    with pytest.raises(UserError, match="is a int"):
        apply_override(c, "full_steps=abc")
    with pytest.raises(UserError, match="unknown dataset config"):
        configs.get_config("nope")
    c.loss = "bogus"
    with pytest.raises(UserError, match="unknown loss"):
        train_config.phase_loss(c, "full")


def test_cli_errors(tmp_path):
    proc = subprocess.run([sys.executable, "-m", "experiments.train", "--dataset=tiny",
                           f"--data_dir={tmp_path / 'missing'}", f"--workdir={tmp_path / 'w'}"],
                          cwd=ROOT, capture_output=True, text=True, timeout=300)
    assert proc.returncode == 2
    assert "missing" in proc.stderr and "Traceback" not in proc.stderr
