"""Quaternions, transforms and registration errors against independent references."""
import numpy as np
from scipy.spatial.transform import Rotation

from featnet_jax import geometry


def test_quaternion_round_trip_matches_scipy():
    rng = np.random.default_rng(0)
    for _ in range(20):
        q = rng.normal(size=4)
        q /= np.linalg.norm(q)
        R = geometry.quat_to_matrix(q)
        ref = Rotation.from_quat([q[1], q[2], q[3], q[0]]).as_matrix()  # scipy: x y z w
        np.testing.assert_allclose(R, ref, atol=1e-12)
        q2 = geometry.matrix_to_quat(R)
        np.testing.assert_allclose(q2, q if q[0] >= 0 else -q, atol=1e-9)


def test_rre_and_rte():
    rng = np.random.default_rng(1)
    for angle in [1e-4, 0.01, 1.0, 30.0, 179.0]:
        axis = rng.normal(size=3)
        axis /= np.linalg.norm(axis)
        R = Rotation.from_rotvec(np.radians(angle) * axis).as_matrix()
        T_gt = geometry.make_transform(np.eye(3), [1.0, 2.0, 3.0])
        T_est = geometry.make_transform(R, [1.0, 2.0, 5.0])
        np.testing.assert_allclose(geometry.rre_deg(T_est, T_gt), angle, rtol=1e-6, atol=1e-9)
        assert abs(geometry.rte(T_est, T_gt) - 2.0) < 1e-12


def test_transform_points_and_yaw():
    rng = np.random.default_rng(2)
    T = geometry.random_yaw_transform(rng)
    assert np.allclose(T[:3, :3] @ T[:3, :3].T, np.eye(3)) and np.allclose(T[2, :3], [0, 0, 1])
    p = rng.normal(size=(10, 3)).astype(np.float32)
    out = geometry.transform_points(T, p)
    assert out.dtype == np.float32
    np.testing.assert_allclose(out, p @ T[:3, :3].T, atol=1e-5)
