"""Dataset readers on tiny generated layouts, including every bad-input error."""
from __future__ import annotations

import numpy as np
import pytest

from _layouts import (six_columns, write_bin, write_clusters_layout, write_oxford_layout,
                      write_test_layout)
from featnet_jax.datasets import DATASETS, GenericDataset, KittiDataset, OxfordDataset, get_dataset
from featnet_jax.datasets.base import Dataset, TrainingDataset, read_layout_bin
from featnet_jax.errors import DatasetError, PointCloudError


@pytest.fixture(scope="module")
def oxford(tmp_path_factory):
    root = tmp_path_factory.mktemp("oxford")
    return root, write_oxford_layout(root)


def test_registry():
    assert DATASETS["oxford"] is OxfordDataset and DATASETS["synthetic"] is OxfordDataset
    assert DATASETS["kitti"] is KittiDataset and DATASETS["generic"] is GenericDataset
    with pytest.raises(DatasetError, match="unknown dataset 'nope'"):
        get_dataset("nope", ".")


def test_oxford_train_labels_and_poses(oxford):
    root, info = oxford
    ds = get_dataset("synthetic", root)
    assert isinstance(ds, Dataset) and isinstance(ds, TrainingDataset)
    d = info["distances"]
    n = len(d)
    assert ds.num_train == n
    for i in range(n):
        others = np.arange(n) != i
        np.testing.assert_array_equal(ds.positives(i), np.flatnonzero((d[i] < 5) & others))
        np.testing.assert_array_equal(ds.negatives(i), np.flatnonzero(d[i] >= 50))
    np.testing.assert_allclose(ds.train_poses, info["poses"], atol=1e-8)
    np.testing.assert_allclose(ds.train_positions(), info["positions"], atol=1e-3)
    # cloud 3 is the place's world points in cloud 3's frame
    P = info["poses"][3]
    xyz = ds.load_train_cloud(3)[:, :3].astype(np.float64)
    np.testing.assert_allclose(xyz @ P[:3, :3].T + P[:3, 3], info["world"][info["place"][3]],
                               atol=1e-4)
    assert ds.load_train_cloud(3).shape[1] == 6


def test_triplet_rule(oxford):
    root, info = oxford
    ds = OxfordDataset(root)
    rng = np.random.default_rng(0)
    anchors = ds.valid_anchors()
    assert len(anchors) == ds.num_train
    seen_neg = {int(a): set() for a in anchors}
    self_pos = 0
    for _ in range(400):
        a = int(rng.choice(anchors))
        a2, p, n = ds.sample_triplet(a, rng)      # the original's rule: the anchor may be its
        assert a2 == a and (p in ds.positives(a) or p == a)     # own positive
        self_pos += p == a
        assert n != a and n not in ds.non_negatives(a) and n not in ds.positives(a)
        seen_neg[a].add(n)
        _, p, _ = ds.sample_triplet(a, rng, anchor_as_positive=False)
        assert p in ds.positives(a) and p != a
    # the anchor is drawn as often as any one of its positives: 1 / (|P| + 1) of the draws
    expected = sum(1 / (len(ds.positives(a)) + 1) for a in anchors) / len(anchors) * 400
    assert 0.5 * expected < self_pos < 1.5 * expected
    # uniform over the complement: every allowed negative gets drawn
    for a, s in seen_neg.items():
        if len(s) > 0:
            assert s <= set(ds.negatives(a).tolist())
    a = int(anchors[0])
    counts = np.bincount([ds.sample_triplet(a, rng)[2] for _ in range(2000)], minlength=ds.num_train)
    allowed = ds.negatives(a)
    assert (counts[allowed] > 0).all() and counts.sum() == counts[allowed].sum()
    assert counts[allowed].min() > 0.5 * counts[allowed].mean()


