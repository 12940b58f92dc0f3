"""experiments.evaluate (subprocess) and the protocol loop (in-process): outputs, consistency
between results.json and pairs.csv, determinism, the descriptor task and the error paths."""
from __future__ import annotations

import csv
import json
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from featnet_jax.evaluation import sensor_table as st
from featnet_jax.geometry import make_transform, matrix_to_quat, rotation_z

from _cli import CACHE, EXAMPLE, REPO, run_cli
from _street import street_pair
KEYS = {"num_pairs", "success_rate", "rte_mean", "rte_std", "rre_mean", "rre_std", "rte_mean_all",
        "rre_mean_all", "avg_iterations", "time_per_cloud_s", "precision_1m"}

@pytest.fixture(scope="module")
def layout(tmp_path_factory) -> Path:
    """A tiny test_models/ + clusters/ layout: 2 pairs of 2,048-point street clouds (ground truth
    maps idx2 into idx1) and 8 cluster pairs (half matching)."""
    root = tmp_path_factory.mktemp("tiny")
    tm = root / "test_models"
    tm.mkdir()
    rows = ["idx1\tidx2\tt_1\tt_2\tt_3\tq_1\tq_2\tq_3\tq_4"]
    rng = np.random.default_rng(0)
    for p in range(2):
        c1, c2, T = street_pair(10 + p)
        for i, c in ((2 * p, c1), (2 * p + 1, c2)):
            c = c[np.linalg.norm(c, axis=1) < 12.0][:2048]     # dense enough for ISS
            np.c_[c, np.zeros_like(c)].astype(np.float32).tofile(tm / f"{i}.bin")
        q = matrix_to_quat(T[:3, :3])
        rows.append("\t".join([str(2 * p), str(2 * p + 1)] + [f"{x:.9f}" for x in T[:3, 3]]
                              + [f"{x:.12f}" for x in q]))
    (tm / "groundtruths.txt").write_text("\n".join(rows) + "\n")
    cl = root / "clusters"
    cl.mkdir()
    names = ["header"]
    base, _, _ = street_pair(20)
    for i in range(8):
        centre = base[rng.integers(len(base))]
        a = base[np.linalg.norm(base - centre, axis=1) < 4.0] - centre
        a = a[rng.permutation(len(a))[:200]]     # small clusters: one compiled shape
        if i % 2 == 0:     # matching: the same place, resampled, rotated, noisy
            b = a[rng.uniform(size=len(a)) < 0.8] @ rotation_z(rng.uniform(0, 6.28)).T
            b = b + rng.normal(0, 0.02, b.shape)
        else:
            other = base[rng.integers(len(base))]
            b = base[np.linalg.norm(base - other, axis=1) < 4.0] - other
            b = b[rng.permutation(len(b))[:200]]
        for k, c in enumerate((a, b)):
            np.c_[c, np.zeros_like(c)].astype(np.float32).tofile(cl / f"{i}_{k}.bin")
        names.append(f"{i}_0.bin {i}_1.bin {1 - i % 2}")
    (cl / "filenames.txt").write_text("\n".join(names) + "\n")
    return root


