"""Tests of the per-sensor test sets (featnet_jax/sim/sensor_tests.py, issue 19): the files are
what the evaluation's reader takes, the ground truth aligns the two scans' static structure
(and a wrong one does not), the same seed gives the same bytes, a rerun skips finished cells,
and bad names are refused naming them. Tiny scenes, one pair per cell: seconds."""
from __future__ import annotations

import dataclasses
import json

import numpy as np
import pytest
from scipy.spatial import cKDTree

from _cli import run_cli
from featnet_jax.datasets import get_dataset
from featnet_jax.errors import DatasetError, UserError
from featnet_jax.geometry import make_transform, rotation_z
from featnet_jax.sim import sensor_tests as st
from featnet_jax.sim.completion import MARKER
from featnet_jax.sim.scenes import SCENES

#: The scenes of the cells below at test sizes (tests/test_scenes.py's sizes).
TINY = {
    "street": dataclasses.replace(SCENES["street"], route_length=80.0, margin=20.0),
    "indoor_hall": dataclasses.replace(SCENES["indoor_hall"], length=20.0, width=18.0),
    "corridor": dataclasses.replace(SCENES["corridor"], length=14.0, junctions=1),
    "parking_garage": dataclasses.replace(SCENES["parking_garage"], length=30.0, modules=1),
}
#: One cell per way of scanning: a vehicle's spinning Lidar, a tilted hand-held one, the
#: accumulated push-broom line scans.
CELLS = ("os1_128/parking_garage", "os0_128/corridor", "sick_lms151/street")
#: Median point-to-plane distance of the second cloud's overlapping points to the first under
#: the ground truth, m: range noise (2-3 cm) and 0.2 m voxel averaging, far below the
#: protocol's 1 m inlier threshold and the 2 m success threshold.
MAX_RESIDUAL = 0.1
#: A wrong ground truth (shifted this far along x and y, m, or turned this much, deg) must be
#: caught.
SHIFT, TURN_DEG = 0.5, 3.0


def _cells(names=CELLS) -> list[st.Cell]:
    by_name = {c.name: c for c in st.SENSOR_TEST_MATRIX}
    return [by_name[n] for n in names]


@pytest.fixture(scope="module")
def made(tmp_path_factory):
    out = tmp_path_factory.mktemp("sensor_tests")
    summaries = st.make_sensor_tests(out, pairs=1, seed=0, cells=_cells(), scenes=TINY,
                                     progress=False)
    return out, summaries


def residual(cloud1: np.ndarray, cloud2: np.ndarray, T: np.ndarray) -> float:
    """Median point-to-plane distance (cloud 1's normals) of cloud 2's points mapped by ``T``
    to their nearest neighbour in cloud 1, over those within 1 m of one, m; the larger of the
    medians on walls (``|n_z| < 0.7``) and on the ground and ceilings (a shift along the ground
    leaves the ground's distances alone, the walls' not)."""
    p = cloud2[:, :3].astype(np.float64) @ T[:3, :3].T + T[:3, 3]
    d, j = cKDTree(cloud1[:, :3]).query(p)
    near = d < 1.0
    assert near.mean() > st.MIN_OVERLAP / 2, "the pair barely overlaps"
    q, n = cloud1[j[near], :3], cloud1[j[near], 3:6]
    dist = np.abs(((p[near] - q) * n).sum(axis=1))
    wall = np.abs(n[:, 2]) < 0.7
    assert wall.sum() > 50 and (~wall).sum() > 50
    return float(max(np.median(dist[wall]), np.median(dist[~wall])))


def test_cells_read_by_the_evaluation_reader(made):
    out, summaries = made
    assert [s["cell"] for s in summaries] == list(CELLS)
    for name in CELLS:
        ds = get_dataset("synthetic", out / name)
        pairs = list(ds.test_pairs())
        assert [(i, j) for i, j, _ in pairs] == [(0, 1)]
        for i in (0, 1):
            c = ds.load_test_cloud(i)
            assert c.shape[1] == 6 and st.MIN_CLOUD_POINTS <= len(c) <= st.TEST_POINTS
            assert np.allclose(np.linalg.norm(c[:, 3:], axis=1), 1.0, atol=1e-4)
        record = json.loads((out / name / st.CELL_RECORD).read_text())
        assert record["pairs"][0]["overlap"] >= st.MIN_OVERLAP
        if name.endswith("parking_garage"):   # a roof-rack sensor stays under the beams
            facts = TINY["parking_garage"].build(record["pairs"][0]["layout_seed"]).facts
            beams = facts["ceiling_z"] - facts["ceiling_band"]
            assert all(s["height_m"] <= beams - st.CEILING_CLEARANCE + 1e-9
                       for s in record["pairs"][0]["scans"])
        assert (out / name / MARKER).is_file()
    assert [p.relative_to(out).as_posix() for p in st.find_cells(out)] == [
        c.name for c in st.SENSOR_TEST_MATRIX if c.name in CELLS]


def test_ground_truth_aligns_the_scans(made):
    out, _ = made
    for name in CELLS:
        ds = get_dataset("synthetic", out / name)
        (i, j, T), = ds.test_pairs()
        a, b = ds.load_test_cloud(i), ds.load_test_cloud(j)
        assert abs(np.linalg.det(T[:3, :3]) - 1) < 1e-6 and abs(T[2, 2] - 1) < 1e-6  # a yaw
        good = residual(a, b, T)
        assert good < MAX_RESIDUAL, (name, good)
        for wrong in (make_transform(np.eye(3), [SHIFT, SHIFT, 0.0]) @ T,
                      make_transform(rotation_z(np.radians(TURN_DEG)), np.zeros(3)) @ T):
            assert residual(a, b, wrong) > 2 * good, name


