"""Training input pipeline: shapes, determinism, triplet rule, augmentations, T_pos_to_anchor."""
from __future__ import annotations

import numpy as np
import pytest
from scipy.spatial import cKDTree

from _layouts import six_columns, write_bin, write_train_layout
from featnet_jax.datasets import OxfordDataset
from featnet_jax.datasets import pipeline as pl
from featnet_jax.errors import DatasetError, PointCloudError

SMALL = pl.PipelineConfig(batch_size=3, num_points=512, prefetch=2, num_threads=2)


@pytest.fixture(scope="module")
def layout(tmp_path_factory):
    root = tmp_path_factory.mktemp("train")
    info = write_train_layout(root)
    return OxfordDataset(root), info


def test_batch_contract(layout):
    ds, _ = layout
    p = pl.TripletPipeline(ds, SMALL)
    assert p.steps_per_epoch == ds.num_train // 3
    b = p.batch_at(0)
    assert set(b) == {"anchor", "positive", "negative", "T_pos_to_anchor", "has_pose"}
    for k in ("anchor", "positive", "negative"):
        assert b[k].shape == (3, 512, 3) and b[k].dtype == np.float32
    assert b["T_pos_to_anchor"].shape == (3, 4, 4) and b["T_pos_to_anchor"].dtype == np.float32
    assert b["has_pose"].dtype == bool and b["has_pose"].all()


def test_determinism_and_resume(layout):
    ds, _ = layout
    p1 = pl.TripletPipeline(ds, SMALL)
    p2 = pl.TripletPipeline(OxfordDataset(ds.root), SMALL)
    it = list(p1.iterate(0, 7))
    resumed = list(p2.iterate(4, 3))           # started at step 4, other order of work
    for a, b in zip(it[4:], resumed):
        for k in a:
            np.testing.assert_array_equal(a[k], b[k])
    for k in it[0]:
        np.testing.assert_array_equal(it[5][k], p2.batch_at(5)[k])
    other = pl.TripletPipeline(ds, SMALL.replace(seed=1)).batch_at(0)
    assert not np.array_equal(other["anchor"], it[0]["anchor"])
    assert not np.array_equal(it[1]["anchor"], it[0]["anchor"])


def test_epoch_covers_anchors_and_triplet_rule(layout):
    ds, _ = layout
    p = pl.TripletPipeline(ds, SMALL)
    for epoch in range(2):
        steps = range(epoch * p.steps_per_epoch, (epoch + 1) * p.steps_per_epoch)
        trip = np.concatenate([p.triplets_at(s) for s in steps])
        assert len(set(trip[:, 0])) == len(trip)             # each anchor once per epoch
        np.testing.assert_array_equal(trip[:, 0], p.epoch_anchors(epoch)[: len(trip)])
        for a, pos, neg in trip:
            assert pos in ds.positives(a) or pos == a      # the anchor may be its own positive
            assert neg != a and neg not in ds.non_negatives(a) and neg not in ds.positives(a)
    assert not np.array_equal(p.epoch_anchors(0), p.epoch_anchors(1))
    others = pl.TripletPipeline(ds, SMALL.replace(anchor_as_positive=False))
    trip = np.concatenate([others.triplets_at(s) for s in range(2 * others.steps_per_epoch)])
    assert all(pos in ds.positives(a) and pos != a for a, pos, _ in trip)