def test_evaluate_registration_outputs(checkpoint, layout, tmp_path):
    """All five methods on 2 pairs: outputs, results.json consistent with pairs.csv; a rerun with
    a subset of the methods reproduces their rows exactly (seeded per pair and method)."""
    common = ["--dataset=synthetic", f"--data_dir={layout}", f"--checkpoint={checkpoint}",
              "--num_points=2048", "--max_keypoints=64", "--ransac_max_iterations=1000",
              "--progress=false"]
    out = tmp_path / "out"
    r = run_cli("evaluate", f"--output_dir={out}", *common)
    assert r.returncode == 0, r.stderr
    res = json.loads((out / "results.json").read_text())
    assert list(res) == ["ours", "rs_ours", "rscs_ours", "iss_ours", "iss_fpfh"]
    rows = list(csv.DictReader(open(out / "pairs.csv")))
    assert len(rows) == 2 * 5
    for m, agg in res.items():
        assert KEYS <= set(agg)
        mine = [row for row in rows if row["method"] == m]
        assert agg["num_pairs"] == len(mine) == 2
        succ = [row["success"] == "True" for row in mine]
        assert agg["success_rate"] == pytest.approx(np.mean(succ))
        assert agg["avg_iterations"] == pytest.approx(np.mean([int(x["iterations"])
                                                               for x in mine]))
        assert agg["rte_mean_all"] == pytest.approx(np.mean([float(x["rte"]) for x in mine]),
                                                    rel=1e-4)
        assert 0.0 <= agg["precision_1m"] <= 1.0
        assert all(3 <= int(x["keypoints1"]) <= 64 for x in mine)
        assert all(int(x["n_overlap"]) > 0 for x in mine)
    md = (out / "results.md").read_text()
    assert "arccos" in md and "ISS + FPFH" in md
    assert (out / "precision.png").read_bytes()[:4] == b"\x89PNG"

    out2 = tmp_path / "out2"
    r = run_cli("evaluate", f"--output_dir={out2}", "--methods=iss_fpfh,rs_ours",
                f"--compare={out}", *common)
    assert r.returncode == 0, r.stderr
    # --compare: the second run has no `ours` to set against the first's, and says so
    assert "no trial of `ours` in both runs" in r.stdout
    assert json.loads((out2 / "compare.json").read_text()) == {"other": str(out), "paired": None}
    same = st.paired_rows(rows, rows)                 # the first run's file against itself
    assert same["pairs"] == 2 and same["mcnemar"]["a_only"] == same["mcnemar"]["b_only"] == 0
    assert same["precision"]["difference"] == 0.0
    drop = ("time_per_cloud_s", "ransac_s")
    key = lambda x: (x["method"], x["pair"])  # noqa: E731
    again = sorted((dict((k, v) for k, v in x.items() if k not in drop)
                    for x in csv.DictReader(open(out2 / "pairs.csv"))), key=key)
    first = sorted((dict((k, v) for k, v in x.items() if k not in drop) for x in rows
                    if x["method"] in ("iss_fpfh", "rs_ours")), key=key)
    assert again == first


def test_augmented_ground_truth():
    """prepare_cloud + augmented_ground_truth: the warped cloud 2 lands on cloud 1."""
    from scipy.spatial import cKDTree

    from featnet_jax.evaluation import protocol

    rng = np.random.default_rng(0)
    p1 = rng.uniform(-10, 10, size=(500, 3)).astype(np.float32)
    T = make_transform(rotation_z(0.3), [1.0, 2.0, 0.0])
    p2 = (p1 - T[:3, 3]) @ T[:3, :3]               # T maps p2 into p1's frame
    q1, R1 = protocol.prepare_cloud(p1, np.random.default_rng(1), 400)
    q2, R2 = protocol.prepare_cloud(p2, np.random.default_rng(2), 500)
    assert q1.shape == (400, 3) and not np.allclose(R1, np.eye(4))
    Ta = protocol.augmented_ground_truth(T, R1, R2)
    d, _ = cKDTree(q2 @ Ta[:3, :3].T + Ta[:3, 3]).query(q1)
    assert d.max() < 1e-3


def test_evaluate_descriptors(checkpoint, layout, tmp_path):
    out = tmp_path / "desc"
    r = run_cli("evaluate", "--task=descriptors", "--dataset=synthetic", f"--data_dir={layout}",
                f"--output_dir={out}", f"--checkpoint={checkpoint}", "--methods=ours,fpfh",
                "--progress=false")
    assert r.returncode == 0, r.stderr
    res = json.loads((out / "descriptors.json").read_text())
    for m in ("ours", "fpfh"):
        assert 0.0 <= res[m]["fpr95"] <= 1.0 and res[m]["num_pairs"] == 8
        assert res[m]["num_matching"] == 4
    assert (out / "roc.png").read_bytes()[:4] == b"\x89PNG"
    assert "FPR @ 95 %" in (out / "descriptors.md").read_text()