def test_same_seed_same_bytes_and_resume(made, tmp_path):
    out, _ = made
    cells = _cells(CELLS[:2])
    again = st.make_sensor_tests(tmp_path, pairs=1, seed=0, cells=cells, scenes=TINY,
                                 progress=False)
    for cell in cells:
        for f in ("test_models/0.bin", "test_models/1.bin", "test_models/groundtruths.txt",
                  st.CELL_RECORD):
            assert (tmp_path / cell.name / f).read_bytes() == (out / cell.name / f).read_bytes()
    assert not any(s.get("skipped") for s in again)
    other = st.make_sensor_tests(tmp_path / "seed1", pairs=1, seed=1, cells=cells[:1],
                                 scenes=TINY, progress=False)
    assert not other[0].get("skipped")
    assert ((tmp_path / "seed1" / cells[0].name / "test_models/0.bin").read_bytes()
            != (out / cells[0].name / "test_models/0.bin").read_bytes())
    # a rerun skips finished cells and redoes an unfinished one
    stamp = (tmp_path / cells[0].name / "test_models/0.bin").stat().st_mtime_ns
    (tmp_path / cells[1].name / MARKER).unlink()
    rerun = st.make_sensor_tests(tmp_path, pairs=1, seed=0, cells=cells, scenes=TINY,
                                 progress=False)
    assert [bool(s.get("skipped")) for s in rerun] == [True, False]
    assert (tmp_path / cells[0].name / "test_models/0.bin").stat().st_mtime_ns == stamp
    assert (tmp_path / cells[1].name / MARKER).is_file()
    # other settings in a finished folder are refused, naming the folder
    with pytest.raises(DatasetError, match=cells[0].name):
        st.make_sensor_tests(tmp_path, pairs=2, seed=0, cells=cells[:1], scenes=TINY,
                             progress=False)


def test_bad_names_are_refused():
    with pytest.raises(UserError, match=r"unknown sensor 'vlp61'; choose from .*vlp16"):
        st.select_cells(["vlp61"])
    with pytest.raises(UserError, match=r"unknown scene 'kitchen'; choose from .*corridor"):
        st.select_cells(None, ["kitchen"])
    with pytest.raises(UserError, match=r"no cell .* vlp16 in corridor; .*vlp16: street"):
        st.select_cells(["vlp16"], ["corridor"])
    assert {c.name for c in st.select_cells(["vlp16", "os0_128"], ["corridor", "street"])} == {
        "vlp16/street", "os0_128/corridor"}


def test_cli_names_the_bad_flag(tmp_path):
    r = run_cli("make_sensor_tests", f"--out={tmp_path}", "--sensors=vlp16,nope")
    assert r.returncode == 2
    assert "error: --sensors: unknown 'nope'; choose from vlp16, hdl32e" in r.stderr, r.stderr
    r = run_cli("make_sensor_tests", f"--out={tmp_path}", "--scenes=kitchen")
    assert r.returncode == 2 and "--scenes: unknown 'kitchen'; choose from" in r.stderr
    assert not any(tmp_path.iterdir())


def test_sim_stats_prints_one_row_per_cell(made, tmp_path):
    out, _ = made
    r = run_cli("sim_stats", f"--data_dir={out}", f"--real_dir={tmp_path / 'none'}",
                "--max_pairs=1", "--max_clouds=1")
    assert r.returncode == 0, r.stderr
    rows = [ln for ln in r.stdout.splitlines() if ln.startswith("| ") and " / " in ln]
    cols = [[c.strip() for c in ln.strip("|").split("|")] for ln in rows]
    assert [c[0] for c in cols] == [n.replace("/", " / ") for n in CELLS]
    for c in cols:   # cell, clouds, 12 statistics, overlap, pairs, ISS + FPFH success
        assert len(c) == 17 and c[1] == "1" and c[-2] == "1", c
        assert c[-3].endswith("%") and c[-1] in ("0%", "100%"), c


def test_viewpoints_are_where_the_sensor_saw_from(made):
    """``viewpoints.txt`` of single-scan cells: each cloud is one scan seen from its viewpoint
    (featnet_jax.free_space.seen_from) and not from 5 m off; the two viewpoints are as far apart
    as the record's sensors, once mapped by the ground truth; none for the push-broom cell."""
    from featnet_jax.free_space import hidden_share, seen_from
    out, _ = made
    for name in CELLS:
        path = out / name / "test_models" / st.VIEWPOINTS
        if name.startswith("sick_lms151"):
            assert not path.exists()
            continue
        rows = np.loadtxt(path, ndmin=2)
        assert rows[:, 0].tolist() == [0, 1]
        ds = get_dataset("synthetic", out / name)
        (i, j, T), = ds.test_pairs()
        for k in (0, 1):
            c = ds.load_test_cloud(k)[:, :3]
            assert seen_from(c, rows[k, 1:]), name
            assert hidden_share(c, rows[k, 1:]) < hidden_share(c, rows[k, 1:] + [5.0, 0, 0])
        record = json.loads((out / name / st.CELL_RECORD).read_text())["pairs"][0]
        moved = T[:3, :3] @ rows[j, 1:] + T[:3, 3]
        assert abs(np.linalg.norm(moved - rows[i, 1:]) - record["sensor_distance_m"]) < 1e-2
