"""``matmul_dtype="bfloat16"``: the mixed-precision product against a NumPy reference, its
gradient, jit/vmap, and the networks, inference and a train step in that mode."""
import jax
import jax.numpy as jnp
import ml_dtypes
import numpy as np
import optax
import pytest

from featnet_jax.config import FeatNetConfig
from featnet_jax.inference import detect_and_describe
from featnet_jax.layers import MIN_BF16_INPUTS, matmul
from featnet_jax.model import FeatNet
from featnet_jax.training import create_train_state, make_train_step


def _bf16(a):
    """NumPy reference of rounding to bfloat16 (round to nearest even), back in float64."""
    return np.asarray(a, np.float32).astype(ml_dtypes.bfloat16).astype(np.float64)


def _data(rows=50, c_in=32, c_out=24, seed=0):
    rng = np.random.default_rng(seed)
    return (rng.normal(size=(rows, c_in)).astype(np.float32),
            rng.normal(size=(c_in, c_out)).astype(np.float32),
            rng.normal(size=(rows, c_out)).astype(np.float32))


def test_bf16_matmul_matches_numpy_reference_and_differs_from_float32():
    x, w, _ = _data()
    got = np.asarray(jax.jit(lambda a, b: matmul(a, b, "bfloat16"))(x, w))
    ref = _bf16(x) @ _bf16(w)                      # bfloat16 operands, exact accumulation
    np.testing.assert_allclose(got, ref, rtol=1e-5, atol=1e-4)
    assert got.dtype == np.float32
    # it really is rounded: the float32 product differs by far more than float32 rounding
    f32 = x.astype(np.float64) @ w
    assert np.abs(got - f32).max() > 1e-3 > np.abs(np.asarray(matmul(x, w)) - f32).max()


def test_bf16_matmul_gradient_matches_numpy_reference():
    x, w, g = _data(seed=1)
    dx, dw = jax.jit(jax.vjp(lambda a, b: matmul(a, b, "bfloat16"), x, w)[1])(g)
    np.testing.assert_allclose(dx, _bf16(g) @ _bf16(w).T, rtol=1e-5, atol=1e-4)
    np.testing.assert_allclose(dw, _bf16(x).T @ _bf16(g), rtol=1e-5, atol=1e-4)
    # and close to the float32 gradient (bfloat16 rounding only)
    gx32 = g @ w.T
    assert np.abs(np.asarray(dx) - gx32).max() < 0.05 * np.abs(gx32).max()


def test_bf16_matmul_under_vmap_and_few_inputs_stay_float32():
    x, w, _ = _data(rows=12)
    xs = np.stack([x, 2 * x, -x])
    got = jax.vmap(lambda a: matmul(a, w, "bfloat16"))(xs)
    for i in range(3):
        np.testing.assert_allclose(got[i], _bf16(xs[i]) @ _bf16(w), rtol=1e-5, atol=1e-4)
    xyz = np.random.default_rng(2).normal(size=(9, 3)).astype(np.float32)
    assert 3 < MIN_BF16_INPUTS
    np.testing.assert_array_equal(matmul(xyz, w[:3], "bfloat16"), matmul(xyz, w[:3]))
    with pytest.raises(ValueError, match="float16"):
        matmul(x, w, "float16")


def test_config_rejects_unknown_dtype():
    with pytest.raises(ValueError, match="matmul_dtype"):
        FeatNetConfig(matmul_dtype="float16")


CFG = FeatNetConfig(nsample=32)
BF = CFG.replace(matmul_dtype="bfloat16")


@pytest.fixture(scope="module")
def variables():
    x = jax.random.normal(jax.random.PRNGKey(0), (16, CFG.nsample, 3)) * 0.4
    net = FeatNet(CFG)
    v = net.init(jax.random.PRNGKey(1), x, False)
    _, upd = net.apply(v, x, True, mutable=["batch_stats"])
    return {"params": v["params"], "batch_stats": upd["batch_stats"]}


def test_networks_close_to_float32(variables):
    """Same variables, same layout; outputs within bfloat16 rounding of the float32 ones."""
    x = jax.random.normal(jax.random.PRNGKey(3), (2, 10, CFG.nsample, 3)) * 0.4
    a32, o32, d32 = FeatNet(CFG).apply(variables, x, False)
    abf, obf, dbf = FeatNet(BF).apply(variables, x, False)
    assert jax.tree.structure(FeatNet(BF).init(jax.random.PRNGKey(1), x, False)) == \
        jax.tree.structure(variables)
    np.testing.assert_allclose(abf, a32, rtol=0.05, atol=0.02)
    assert np.abs(np.angle(np.exp(1j * (np.asarray(obf) - np.asarray(o32))))).max() < 0.1
    assert np.sum(np.asarray(dbf) * np.asarray(d32), axis=-1).min() > 0.99   # cosine
    assert not np.array_equal(np.asarray(d32), np.asarray(dbf))              # really bf16


def test_detect_and_describe_bf16_keeps_the_keypoints(variables):
    rng = np.random.default_rng(5)
    p = rng.uniform(-4, 4, (600, 3)).astype(np.float32)
    f32 = detect_and_describe(variables, p, config=CFG)
    fbf = detect_and_describe(variables, p, config=BF)
    assert int(fbf.num_valid) > 0
    np.testing.assert_allclose(jnp.linalg.norm(fbf.descriptors[fbf.mask], axis=-1), 1.0,
                               atol=1e-5)
    k32 = {tuple(k) for k in np.asarray(f32.keypoints[f32.mask])}
    kbf = {tuple(k) for k in np.asarray(fbf.keypoints[fbf.mask])}
    assert len(k32 & kbf) >= 0.8 * len(k32), (len(k32 & kbf), len(k32))


def test_train_step_bf16_runs_and_tracks_float32():
    from test_training import _batch   # the tiny structured triplet set

    cfg = FeatNetConfig(num_clusters=32, nsample=16, radius=1.0, margin=1.0)
    batch = _batch()
    out = {}
    for dt in ("float32", "bfloat16"):
        c = cfg.replace(matmul_dtype=dt)
        state = create_train_state(jax.random.PRNGKey(0), c, optax.adam(3e-3))
        step = make_train_step(c, "full", "weak")
        losses = []
        for i in range(8):
            state, m = step(state, batch, jax.random.PRNGKey(100 + i))
            losses.append(float(m["loss"]))
        out[dt] = losses
        assert np.isfinite(losses).all()
        jax.tree.map(lambda a: np.testing.assert_array_equal(np.isfinite(a), True), state.params)
    # the first step's loss is the same function up to rounding
    assert abs(out["bfloat16"][0] - out["float32"][0]) < 0.05 * out["float32"][0]
    assert np.mean(out["bfloat16"][-3:]) < np.mean(out["bfloat16"][:2])


def test_inference_config_sets_the_dtype_and_keeps_the_rest():
    from featnet_jax.errors import UserError
    from featnet_jax.config import inference_config

    base = FeatNetConfig(nms_radius=0.3)
    c = inference_config(base, matmul_dtype="bfloat16")
    assert c.matmul_dtype == "bfloat16" and c.nms_radius == 0.3
    assert inference_config(base).matmul_dtype == "float32"       # None keeps the config's
    with pytest.raises(UserError, match="max_keypoints"):
        inference_config(base, max_keypoints=1, matmul_dtype="bfloat16")
    with pytest.raises(UserError, match="matmul_dtype must be one of"):
        inference_config(base, matmul_dtype="float16")