def test_group_balance(layout, tmp_path):
    """balance='group': each group equally likely whatever its size, its anchors uniform,
    deterministic by (seed, epoch); without train/groups.txt a clear error."""
    ds, _ = layout
    with pytest.raises(DatasetError, match="balance='group' needs train/groups.txt"):
        pl.TripletPipeline(ds, SMALL.replace(balance="group"))
    with pytest.raises(DatasetError, match="balance 'cells': choose one of none, group"):
        SMALL.replace(balance="cells")
    root = tmp_path / "grouped"
    write_train_layout(root)
    n = OxfordDataset(root).num_train
    labels = ["big"] * (n - 2) + ["small"] * 2             # one group of two clouds
    (root / "train" / "groups.txt").write_text("\n".join(labels) + "\n")
    grouped = OxfordDataset(root)
    p = pl.TripletPipeline(grouped, SMALL.replace(balance="group"))
    anchors = p.anchors
    w = pl.group_weights(grouped, anchors)
    small = np.isin(anchors, [n - 2, n - 1])
    np.testing.assert_allclose([w[small].sum(), w[~small].sum()], [0.5, 0.5])
    np.testing.assert_allclose(w[~small], w[~small][0])        # uniform within a group
    drawn = np.concatenate([p.epoch_anchors(e) for e in range(400)])
    share = np.isin(drawn, [n - 2, n - 1]).mean()
    assert abs(share - 0.5) < 0.03, share                        # plain order: 2 / n
    np.testing.assert_array_equal(p.epoch_anchors(3),
                                  pl.TripletPipeline(OxfordDataset(root), p.config).epoch_anchors(3))
    (root / "train" / "groups.txt").write_text("big\n")
    with pytest.raises(DatasetError, match=rf"groups.txt: 1 labels .* for the {n} clouds"):
        OxfordDataset(root).train_groups


def test_anchor_as_own_positive(layout):
    """With the original's rule some triplets pair a cloud with itself; both copies are
    downsampled and augmented independently, and T_pos_to_anchor still maps one onto the other."""
    ds, _ = layout
    p = pl.TripletPipeline(ds, SMALL.replace(jitter=False, rotate_1d=True))
    steps = [s for s in range(4 * p.steps_per_epoch)
             if (lambda t: (t[:, 0] == t[:, 1]).any())(p.triplets_at(s))]
    assert steps, "no anchor was drawn as its own positive"
    b = p.batch_at(steps[0])
    i = int(np.flatnonzero(p.triplets_at(steps[0])[:, 0] == p.triplets_at(steps[0])[:, 1])[0])
    assert not np.allclose(b["anchor"][i], b["positive"][i], atol=1e-2)
    assert _world_match(b) < 1e-3


def _world_match(b, key_pos="positive", key_anc="anchor"):
    """Largest distance from each T-mapped positive point to its nearest anchor point."""
    out = []
    for i in range(len(b["anchor"])):
        T = b["T_pos_to_anchor"][i].astype(np.float64)
        q = b[key_pos][i] @ T[:3, :3].T + T[:3, 3]
        out.append(cKDTree(b[key_anc][i]).query(q)[0].max())
    return max(out)


@pytest.mark.parametrize("order", pl.AUGMENT_ORDERS)
def test_T_pos_to_anchor_maps_positive_onto_anchor(layout, order):
    """Anchor and positive clouds hold the same world points (a 300-point place, so with 512
    points every point is kept): mapped by T, each positive point lands on an anchor point."""
    ds, _ = layout
    cfg = SMALL.replace(jitter=False, rotate_1d=True, augment_order=order)
    p = pl.TripletPipeline(ds, cfg)
    for step in range(3):
        b = p.batch_at(step)
        assert _world_match(b) < 1e-3
        eye = dict(b, T_pos_to_anchor=np.tile(np.eye(4, dtype=np.float32), (3, 1, 1)))
        assert _world_match(eye) > 0.5       # the test can fail: identity is wrong
    # with jitter, points move by at most clip * sqrt(3) each
    b = pl.TripletPipeline(ds, SMALL.replace(rotate_1d=True, augment_order=order)).batch_at(0)
    assert _world_match(b) < 2 * 0.05 * np.sqrt(3) + 1e-3


def test_no_poses_gives_identity(tmp_path):
    write_train_layout(tmp_path, with_poses=False)
    b = pl.TripletPipeline(OxfordDataset(tmp_path), SMALL).batch_at(0)
    assert not b["has_pose"].any()
    np.testing.assert_array_equal(b["T_pos_to_anchor"], np.tile(np.eye(4), (3, 1, 1)))


def test_crop_and_downsample():
    rng = np.random.default_rng(0)
    pts = rng.uniform(-30, 30, (1000, 3)).astype(np.float32)
    c = pl.crop(pts, 20.0)
    ref = pts[np.linalg.norm(pts, axis=1) <= 20.0]
    np.testing.assert_array_equal(c, ref)
    d = pl.random_downsample(c, 64, rng)
    assert d.shape == (64, 3) and len(np.unique(d, axis=0)) == 64
    up = pl.random_downsample(c[:10], 64, rng)
    assert up.shape == (64, 3)
    assert {tuple(r) for r in up} == {tuple(r) for r in c[:10]}   # all kept, rest duplicates


