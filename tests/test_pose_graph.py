"""Pose graph (GTSAM): loop edges undo odometry drift, the robust kernel limits a wrong loop
edge, g2o files round-trip, and sigmas are rotation first."""
import gtsam
import numpy as np
import pytest

from featnet_jax.geometry import make_transform, rotation_z
from featnet_jax.loop_closure.pose_graph import (Edge, GraphResult, odometry_edges, optimise,
                                                 write_g2o)
from featnet_jax.trajectories import relative

SIDE_M = 40.0          # the square's side
STEP_M = 2.0           # scan spacing
YAW_DRIFT_DEG_PER_M = 0.1
LOOP_SIGMAS = np.array([0.005, 0.005, 0.005, 0.05, 0.05, 0.05])   # rad x3, then m x3


def square_truth() -> np.ndarray:
    """(N, 4, 4) poses around a 40 m square, anticlockwise, back to the start (N = 81)."""
    per_side = int(SIDE_M / STEP_M)
    poses, pos, yaw = [], np.zeros(3), 0.0
    for side in range(4):
        for _ in range(per_side):
            poses.append(make_transform(rotation_z(yaw), pos.copy()))
            pos = pos + STEP_M * np.array([np.cos(yaw), np.sin(yaw), 0.0])
        yaw += np.pi / 2
    poses.append(make_transform(rotation_z(yaw), pos))
    return np.stack(poses)


def drifting_odometry(truth: np.ndarray, seed: int = 0) -> np.ndarray:
    """The truth's steps with a yaw bias (0.2 deg a step) and noise, chained from pose 0."""
    rng = np.random.default_rng(seed)
    odo = [truth[0]]
    for k in range(len(truth) - 1):
        step = relative(truth, k, k + 1)
        noise = make_transform(rotation_z(np.radians(0.2 + rng.normal(0, 0.05))),
                               rng.normal(0, 0.02, 3) * [1, 1, 0.2])
        odo.append(odo[-1] @ step @ noise)
    return np.stack(odo)


def loop_edges(truth: np.ndarray) -> list[Edge]:
    """Exact loop edges between scans of the first and the last side (same places)."""
    n = len(truth)
    pairs = [(0, n - 1), (1, n - 1), (2, n - 2), (0, n - 2), (n - 3, 1)]
    return [Edge(i, j, relative(truth, i, j), LOOP_SIGMAS, "loop") for i, j in pairs]


def max_error(poses: np.ndarray, truth: np.ndarray) -> float:
    return float(np.linalg.norm(poses[:, :3, 3] - truth[:, :3, 3], axis=1).max())


@pytest.fixture(scope="module")
def square():
    truth = square_truth()
    odo = drifting_odometry(truth)
    # rotation sigmas 0.1 deg/m: 0.2 deg a 2 m step, of the order of the drift's steps
    return truth, odo, odometry_edges(odo, yaw_drift_deg_per_m=YAW_DRIFT_DEG_PER_M)


def test_odometry_edges(square):
    _, odo, edges = square
    assert len(edges) == len(odo) - 1 and all(e.kind == "odometry" for e in edges)
    e = edges[3]
    np.testing.assert_allclose(odo[3] @ e.transform, odo[4], atol=1e-12)
    # 2 m steps: translation 2 % of 2 m = 0.04 m, rotation 0.1 deg/m * 2 m
    np.testing.assert_allclose(e.sigmas[3:], 0.04, rtol=2e-2)
    np.testing.assert_allclose(e.sigmas[:3], np.radians(0.2), rtol=2e-2)
    tight = odometry_edges(odo, floor_sigmas=[1e-6] * 6)[3]
    np.testing.assert_allclose(tight.sigmas[:3], np.radians(0.02 * 2.0), rtol=2e-2)
    still = odometry_edges(np.stack([np.eye(4), np.eye(4)]), floor_sigmas=[1, 2, 3, 4, 5, 6])
    np.testing.assert_array_equal(still[0].sigmas, [1, 2, 3, 4, 5, 6])


def test_loop_edges_remove_drift(square):
    truth, odo, edges = square
    before = max_error(odo, truth)
    res = optimise(odo, edges + loop_edges(truth))
    assert isinstance(res, GraphResult)
    after = max_error(res.poses, truth)
    assert before > 3.0                      # the drift is real
    assert after < before / 3, (before, after)
    assert res.iterations >= 1 and (res.loop_residual < 3).all()
    np.testing.assert_allclose(res.poses[0], odo[0], atol=1e-5)     # the prior holds pose 0
    assert len(res.loop_index) == 5 and (res.loop_weight > 0.2).all()
    assert res.loop_index.tolist() == list(range(len(edges), len(edges) + 5))


