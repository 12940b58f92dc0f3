"""Trajectory metrics (evo APE / RPE), edge errors, and the trajectory plot."""
import numpy as np
import pytest

from featnet_jax.geometry import make_transform, quat_to_matrix, rotation_z
from featnet_jax.loop_closure.metrics import edge_error, plot_trajectories, trajectory_errors

N = 60


def curve() -> np.ndarray:
    """(N, 4, 4) poses along a gentle climbing arc (~1 m steps), heading along the travel."""
    s = np.arange(N, dtype=float)
    a = s / 80.0                                  # radius 80 m: 0.75 rad over 60 m
    pos = np.c_[80 * np.sin(a), 80 * (1 - np.cos(a)), 0.02 * s]
    return np.stack([make_transform(rotation_z(ak), p) for ak, p in zip(a, pos)])


STAMPS = 0.1 * np.arange(N)


def test_identical_trajectories():
    ref = curve()
    for align in (False, True):
        e = trajectory_errors(ref, ref, STAMPS, align=align)
        for key in ("ape_rmse_m", "ape_mean_m", "ape_median_m", "ape_max_m", "rpe_trans_rmse_m",
                    "rpe_rot_rmse_deg"):
            assert e[key] == pytest.approx(0.0, abs=1e-9), key
        assert e["aligned"] is align and e["rpe_pairs"] >= 4


def test_constant_offset():
    ref = curve()
    est = ref.copy()
    est[:, :3, 3] += [3.0, -4.0, 0.0]                 # 5 m everywhere
    raw = trajectory_errors(est, ref, STAMPS, align=False)
    for key in ("ape_rmse_m", "ape_mean_m", "ape_median_m", "ape_max_m"):
        assert raw[key] == pytest.approx(5.0, abs=1e-9)
    assert raw["rpe_trans_rmse_m"] == pytest.approx(0.0, abs=1e-9)   # RPE ignores the offset
    aligned = trajectory_errors(est, ref, STAMPS, align=True)
    assert aligned["ape_max_m"] < 1e-6


def test_rpe_scale_error():
    """5 % too long everywhere: every 10 m of path carries a 0.5 m relative error."""
    ref = curve()
    est = ref.copy()
    est[:, :3, 3] *= 1.05
    e = trajectory_errors(est, ref, STAMPS, align=False, rpe_delta_m=10.0)
    assert e["rpe_trans_rmse_m"] == pytest.approx(0.05 * 10.0, rel=0.1)
    assert e["rpe_rot_rmse_deg"] == pytest.approx(0.0, abs=1e-9)
    e20 = trajectory_errors(est, ref, STAMPS, align=False, rpe_delta_m=20.0)
    assert e20["rpe_trans_rmse_m"] == pytest.approx(2 * e["rpe_trans_rmse_m"], rel=0.1)
    short = trajectory_errors(est, ref, STAMPS, rpe_delta_m=500.0)   # shorter than 500 m
    assert np.isnan(short["rpe_trans_rmse_m"]) and short["rpe_pairs"] == 0


def test_bad_inputs():
    ref = curve()
    with pytest.raises(ValueError, match="one to one"):
        trajectory_errors(ref[:-1], ref, STAMPS)
    line = np.tile(np.eye(4), (5, 1, 1))
    line[:, 0, 3] = np.arange(5)
    with pytest.raises(ValueError, match="alignment failed"):
        trajectory_errors(line, line, np.arange(5.0), align=True)


def test_edge_error():
    rng = np.random.default_rng(0)
    gt_i = make_transform(rotation_z(0.3), [10.0, 5.0, 1.0])
    gt_j = make_transform(rotation_z(1.1), [14.0, 9.0, 1.5])
    ref = np.linalg.inv(gt_i) @ gt_j
    assert edge_error(ref, gt_i, gt_j) == pytest.approx((0.0, 0.0), abs=1e-6)
    est = make_transform(rotation_z(np.radians(3.0)) @ ref[:3, :3], ref[:3, 3] + [0.3, -0.4, 0])
    m, deg = edge_error(est, gt_i, gt_j)
    assert m == pytest.approx(0.5) and deg == pytest.approx(3.0)
    # a plain NumPy reference on random rotations
    for _ in range(5):
        q = rng.normal(size=4)
        est = make_transform(quat_to_matrix(q), rng.normal(size=3))
        m, deg = edge_error(est, gt_i, gt_j)
        R = ref[:3, :3].T @ est[:3, :3]
        want = np.degrees(np.arccos(np.clip((np.trace(R) - 1) / 2, -1, 1)))
        assert m == pytest.approx(np.linalg.norm(est[:3, 3] - ref[:3, 3]))
        assert deg == pytest.approx(want, abs=1e-6)


def test_plot(tmp_path):
    ref = curve()
    odo = ref.copy()
    odo[:, 1, 3] += np.linspace(0, 4, N)
    path = tmp_path / "figs" / "traj.png"
    plot_trajectories(path, {"odometry": odo, "optimised": ref, "ground truth": ref},
                      loop_edges=[(0, 50), (5, 55)])
    data = path.read_bytes()
    assert len(data) > 1000 and data[:8] == b"\x89PNG\r\n\x1a\n"
    plot_trajectories(tmp_path / "b.png", {"odometry": odo}, reference_key="odometry")
    assert (tmp_path / "b.png").stat().st_size > 1000
    with pytest.raises(ValueError, match="reference_key 'gt'"):
        plot_trajectories(tmp_path / "c.png", {"odometry": odo}, reference_key="gt")
    with pytest.raises(ValueError, match="loop edge outside"):
        plot_trajectories(tmp_path / "c.png", {"odometry": odo}, loop_edges=[(0, N)])