def test_augmentations_properties():
    rng = np.random.default_rng(0)
    pts = rng.normal(size=(5000, 3)).astype(np.float32)
    j = pl.jitter(pts, rng, 0.01, 0.05) - pts
    assert np.abs(j).max() <= 0.05 + 1e-6 and 0.008 < j.std() < 0.012
    S = np.stack([pl.random_shift(rng, 0.1)[:3, 3] for _ in range(500)])
    assert np.abs(S).max() <= 0.1 and S.min() < -0.09 and S.max() > 0.09
    for _ in range(50):
        R = pl.random_small_rotation(rng, 0.06, 0.18)[:3, :3]
        np.testing.assert_allclose(R @ R.T, np.eye(3), atol=1e-12)
        assert np.degrees(np.arccos((np.trace(R) - 1) / 2)) < np.degrees(0.18 * np.sqrt(3)) + 1e-6
        Z = pl.random_rotate_1d(rng)
        np.testing.assert_allclose(Z[2], [0, 0, 1, 0])
    for order in pl.AUGMENT_ORDERS:
        cfg = pl.PipelineConfig(jitter=False, augment_order=order)
        out, A = pl.augment(pts, rng, cfg)
        np.testing.assert_allclose(out, pts @ A[:3, :3].T + A[:3, 3], atol=1e-5)
        out, A = pl.augment(pts, rng, cfg.replace(shift=False, small_rotation=False))
        np.testing.assert_array_equal(A, np.eye(4))
        np.testing.assert_array_equal(out, pts)
    with pytest.raises(DatasetError, match="augment_order 'nope'"):
        pl.PipelineConfig(augment_order="nope")


def test_augment_orders():
    """The original's order draws Rotate1D first and jitters before the small rotation and the
    shift (so the jitter is rotated with the cloud); the other order jitters last."""
    pts = np.random.default_rng(0).normal(size=(300, 3)).astype(np.float32) * 5
    cfg = pl.PipelineConfig(rotate_1d=True)
    out, A = pl.augment(pts, np.random.default_rng(1), cfg)
    rng = np.random.default_rng(1)
    Z = pl.random_rotate_1d(rng)
    n = pl.jitter(pts.astype(np.float64) @ Z[:3, :3].T, rng, 0.01, 0.05)
    S = pl.random_small_rotation(rng, 0.06, 0.18)
    t = pl.random_shift(rng, 0.1)
    np.testing.assert_allclose(A, t @ S @ Z, atol=1e-12)
    np.testing.assert_allclose(out, n @ (t @ S)[:3, :3].T + t[:3, 3], atol=1e-5)
    old, A_old = pl.augment(pts, np.random.default_rng(1),
                            cfg.replace(augment_order="rigid_then_jitter"))
    rng = np.random.default_rng(1)
    S = pl.random_small_rotation(rng, 0.06, 0.18)
    Z = pl.random_rotate_1d(rng)
    t = pl.random_shift(rng, 0.1)
    np.testing.assert_allclose(A_old, t @ Z @ S, atol=1e-12)
    assert np.abs(old - (pts @ A_old[:3, :3].T + A_old[:3, 3])).max() <= 0.05 + 1e-5


def test_errors(tmp_path, layout):
    ds, _ = layout
    with pytest.raises(DatasetError, match="only 12 training clouds .* a batch needs 20"):
        pl.TripletPipeline(ds, SMALL.replace(batch_size=20))
    root = tmp_path / "far"
    write_train_layout(root, with_poses=False)
    rng = np.random.default_rng(0)
    write_bin(root / "train" / "clouds" / "0.bin", six_columns(rng.uniform(30, 40, (50, 3)), rng))
    p = pl.TripletPipeline(OxfordDataset(root), SMALL)
    with pytest.raises(PointCloudError, match=r"clouds/0\.bin: no points within the crop radius"):
        for s in range(p.steps_per_epoch):
            p.batch_at(s)
    with pytest.raises(PointCloudError, match="no points within"):   # raised through prefetch
        list(p.iterate(0, p.steps_per_epoch))