def test_clusters_and_test_pairs(oxford):
    root, info = oxford
    ds = OxfordDataset(root)
    labels = [lab for _, _, lab in ds.iter_clusters()]
    assert labels == info["cluster_labels"]
    c0, c1, _ = next(ds.iter_clusters())
    assert c0.shape[1] == 6 and c1.dtype == np.float32
    pairs = list(ds.test_pairs())
    assert [(a, b) for a, b, _ in pairs] == [(a, b) for a, b, _ in info["test_pairs"]]
    for (i1, i2, T), (_, _, T_true) in zip(pairs, info["test_pairs"]):
        np.testing.assert_allclose(T, T_true, atol=1e-6)
        x1 = ds.load_test_cloud(i1)[:, :3].astype(np.float64)
        x2 = ds.load_test_cloud(i2)[:, :3].astype(np.float64)
        np.testing.assert_allclose(x2 @ T[:3, :3].T + T[:3, 3], x1, atol=1e-4)


def test_no_poses_and_only_test_part(tmp_path):
    write_oxford_layout(tmp_path / "a", with_poses=False)
    assert OxfordDataset(tmp_path / "a").train_poses is None
    write_test_layout(tmp_path / "b")
    ds = KittiDataset(tmp_path / "b")
    assert len(list(ds.test_pairs())) == 3
    with pytest.raises(DatasetError, match=r"train: missing folder"):
        ds.num_train
    with pytest.raises(DatasetError, match=r"clusters: missing folder"):
        ds.cluster_pairs()


def test_missing_dataset_folders(tmp_path):
    with pytest.raises(DatasetError, match="dataset folder not found"):
        OxfordDataset(tmp_path / "nothing")
    with pytest.raises(DatasetError, match="none of the folders"):
        OxfordDataset(tmp_path)


# ---- bad input ---------------------------------------------------------------------------

def _train_root(tmp_path, text, n=3):
    rng = np.random.default_rng(0)
    for i in range(n):
        write_bin(tmp_path / "train" / f"{i}.bin", six_columns(rng.normal(size=(20, 3)), rng))
    (tmp_path / "train" / "train.txt").write_text(text)
    return OxfordDataset(tmp_path)


@pytest.mark.parametrize("text, pattern", [
    ("0.bin | 1 | 1 2\n1.bin | 0 2\n2.bin | 1 | 0 1\n", r"train\.txt:2: expected 'path\.bin"),
    ("0.bin | 1 | 1 2\n1.bin | 0 | 0 2\n2.bin | x | 0 1\n", r"train\.txt:3: positives must be"),
    ("0.bin | 1 | 1 7\n1.bin | 0 | 0 2\n2.bin | 1 | 0 1\n",
     r"train\.txt:1: non-negative index 7 out of range \(the file has 3 clouds"),
    ("0.bin | 1 | 1\n1.bin | -1 | 0\n2.bin | 1 | 0\n", r"train\.txt:2: positive index -1 out of"),
    (" | 1 | 1\n", r"train\.txt:1: empty cloud path"),
    ("\n\n", r"train\.txt: the training index is empty"),
])
def test_bad_train_txt(tmp_path, text, pattern):
    ds = _train_root(tmp_path, text)
    with pytest.raises(DatasetError, match=pattern):
        ds.num_train


def test_bad_train_clouds(tmp_path):
    ds = _train_root(tmp_path, "0.bin | 1 | 1\n1.bin | 0 | 0\n2.bin | 1 | 0\nmissing.bin | | \n", 3)
    with pytest.raises(PointCloudError, match=r"missing\.bin: point cloud file not found"):
        ds.load_train_cloud(3)
    (tmp_path / "train" / "1.bin").write_bytes(b"")
    with pytest.raises(PointCloudError, match=r"1\.bin: empty point cloud"):
        ds.load_train_cloud(1)
    data = (tmp_path / "train" / "2.bin").read_bytes()
    (tmp_path / "train" / "2.bin").write_bytes(data[:-8])
    with pytest.raises(PointCloudError, match=r"2\.bin: truncated or not a 6-column"):
        ds.load_train_cloud(2)
    arr = read_layout_bin(tmp_path / "train" / "0.bin")
    arr[3, 1] = np.nan
    write_bin(tmp_path / "train" / "0.bin", arr)
    with pytest.raises(PointCloudError, match=r"0\.bin: 1 of 20 points have NaN"):
        ds.load_train_cloud(0)


