"""Geometric cluster orientation: yaw equivariance, masking, and its use in the pipeline."""
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from featnet_jax.config import FeatNetConfig
from featnet_jax.grouping import rotate_z
from featnet_jax.orientation import cluster_angles, pca_orientation


def _anisotropic_clusters(rng, m=64, ns=48):
    """Skewed, elongated clusters: a defined principal axis and third moment."""
    x = rng.gamma(2.0, 0.3, size=(m, ns)) - 0.6
    y = rng.normal(0, 0.15, size=(m, ns))
    z = rng.normal(0, 0.3, size=(m, ns))
    pts = np.stack([x, y, z], -1).astype(np.float32)
    ang = rng.uniform(-np.pi, np.pi, size=m).astype(np.float32)
    return np.asarray(rotate_z(jnp.asarray(pts), jnp.asarray(ang)[:, None])), ang


def _wrap(a):
    return np.arctan2(np.sin(a), np.cos(a))


def test_pca_orientation_is_yaw_equivariant_and_matches_numpy():
    rng = np.random.default_rng(0)
    g, _ = _anisotropic_clusters(rng)
    theta = np.asarray(pca_orientation(jnp.asarray(g)))
    # NumPy reference: eigenvector of the largest eigenvalue, signed by the third moment
    for i in range(len(g)):
        d = g[i, :, :2] - g[i, :, :2].mean(0)
        w, v = np.linalg.eigh(d.T @ d)
        ax = v[:, 1]
        if np.sum((d @ ax) ** 3) < 0:
            ax = -ax
        assert abs(_wrap(np.arctan2(ax[1], ax[0]) - theta[i])) < 1e-4
    phi = rng.uniform(-np.pi, np.pi, size=len(g)).astype(np.float32)
    g_rot = rotate_z(jnp.asarray(g), jnp.asarray(phi)[:, None])
    theta_rot = np.asarray(pca_orientation(g_rot))
    np.testing.assert_allclose(_wrap(theta_rot - theta - phi), 0.0, atol=1e-4)
    # canonicalised clusters are the same whatever the yaw
    c0 = rotate_z(jnp.asarray(g), -jnp.asarray(theta)[:, None])
    c1 = rotate_z(g_rot, -jnp.asarray(theta_rot)[:, None])
    np.testing.assert_allclose(np.asarray(c0), np.asarray(c1), atol=1e-4)


def test_counts_mask_ignores_padding_and_jit_vmap():
    rng = np.random.default_rng(1)
    g, _ = _anisotropic_clusters(rng, m=8, ns=32)
    padded = np.concatenate([g, np.repeat(g[:, :1], 16, axis=1) + 5.0], axis=1)  # junk rows
    counts = np.full(8, 32, np.int32)
    a = np.asarray(pca_orientation(jnp.asarray(g)))
    b = np.asarray(jax.jit(pca_orientation)(jnp.asarray(padded), jnp.asarray(counts)))
    np.testing.assert_allclose(_wrap(a - b), 0.0, atol=1e-5)
    c = np.asarray(jax.vmap(pca_orientation)(jnp.asarray(g)[None]))[0]
    np.testing.assert_allclose(_wrap(a - c), 0.0, atol=1e-5)


def test_cluster_angles_modes():
    g = jnp.asarray(_anisotropic_clusters(np.random.default_rng(2), m=4)[0])
    learned = jnp.arange(4, dtype=jnp.float32)
    np.testing.assert_array_equal(cluster_angles(learned, g, None, "learned"), learned)
    np.testing.assert_array_equal(cluster_angles(learned, g, None, "pca", use_rotation=False),
                                  np.zeros(4))
    np.testing.assert_allclose(cluster_angles(None, g, None, "pca"), pca_orientation(g))
    with pytest.raises(ValueError, match="orientation must be one of"):
        cluster_angles(learned, g, None, "sift")


def test_detect_and_describe_pca_is_yaw_invariant():
    """With orientation='pca', a yawed cloud gives the same descriptors at the same points."""
    from featnet_jax.inference import detect_and_describe
    from featnet_jax.model import FeatNet

    cfg = FeatNetConfig(orientation="pca", max_keypoints=64, nsample=16, chunk_size=256)
    rng = np.random.default_rng(3)
    pts = np.concatenate([rng.uniform([-10, -10, 0], [10, 10, 0.1], (600, 3)),
                          rng.uniform([-3, 2, 0], [1, 2.3, 4], (300, 3)),
                          rng.uniform([4, -6, 0], [4.3, 3, 3], (300, 3))]).astype(np.float32)
    v = FeatNet(cfg).init(jax.random.PRNGKey(0), jnp.zeros((1, 4, cfg.nsample, 3)), False)
    phi = 0.7
    R = np.array([[np.cos(phi), -np.sin(phi), 0], [np.sin(phi), np.cos(phi), 0], [0, 0, 1]],
                 np.float32)
    f0 = detect_and_describe(v, pts, config=cfg)
    f1 = detect_and_describe(v, pts @ R.T, config=cfg)
    k0 = np.asarray(f0.keypoints)[np.asarray(f0.mask)]
    k1 = np.asarray(f1.keypoints)[np.asarray(f1.mask)] @ R   # back into the first frame
    d0 = np.asarray(f0.descriptors)[np.asarray(f0.mask)]
    d1 = np.asarray(f1.descriptors)[np.asarray(f1.mask)]
    # the same keypoint (to float rounding) has the same descriptor
    dist = np.linalg.norm(k0[:, None] - k1[None], axis=-1)
    i, j = np.nonzero(dist < 1e-3)
    assert len(i) > 10
    np.testing.assert_allclose(d0[i], d1[j], atol=2e-3)
