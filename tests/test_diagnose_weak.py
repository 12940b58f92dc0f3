"""experiments.diagnose_weak's data figures on a tiny layout of known geometry (tests/_layouts.py):
the clouds of one place hold exactly the same world points in randomly posed frames, and the
positions of metadata.txt are exact."""
import numpy as np
import pytest

import _layouts
from experiments import diagnose_weak as dw
from featnet_jax.datasets.oxford import OxfordDataset
from featnet_jax.sim.generate import WORLD_OFFSET


@pytest.fixture(scope="module")
def layout(tmp_path_factory):
    root = tmp_path_factory.mktemp("diagnose")
    info = _layouts.write_train_layout(root, num_places=4, clouds_per_place=3,
                                       points_per_place=300)
    return OxfordDataset(root), info


def _load(ds):
    return lambda i: np.ascontiguousarray(ds.load_train_cloud(int(i))[:, :3], np.float32)


def test_gps_statistics_of_exact_positions(layout):
    ds, info = layout
    exact = ds.train_poses[:, :3, 3]
    g = dw.gps_statistics(ds.train_positions(), exact, ds.entries, dw.world_ids(exact))
    assert g["noise_horizontal_m"]["max"] < 1e-2          # metadata.txt keeps 3 decimals
    assert g["positive_pairs"] == 4 * 3                    # 3 pairs in each of 4 places
    assert g["positive_true_over_5m"] == 0.0
    assert g["true_close_missed_share"] == 0.0
    assert g["negatives_true_under_50m"] == 0


def test_overlap_of_clouds_of_the_same_points(layout):
    ds, info = layout
    rng = np.random.default_rng(0)
    pairs = dw.sample_positive_pairs(ds.entries, ds.valid_anchors(), 8, rng)
    assert all(info["place"][a] == info["place"][p] for a, p in pairs)
    o = dw.overlap_statistics(_load(ds), pairs, ds.train_poses, crop_radius=20.0,
                              num_points=512, num_clusters=16, radius=2.0, min_points=8,
                              rng=rng)
    # the same points, exactly aligned: every anchor point has its twin in the positive
    assert o["points_within_0.5m_full"]["p50"] == pytest.approx(1.0)
    assert o["points_within_0.5m_full"]["mean"] > 0.999
    assert o["true_distance_m"]["max"] < 5.0
    assert 0.0 <= o["centres_with_true_correspondence"]["mean"] <= 1.0
    assert (o["centres_with_true_correspondence_given_anchor_dense"]["mean"] > 0.5)


def test_overlap_drops_for_a_wrong_pose(layout):
    ds, info = layout
    rng = np.random.default_rng(0)
    pairs = dw.sample_positive_pairs(ds.entries, ds.valid_anchors(), 4, rng)
    wrong = ds.train_poses.copy()
    wrong[:, :3, 3] += np.arange(len(wrong))[:, None] * np.array([3.0, 0.0, 0.0])
    o = dw.overlap_statistics(_load(ds), pairs, wrong, crop_radius=20.0, num_points=256,
                              num_clusters=8, radius=2.0, min_points=8, rng=rng)
    assert o["points_within_0.5m_full"]["mean"] < 0.5


def test_world_ids_from_positions():
    x = np.array([[0.0, 5, 0], [WORLD_OFFSET - 300, 0, 0], [2 * WORLD_OFFSET + 400, 0, 0]])
    np.testing.assert_array_equal(dw.world_ids(x), [0, 1, 2])


def test_angle_error_wraps():
    np.testing.assert_allclose(dw._angle_error_deg(np.array([0.0, 2 * np.pi - 0.1, np.pi])),
                               [0.0, np.degrees(0.1), 180.0], atol=1e-9)
