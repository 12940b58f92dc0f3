"""The jitted train step: overfitting a tiny synthetic triplet set, modes, losses, state."""
import jax
import ml_collections
import numpy as np
import optax
import pytest

import configs
from featnet_jax.config import FeatNetConfig
from featnet_jax.errors import UserError
from featnet_jax.optim import make_optimizer
from featnet_jax.train_config import model_config, phase_loss
from featnet_jax.training import TrainState, create_train_state, make_train_step

CFG = FeatNetConfig(num_clusters=32, nsample=16, radius=1.0)


def _structured_cloud(rng, n):
    """Points on a few random planes and boxes in a 6 m cube (walls, ground, poles)."""
    parts = []
    for _ in range(4):
        o = rng.uniform(-3, 3, 3)
        u, v = rng.normal(size=3), rng.normal(size=3)
        ab = rng.uniform(-2, 2, (n // 4, 2))
        parts.append(o + ab[:, :1] * u / np.linalg.norm(u) + ab[:, 1:] * v / np.linalg.norm(v))
    return np.concatenate(parts)[:n].astype(np.float32)


def _yaw(a):
    c, s = np.cos(a), np.sin(a)
    return np.array([[c, -s, 0], [s, c, 0], [0, 0, 1]], np.float32)


def _batch(seed=0, b=3, n=512):
    rng = np.random.default_rng(seed)
    anc = np.stack([_structured_cloud(rng, n) for _ in range(b)])
    neg = np.stack([_structured_cloud(rng, n) for _ in range(b)])
    T = np.tile(np.eye(4, dtype=np.float32), (b, 1, 1))
    pos = []
    for i in range(b):
        R = _yaw(rng.uniform(-0.3, 0.3))
        t = rng.uniform(-0.3, 0.3, 3).astype(np.float32)
        T[i, :3, :3], T[i, :3, 3] = R, t
        p = anc[i][rng.permutation(n)] + rng.normal(0, 0.02, (n, 3)).astype(np.float32)
        pos.append((p - t) @ R)  # positive frame: R^T (x - t), so T maps it back
    return {"anchor": anc, "positive": np.stack(pos).astype(np.float32), "negative": neg,
            "T_pos_to_anchor": T, "has_pose": np.ones(b, bool)}


def _run(mode, loss, steps, cfg=CFG, lr=3e-3):
    state = create_train_state(jax.random.PRNGKey(0), cfg, optax.adam(lr))
    step = make_train_step(cfg, mode, loss)
    batch = _batch()
    losses = []
    for i in range(steps):
        state, m = step(state, batch, jax.random.PRNGKey(100 + i))
        losses.append(float(m["loss"]))
        assert all(np.isfinite(float(v)) for v in m.values()), m
    return state, m, losses


def test_full_weak_overfits():
    cfg = CFG.replace(margin=1.0)  # a margin the random network does not satisfy
    state, m, losses = _run("full", "weak", 25, cfg)
    assert isinstance(state, TrainState) and int(state.step) == 25
    assert losses[0] > 0
    assert np.mean(losses[-5:]) < 0.6 * np.mean(losses[:3]), losses
    for k in ("d_pos", "d_neg", "satisfied", "attention_mean", "attention_std",
              "attention_max", "grad_norm"):
        assert k in m


def test_pretrain_keeps_detector_and_updates_descriptor_stats():
    state0 = create_train_state(jax.random.PRNGKey(0), CFG, optax.adam(1e-3))
    det0 = jax.tree_util.tree_map(np.asarray, state0.params["detector"])
    bs0 = jax.tree_util.tree_map(np.asarray, state0.batch_stats)
    state, m, losses = _run("pretrain", "weak", 2)
    same = jax.tree_util.tree_map(lambda a, b: np.array_equal(a, np.asarray(b)), det0,
                                  state.params["detector"])
    assert all(jax.tree_util.tree_leaves(same))
    assert "attention_mean" not in m
    moved = jax.tree_util.tree_map(lambda a, b: not np.allclose(a, np.asarray(b)),
                                   bs0["descriptor"], state.batch_stats["descriptor"])
    assert all(jax.tree_util.tree_leaves(moved))


def test_pose_loss_lowers():
    state, m, losses = _run("full", "weak+pose", 20)
    assert 0 < float(m["pose_valid"]) <= 1
    assert np.mean(losses[-4:]) < np.mean(losses[:2]), losses


def test_bad_mode():
    with pytest.raises(ValueError, match="mode"):
        make_train_step(CFG, "fast", "weak")
    with pytest.raises(ValueError, match="loss"):
        make_train_step(CFG, "full", "strong")


def test_match_detector_loss_trains_the_detector_only():
    cfg = CFG.replace(detector_loss="match", pose_weighting="attention")
    opt = ml_collections.ConfigDict({"name": "adam", "lr": 3e-3, "schedule": "constant",
                                     "trainable": "detector"})
    tx, _ = make_optimizer(opt, 10)
    state = create_train_state(jax.random.PRNGKey(0), cfg, tx)
    desc0 = jax.tree_util.tree_map(np.asarray, state.params["descriptor"])
    det0 = jax.tree_util.tree_map(np.asarray, state.params["detector"])
    desc_bs0 = jax.tree_util.tree_map(np.asarray, state.batch_stats["descriptor"])
    step = make_train_step(cfg, "full", "weak+pose", trainable="detector")
    batch = _batch()
    losses = []
    for i in range(12):
        state, m = step(state, batch, jax.random.PRNGKey(100 + i))
        assert all(np.isfinite(float(v)) for v in m.values()), m
        losses.append(float(m["match_loss"]))
    assert 0 <= float(m["match_correct"]) <= 1 and 0 < float(m["match_prob"]) < 1
    assert np.mean(losses[-3:]) < np.mean(losses[:2]), losses
    for before, after in ((desc0, state.params["descriptor"]),
                          (desc_bs0, state.batch_stats["descriptor"])):
        same = jax.tree_util.tree_map(lambda a, b: np.array_equal(a, np.asarray(b)), before,
                                      after)
        assert all(jax.tree_util.tree_leaves(same))
    moved = jax.tree_util.tree_map(lambda a, b: not np.array_equal(a, np.asarray(b)), det0,
                                   state.params["detector"])
    assert any(jax.tree_util.tree_leaves(moved))


def test_match_detector_loss_needs_poses():
    cfg = CFG.replace(detector_loss="match")
    state = create_train_state(jax.random.PRNGKey(0), cfg, optax.adam(1e-3))
    with pytest.raises(ValueError, match="pose"):
        make_train_step(cfg, "full", "weak")(state, _batch(), jax.random.PRNGKey(0))
    with pytest.raises(UserError, match="trainable"):
        make_optimizer(ml_collections.ConfigDict({"lr": 1e-3, "trainable": "head"}), 10)
    with pytest.raises(ValueError, match="pose_weighting"):
        CFG.replace(pose_weighting="top")
    with pytest.raises(ValueError, match="detector_loss"):
        CFG.replace(detector_loss="sharp")
    # from a training config: one clear UserError line each, before anything is compiled
    c = configs.get_config("synthetic")
    c.model.detector_loss = "sharp"
    with pytest.raises(UserError, match="config.model: detector_loss"):
        model_config(c)
    c.model.detector_loss, c.loss = "match", "weak"
    with pytest.raises(UserError, match="needs loss 'pose' or 'weak\\+pose'"):
        phase_loss(c, "full")
    assert phase_loss(c, "pretrain") == "weak"