def test_cauchy_needs_its_huber_warm_start(square):
    """From a trajectory drifted by hundreds of loop sigmas, Cauchy alone keeps the drift (its
    weight is ~0 at the initial residuals); the Huber pass first closes the loop."""
    truth, odo, edges = square
    alone = optimise(odo, edges + loop_edges(truth), huber_warm_start=False)
    assert max_error(alone.poses, truth) > 0.5 * max_error(odo, truth)
    assert (alone.loop_weight < 0.01).all()            # the sign: every loop edge refused


def test_robust_kernel_limits_a_wrong_loop_edge(square):
    truth, odo, edges = square
    n = len(truth)
    wrong = relative(truth, 3, n - 4) @ make_transform(np.eye(3), [6.0, -4.0, 0.0])
    loops = loop_edges(truth) + [Edge(3, n - 4, wrong, LOOP_SIGMAS, "loop")]
    good = max_error(optimise(odo, edges + loop_edges(truth)).poses, truth)
    plain = optimise(odo, edges + loops, robust="none")
    cauchy = optimise(odo, edges + loops, robust="cauchy")
    err_plain, err_cauchy = max_error(plain.poses, truth), max_error(cauchy.poses, truth)
    assert err_plain > 3 * err_cauchy, (err_plain, err_cauchy)
    assert err_cauchy < good + 0.5
    # the kernel down-weighted the wrong edge, not the right ones
    assert cauchy.loop_weight[-1] < 0.01 < cauchy.loop_weight[:-1].min()
    assert cauchy.loop_residual[-1] > 50
    np.testing.assert_array_equal(plain.loop_weight, 1.0)
    huber = optimise(odo, edges + loops, robust="huber")
    assert max_error(huber.poses, truth) < err_plain


def test_sigmas_are_rotation_then_translation():
    """Odometry says: 1 m ahead, no turn. A loop edge says: 2 m ahead, a 10 deg turn, with a
    tight translation sigma and a loose rotation sigma. Rotation first: translation follows the
    loop edge, rotation the odometry."""
    initial = np.stack([np.eye(4), make_transform(np.eye(3), [1.0, 0, 0])])
    odo = Edge(0, 1, initial[1], np.full(6, 0.1), "odometry")
    loop = Edge(0, 1, make_transform(rotation_z(np.radians(10)), [2.0, 0, 0]),
                np.array([1e3, 1e3, 1e3, 1e-4, 1e-4, 1e-4]), "loop")
    res = optimise(initial, [odo, loop], robust="none")
    np.testing.assert_allclose(res.poses[1][:3, 3], [2.0, 0, 0], atol=1e-3)
    yaw = np.degrees(np.arctan2(res.poses[1][1, 0], res.poses[1][0, 0]))
    assert abs(yaw) < 0.1
    # and GTSAM's tangent order itself: Logmap of a pure translation is [0, 0, 0, t]
    logmap = gtsam.Pose3.Logmap(gtsam.Pose3(gtsam.Rot3(), np.array([1.0, 2.0, 3.0])))
    np.testing.assert_allclose(logmap, [0, 0, 0, 1, 2, 3])


def test_bad_edges():
    poses = np.stack([np.eye(4)] * 3)
    with pytest.raises(ValueError, match="edge 0: scans"):
        optimise(poses, [Edge(0, 3, np.eye(4), np.ones(6), "loop")])
    with pytest.raises(ValueError, match="sigmas must be 6 positive"):
        optimise(poses, [Edge(0, 1, np.eye(4), np.zeros(6), "loop")])
    with pytest.raises(ValueError, match="kind 'gps'"):
        optimise(poses, [Edge(0, 1, np.eye(4), np.ones(6), "gps")])
    with pytest.raises(ValueError, match="robust kernel 'tukey'"):
        optimise(poses, [], robust="tukey")


def test_write_g2o(tmp_path, square):
    truth, odo, edges = square
    all_edges = edges + loop_edges(truth)
    path = tmp_path / "sub" / "graph.g2o"
    write_g2o(path, odo, all_edges)
    graph, values = gtsam.readG2o(str(path), True)
    assert values.size() == len(odo)
    assert graph.size() == len(all_edges)
    # gtsam.writeG2o prints 6 significant digits
    np.testing.assert_allclose(values.atPose3(5).matrix(), odo[5], atol=1e-4)
    # information matrices come back as the sigmas, rotation first
    sig = graph.at(len(edges)).noiseModel().sigmas()
    np.testing.assert_allclose(sig, LOOP_SIGMAS, rtol=1e-4)