def test_bad_poses(tmp_path):
    ds = _train_root(tmp_path, "0.bin | 1 | 1\n1.bin | 0 | 0\n2.bin | 1 | 0\n")
    eye = " ".join(map(str, np.eye(4)[:3].ravel()))
    (tmp_path / "train" / "poses.txt").write_text(f"idx ...\n0 {eye}\n1 {eye}\n")
    with pytest.raises(DatasetError, match=r"poses\.txt: no pose for cloud 2"):
        ds.train_poses
    ds = _train_root(tmp_path, "0.bin | 1 | 1\n1.bin | 0 | 0\n2.bin | 1 | 0\n")
    (tmp_path / "train" / "poses.txt").write_text(f"idx ...\n0 {eye}\n5 {eye}\n")
    with pytest.raises(DatasetError, match=r"poses\.txt:3: index 5 out of range"):
        ds.train_poses


def _gt_root(tmp_path, rows):
    write_test_layout(tmp_path, num_pairs=1)
    header = "idx1\tidx2\tt_1\tt_2\tt_3\tq_1\tq_2\tq_3\tq_4"
    (tmp_path / "test_models" / "groundtruths.txt").write_text("\n".join([header] + rows) + "\n")
    return OxfordDataset(tmp_path)


def test_bad_groundtruths(tmp_path):
    ds = _gt_root(tmp_path, ["0\t1\t1.0\t2.0\t3.0\t1.0\t0.0\t0.0"])
    with pytest.raises(DatasetError, match=r"groundtruths\.txt:2: expected 9 columns.*got 8"):
        list(ds.test_pairs())
    ds = _gt_root(tmp_path, ["0\t1\t1\t2\t3\t1\t0\t0\t0", "0\t1\t1\t2\t3\t0.9\t0\t0\t0"])
    with pytest.raises(DatasetError, match=r"groundtruths\.txt:3: quaternion .* has norm 0\.9000"):
        list(ds.test_pairs())
    ds = _gt_root(tmp_path, ["0\t1\t1\t2\tabc\t1\t0\t0\t0"])
    with pytest.raises(DatasetError, match=r"groundtruths\.txt:2: non-numeric"):
        list(ds.test_pairs())
    # a quaternion within tolerance is accepted and normalised
    ds = _gt_root(tmp_path, ["0\t1\t1\t2\t3\t1.005\t0\t0\t0"])
    np.testing.assert_allclose(list(ds.test_pairs())[0][2][:3, :3], np.eye(3))
    (tmp_path / "test_models" / "1.bin").unlink()
    with pytest.raises(PointCloudError, match=r"test_models/1\.bin: point cloud file not found"):
        ds.load_test_cloud(1)


def test_bad_clusters(tmp_path):
    write_clusters_layout(tmp_path, num_pairs=2)
    (tmp_path / "clusters" / "filenames.txt").write_text("h\n0_0.bin 0_1.bin 1\n1_0.bin 1_1.bin\n")
    with pytest.raises(DatasetError, match=r"filenames\.txt:3: the last token .* must be its "
                                           r"label, 0 or 1, got '1_0\.bin 1_1\.bin'"):
        OxfordDataset(tmp_path).cluster_pairs()


@pytest.mark.parametrize("lines", [["1", "0", "1"],                        # the original's
                                   ["x 1", "a b c 0", "", "2_0.bin 2_1.bin 1"],
                                   ["9_0.bin 9_1.bin 1", "0_0.bin 0_1.bin 0", "p q 1"]])