def test_evaluate_example_pair(checkpoint, tmp_path):
    if not (EXAMPLE / "oxford_270.bin").is_file():
        pytest.skip(f"{EXAMPLE} not present (the real Oxford example pair)")
    out = tmp_path / "ex"
    r = run_cli("evaluate", "--dataset=example", f"--data_dir={EXAMPLE}", f"--output_dir={out}",
                f"--checkpoint={checkpoint}", "--trials=2", "--methods=ours,iss_fpfh",
                "--num_points=2048", "--max_keypoints=64", "--ransac_max_iterations=1000",
                "--progress=false")
    assert r.returncode == 0, r.stderr
    res = json.loads((out / "results.json").read_text())
    assert res["ours"]["num_pairs"] == 2 and res["iss_fpfh"]["num_pairs"] == 2
    # The overlap of the real pair is large: many of cloud 1's keypoints are inside it.
    rows = list(csv.DictReader(open(out / "pairs.csv")))
    assert all(int(x["n_overlap"]) > 0.3 * int(x["keypoints1"]) for x in rows)


def test_evaluate_kitti_layout(checkpoint, layout, tmp_path):
    """--dataset=kitti reads the same test_models/ layout (as prepare_kitti writes it)."""
    out = tmp_path / "k"
    r = run_cli("evaluate", "--dataset=kitti", f"--data_dir={layout}", f"--output_dir={out}",
                f"--checkpoint={checkpoint}", "--methods=iss_fpfh", "--max_pairs=1",
                "--num_points=2048", "--max_keypoints=64", "--ransac_max_iterations=1000",
                "--progress=false")
    assert r.returncode == 0, r.stderr
    assert json.loads((out / "results.json").read_text())["iss_fpfh"]["num_pairs"] == 1


ERROR_DRIVER = """
import json, sys
from absl import flags
import experiments.evaluate as E
from featnet_jax.errors import UserError
out = []
for argv in json.loads(sys.argv[1]):
    flags.FLAGS.unparse_flags()
    flags.FLAGS(["evaluate"] + argv)
    try:
        E.main(["evaluate"])
        out.append([0, ""])
    except UserError as e:
        out.append([2, str(e)])
print("RESULT " + json.dumps(out))
"""


def test_evaluate_errors(layout, tmp_path):
    """User errors are UserErrors with clear messages (all cases in one process)."""
    o = f"--output_dir={tmp_path / 'o'}"
    cases = [
        ([f"--data_dir={layout}", o, "--methods=ours,sift"], ["sift", "choose from"]),
        ([f"--data_dir={tmp_path / 'none'}", o], ["none", "not found"]),
        ([f"--data_dir={layout}", o, f"--checkpoint={tmp_path / 'none.msgpack'}"],
         ["no such checkpoint"]),
        ([f"--data_dir={layout}"], ["--output_dir"]),
        ([f"--data_dir={layout}", o, "--dataset=example"], ["oxford_270.bin", "missing"]),
        ([f"--data_dir={layout}", o, "--task=descriptors", "--methods=fpfh",
          "--dataset=kitti", "--max_pairs=0"], ["--max_pairs"]),
        ([f"--data_dir={layout}", o, f"--compare={tmp_path / 'nowhere'}"],
         ["--compare", "nowhere", "pairs.csv", "no such file"]),
    ]
    r = subprocess.run([sys.executable, "-c", ERROR_DRIVER,
                        json.dumps([["--dataset=synthetic"] + a for a, _ in cases])], cwd=REPO,
                       capture_output=True, text=True, timeout=600,
                       env=dict(os.environ, JAX_PLATFORMS="cpu", **CACHE))
    assert r.returncode == 0, r.stderr
    res = json.loads(r.stdout.split("RESULT ")[-1])
    for (args, expect), (code, msg) in zip(cases, res):
        assert code == 2, args
        for e in expect:
            assert e in msg, (args, msg)