def test_cluster_index_as_the_original(tmp_path, lines):
    """Only the last token of a line is read (the label); pair i's files are ``{i}_0.bin`` and
    ``{i}_1.bin`` from the line number, whatever the other tokens say (blank lines skipped)."""
    write_clusters_layout(tmp_path, num_pairs=3)
    (tmp_path / "clusters" / "filenames.txt").write_text("header line\n" + "\n".join(lines))
    pairs = OxfordDataset(tmp_path).cluster_pairs()
    assert pairs == [("0_0.bin", "0_1.bin", 1), ("1_0.bin", "1_1.bin", 0),
                     ("2_0.bin", "2_1.bin", 1)]


def test_generic(tmp_path):
    rng = np.random.default_rng(0)
    xyz = rng.normal(size=(30, 3)).astype(np.float32)
    write_bin(tmp_path / "a.bin", six_columns(xyz, rng))
    np.save(tmp_path / "b.npy", xyz)
    (tmp_path / "c.csv").write_text("x,y,z\n" + "\n".join(",".join(map(str, r)) for r in xyz))
    ds = get_dataset("generic", tmp_path)
    assert len(ds) == 3
    for i in range(3):
        np.testing.assert_allclose(ds.load(i)[:, :3], xyz, atol=1e-5)
    assert ds.load(0).shape == (30, 6)
    with pytest.raises(DatasetError, match="scan folder not found"):
        GenericDataset(tmp_path / "x")
    (tmp_path / "empty").mkdir()
    with pytest.raises(DatasetError, match="empty: no point cloud files"):
        GenericDataset(tmp_path / "empty")


def test_validation_source_is_never_a_test_set(tmp_path):
    """Which clusters validate a run (datasets/validation_source.py): the simulator's clusters/
    without the reported first pairs; none for real data unless val_dir names a folder."""
    from featnet_jax.datasets.validation_source import validation_source

    data, val = tmp_path / "data", tmp_path / "val"
    write_clusters_layout(data, num_pairs=6)
    write_clusters_layout(val, num_pairs=4)
    src = validation_source("synthetic", data, val_skip_pairs=2)
    assert [p[0] for p in src.pairs.cluster_pairs()] == [f"{i}_0.bin" for i in range(2, 6)]
    assert src.pairs.load_cluster("2_1.bin").shape[1] == 6
    assert "after its first 2" in src.description
    real = validation_source("oxford", data)
    assert real.pairs is None
    assert "Table 1 test set" in real.description and "val_dir" in real.description
    for name in ("oxford", "synthetic"):
        v = validation_source(name, data, val_dir=str(val), val_skip_pairs=2)
        assert len(v.pairs.cluster_pairs()) == 4 and v.pairs.root == val
    assert validation_source("oxford", data, val_source="data").pairs is not None
    assert validation_source("synthetic", data, val_source="none").pairs is None
    full = validation_source("synthetic", data, val_skip_pairs=6)
    assert full.pairs is None and "no pairs after the first 6" in full.description
    assert validation_source("synthetic", tmp_path / "nothing").pairs is None
    with pytest.raises(DatasetError, match=r"nothing/clusters/filenames\.txt: missing file"):
        validation_source("oxford", data, val_dir=str(tmp_path / "nothing"))
    with pytest.raises(DatasetError, match="val_source 'test'"):
        validation_source("oxford", data, val_source="test")


def test_training_configs_validation_fields():
    """The shipped configs: real data has no validation by default, the simulator's layout
    leaves its first 2,000 pairs (the reported FPR@95) out of the validation pairs."""
    import configs
    from featnet_jax.datasets.validation_source import config_validation_source

    ox = configs.get_config("oxford")
    assert (ox.val_dir, ox.val_source, ox.augment_order, ox.anchor_as_positive) == \
        ("", "auto", "original", True)
    ox.data_dir = "/nonexistent"
    assert config_validation_source(ox).pairs is None
    assert configs.get_config("synthetic").val_skip_pairs == 2000
