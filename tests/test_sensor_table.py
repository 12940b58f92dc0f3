"""The per-sensor table (featnet_jax/evaluation/sensor_table.py) against hand-made results.json
dicts with the pooled figures worked out by hand, and experiments.evaluate_sensors end to end on
two tiny generated cells (random weights, one pair each, the fast detector settings): a cell's
row is its results.json, a rerun skips the finished cells, --compare against itself says
"same", other settings are refused naming them."""
from __future__ import annotations

import dataclasses
import json

import numpy as np
import pytest

from _cli import run_cli
from featnet_jax import acceptance
from featnet_jax.config import FeatNetConfig, RansacConfig
from featnet_jax.evaluation import report
from featnet_jax.evaluation import sensor_table as st
from featnet_jax.evaluation.protocol import EvalSettings
from featnet_jax.evaluation.intervals import mcnemar, paired_bootstrap_precision, wilson_interval
from featnet_jax.sim import sensor_tests
from featnet_jax.sim.scenes import SCENES


def _res(**methods) -> dict:
    """A results.json: ``method=(num_pairs, success_rate, avg_iterations, precision_1m)``."""
    return {m: {"num_pairs": n, "success_rate": s, "avg_iterations": i, "precision_1m": p,
                "rte_mean": 0.5} for m, (n, s, i, p) in methods.items()}


#: Two sensors: vlp16 with two cells (10 and 5 pairs, the second without a precision), os0_128
#: with one (4 pairs).
CELLS = [
    st.CellResults("vlp16", "street", _res(ours=(10, 0.9, 9000.0, 0.08),
                                           iss_fpfh=(10, 0.7, 10000.0, 0.05))),
    st.CellResults("vlp16", "parking_garage", _res(ours=(5, 0.2, 10000.0, None),
                                                   iss_fpfh=(5, 0.4, 10000.0, 0.02))),
    st.CellResults("os0_128", "corridor", _res(ours=(4, 0.5, 4000.0, 0.2),
                                               iss_fpfh=(4, 0.25, 6000.0, 0.1))),
]
#: Another root: parking_garage missing; street worse, corridor the same success, better
#: precision.
OTHER = [
    st.CellResults("vlp16", "street", _res(ours=(10, 0.8, 9500.0, 0.07))),
    st.CellResults("vlp16", "parking_garage", None),
    st.CellResults("os0_128", "corridor", _res(ours=(4, 0.5, 5000.0, 0.25))),
]


def test_rows_pooled_and_mean_by_hand():
    t = st.sensor_table(CELLS, ["ours", "iss_fpfh"])
    json.dumps(t)     # JSON-ready
    assert [(c["sensor"], c["scene"], c["num_pairs"]) for c in t["cells"]] == [
        ("vlp16", "street", 10), ("vlp16", "parking_garage", 5), ("os0_128", "corridor", 4)]
    garage = t["cells"][1]["methods"]["ours"]
    assert garage == {"num_pairs": 5, "success_rate": 0.2, "avg_iterations": 10000.0,
                      "precision_1m": None, "num_success": 1,
                      "success_ci": pytest.approx(list(wilson_interval(1, 5)))}
    vlp, os0 = t["sensors"]
    assert (vlp["sensor"], vlp["cells"], vlp["num_pairs"]) == ("vlp16", 2, 15)
    ours = vlp["methods"]["ours"]
    assert ours["success_rate"] == pytest.approx((9 + 1) / 15)      # 9 of 10 and 1 of 5 pairs
    assert ours["avg_iterations"] == pytest.approx((10 * 9000 + 5 * 10000) / 15)
    assert ours["precision_1m"] == pytest.approx(0.08)              # the cell with a figure
    assert ours["num_success"] == 10
    assert ours["success_ci"] == pytest.approx(list(wilson_interval(10, 15)))
    iss = vlp["methods"]["iss_fpfh"]
    assert iss["success_rate"] == pytest.approx((7 + 2) / 15)
    assert iss["precision_1m"] == pytest.approx((10 * 0.05 + 5 * 0.02) / 15)
    assert os0["methods"]["ours"]["success_rate"] == pytest.approx(0.5)
    mean = t["mean"]
    assert (mean["cells"], mean["num_pairs"]) == (3, 19)
    assert mean["methods"]["ours"]["success_rate"] == pytest.approx((0.9 + 0.2 + 0.5) / 3)
    assert mean["methods"]["ours"]["avg_iterations"] == pytest.approx((9000 + 10000 + 4000) / 3)
    assert mean["methods"]["ours"]["precision_1m"] == pytest.approx((0.08 + 0.2) / 2)
    assert mean["methods"]["iss_fpfh"]["success_rate"] == pytest.approx((0.7 + 0.4 + 0.25) / 3)
    assert "compare" not in mean
    assert mean["methods"]["ours"]["success_ci"] is None           # an average of rates
    md = st.table_markdown(t, "T")
    assert "| vlp16 | street | 10 | 90.0 % [60-98] | 9000 | 8.0 |" in md   # Wilson, 9 of 10
    assert "| 3 | 19 | 53.3 | 7667 |" in md


def test_compare_verdicts_over_common_cells():
    t = st.sensor_table(CELLS, ["ours"], OTHER)
    street, garage, corridor = (c["compare"] for c in t["cells"])
    assert street["verdict"]["verdict"] == "better"
    assert street["verdict"]["key"] == "success_rate"
    assert street["verdict"]["difference"] == pytest.approx(0.1)
    assert garage == {"cells": 0, "mine": None, "other": None, "verdict": None, "paired": None}
    assert corridor["verdict"]["verdict"] == "worse"           # same success, lower precision
    assert corridor["verdict"]["key"] == "precision_1m"
    assert corridor["verdict"]["difference"] == pytest.approx(0.2 - 0.25)
    vlp = t["sensors"][0]["compare"]                           # street only: garage missing
    assert vlp["cells"] == 1 and vlp["mine"]["success_rate"] == pytest.approx(0.9)
    assert vlp["other"]["avg_iterations"] == pytest.approx(9500.0)
    mean = t["mean"]["compare"]                                # street and corridor
    assert mean["cells"] == 2
    assert mean["mine"]["success_rate"] == pytest.approx((0.9 + 0.5) / 2)
    assert mean["other"]["success_rate"] == pytest.approx((0.8 + 0.5) / 2)
    assert mean["verdict"]["verdict"] == "better"
    assert st.verdict(mean["mine"], mean["mine"]) == {"verdict": "same", "key": None,
                                                      "difference": 0.0}
    md = st.table_markdown(t, "T", "B", notes=["a note"])
    rows = [ln for ln in md.splitlines() if ln.startswith("| vlp16 |")]
    assert rows[0].endswith("| 80.0 % [49-94] | 9500 | 7.0 | better (+10.0 pp success) "
                            "| n/a | n/a |")                  # no pairs.csv rows: no paired test
    assert rows[1].endswith("| 20.0 % [4-62] | 10000 | n/a | n/a | n/a | n/a | n/a | n/a "
                            "| n/a |")
    assert rows[2].endswith("| better (+10.0 pp success) (1 of 2 cells) | n/a | n/a |")  # pooled
    assert "| os0_128 | corridor | 4 | 50.0 % [15-85] | 4000 | 20.0 |" in md
    assert "worse (-5.0 pp prec@1m)" in md and "B ours success %" in md and "a note" in md
    with pytest.raises(ValueError, match="os0_128/corridor"):
        st.sensor_table(CELLS, ["ours"], OTHER[:2])


def _rows(method: str, success, correct, overlap, trial: int = 0) -> list[dict]:
    """pairs.csv rows as csv.DictReader reads them (strings), pairs numbered from 0."""
    return [{"method": method, "pair": str(i), "idx1": "0", "idx2": "1", "trial": str(trial),
             "success": str(bool(s)), "correct_1m": str(c), "n_overlap": str(o)}
            for i, (s, c, o) in enumerate(zip(success, correct, overlap))]


def test_compare_paired_tests_match_pairs():
    """McNemar and the precision bootstrap of a row are those of its matched pairs: matched by
    (cell, pair, trial), other methods' rows and unmatched pairs left out, cells pooled."""
    sa = [True] * 8 + [False] * 2
    sb = [True] * 5 + [False] * 3 + [True, False]                # A only 3, B only 1
    ca, cb, ov = [8, 9, 7, 8, 9, 7, 8, 9, 2, 1], [5, 6, 4, 5, 6, 4, 5, 6, 2, 1], [20] * 10
    ours_a = _rows("ours", sa, ca, ov)
    ours_b = _rows("ours", sb, cb, ov)
    street_a = ours_a + _rows("iss_fpfh", [False] * 10, [0] * 10, ov)   # another method
    street_b = ours_b + _rows("ours", [True], [20], [20], trial=1)      # unmatched (trial 1)
    corr_a, corr_b = _rows("ours", [True, True], [3, 4], [10, 10]), _rows(
        "ours", [False, True], [1, 1], [10, 10])
    mine = [dataclasses.replace(CELLS[0], pairs=street_a), CELLS[1],
            dataclasses.replace(CELLS[2], pairs=corr_a)]
    other = [dataclasses.replace(OTHER[0], pairs=street_b), OTHER[1],
             dataclasses.replace(OTHER[2], pairs=corr_b)]
    t = st.sensor_table(mine, ["ours"], other, seed=5)
    json.dumps(t)
    street = t["cells"][0]["compare"]["paired"]
    assert (street["pairs"], street["cells"]) == (10, 1)
    ref = mcnemar(sa, sb)
    assert street["mcnemar"] == {"b_only": 1, "a_only": 3, "p_value": pytest.approx(ref.p_value)}
    d, lo, hi, p = paired_bootstrap_precision(ca, ov, cb, ov, np.random.default_rng(5))
    assert street["precision"] == pytest.approx({"difference": d, "lo": lo, "hi": hi, "p": p})
    assert d == pytest.approx((sum(ca) - sum(cb)) / 200) and lo > 0
    assert t["cells"][1]["compare"]["paired"] is None            # garage: not in the other root
    mean = t["mean"]["compare"]["paired"]                        # street + corridor pooled
    assert (mean["pairs"], mean["cells"]) == (12, 2)
    assert mean["mcnemar"]["a_only"] == 4 and mean["mcnemar"]["b_only"] == 1
    assert mean["precision"]["difference"] == pytest.approx(
        (sum(ca) + 7) / 220 - (sum(cb) + 2) / 220)
    assert t["sensors"][1]["compare"]["paired"]["pairs"] == 2
    assert st.sensor_table(mine, ["ours"], other, seed=5) == t   # seeded
    md = st.table_markdown(t, "T", "B")
    row = next(ln for ln in md.splitlines() if ln.startswith("| vlp16 | street |"))
    assert row.endswith(f"| {ref.p_value:.3f} (3 vs 1) | {100 * d:+.1f} [{100 * lo:+.1f}, "
                        f"{100 * hi:+.1f}] p {p:.3f} |")
    assert "McNemar p (ours only vs B only)" in md
    assert st.pair_records([{"method": "ours", "pair": "0", "trial": "0", "success": "True"}],
                           "ours") is None                       # an older pairs.csv layout
    with pytest.raises(ValueError, match="success"):
        st.pair_records([{**_rows("ours", [True], [1], [2])[0], "success": "maybe"}], "ours")


def test_ours_against_the_other_methods_of_the_root():
    """Each row sets ours against every other method of the root: the precision ratio of
    the row's figures and McNemar on the same pairs of its cells."""
    sa, sb = [True] * 8 + [False] * 2, [True] * 3 + [False] * 7         # ours only 5, FPFH 0
    ov = [20] * 10
    street = _rows("ours", sa, [8] * 10, ov) + _rows("iss_fpfh", sb, [4] * 10, ov)
    corr = (_rows("ours", [True, False], [3, 1], [10, 10])
            + _rows("iss_fpfh", [False, True], [1, 1], [10, 10]))
    mine = [dataclasses.replace(CELLS[0], pairs=street), CELLS[1],
            dataclasses.replace(CELLS[2], pairs=corr)]
    t = st.sensor_table(mine, ["ours", "iss_fpfh"], seed=1)
    json.dumps(t)
    cell = t["cells"][0]["against"]["iss_fpfh"]
    assert cell["precision_ratio"] == pytest.approx(0.08 / 0.05)
    ref = mcnemar(sa, sb)
    assert cell["paired"]["mcnemar"] == {"b_only": 0, "a_only": 5,
                                         "p_value": pytest.approx(ref.p_value)}
    assert t["cells"][1]["against"]["iss_fpfh"]["paired"] is None        # no pairs.csv
    assert t["cells"][1]["against"]["iss_fpfh"]["precision_ratio"] is None  # ours: no figure
    vlp = t["sensors"][0]["against"]["iss_fpfh"]
    assert vlp["precision_ratio"] == pytest.approx(
        t["sensors"][0]["methods"]["ours"]["precision_1m"]
        / t["sensors"][0]["methods"]["iss_fpfh"]["precision_1m"])
    mean = t["mean"]["against"]["iss_fpfh"]["paired"]
    assert mean["pairs"] == 12 and (mean["mcnemar"]["a_only"], mean["mcnemar"]["b_only"]) == (6, 1)
    assert "against" not in st.sensor_table(mine, ["ours"])["mean"]
    md = st.table_markdown(t, "T")
    assert "ours vs iss_fpfh: McNemar p (ours only vs iss_fpfh only)" in md
    row = next(ln for ln in md.splitlines() if ln.startswith("| vlp16 | street |"))
    assert row.endswith(f"| {ref.p_value:.3f} (5 vs 0) | 1.60x |")


def test_paired_rows_of_two_runs():
    """Two runs of one pair set (experiments.evaluate --compare): ours matched by (pair,
    trial), other methods and unmatched trials left out, the figures of McNemar and the
    bootstrap on the matched trials; None when a run has no ours."""
    sa, sb = [True] * 6 + [False] * 4, [True] * 4 + [False] * 6     # A only 2, B only 0
    ca, cb, ov = [6, 7, 5, 6, 7, 5, 1, 2, 1, 1], [5, 5, 5, 5, 4, 4, 1, 1, 1, 1], [15] * 10
    a = _rows("ours", sa, ca, ov) + _rows("iss_fpfh", [True] * 10, [15] * 10, ov)
    b = _rows("ours", sb, cb, ov) + _rows("ours", [True], [15], [15], trial=7)
    got = st.paired_rows(a, b, seed=3)
    assert got["pairs"] == 10
    ref = mcnemar(sa, sb)
    assert got["mcnemar"] == {"b_only": 0, "a_only": 2, "p_value": pytest.approx(ref.p_value)}
    d, lo, hi, p = paired_bootstrap_precision(ca, ov, cb, ov, np.random.default_rng(3))
    assert got["precision"] == pytest.approx({"difference": d, "lo": lo, "hi": hi, "p": p})
    assert d == pytest.approx((sum(ca) - sum(cb)) / 150)
    assert st.paired_rows(a, _rows("iss_fpfh", sb, cb, ov)) is None


def test_settings_differences():
    old = {"max_pairs": None, "seed": 0, "wall_s": 12.0, "methods": ["ours"]}
    assert st.settings_differences(old, {"max_pairs": None, "seed": 0, "wall_s": 3.0,
                                         "methods": ["ours"]}) == []
    diff = st.settings_differences(old, {"max_pairs": 2, "seed": 0, "detector_stride": 2})
    assert diff == ["max_pairs: None -> 2", "detector_stride: '(none)' -> 2"]



def test_settings_name_the_trust_rules(monkeypatch):
    """A cell's ``trusted`` column was judged by the rules of its settings: recalibrated rules
    make its results "other settings", never reused as if judged by the new ones."""
    def settings():
        return report.registration_settings("synthetic", None, ["ours"], None, EvalSettings(),
                                            None, FeatNetConfig(), RansacConfig())
    before = settings()
    assert before["trust_rules_sha256"] == acceptance.rules_digest()
    assert st.settings_differences(before, settings()) == []
    looser = {"inlier_excess": 8}       # any other rule (bounds or a score alike)
    monkeypatch.setitem(acceptance.TRUST_RULES, acceptance.RULE_NMS_RADIUS,
                        (looser, acceptance.TRUST_RULE_VIEWPOINTS))
    diff = st.settings_differences(before, settings())
    assert len(diff) == 1 and diff[0].startswith("trust_rules_sha256: ")

#: The cells of the end-to-end test at test sizes (tests/test_sensor_tests.py's sizes).
TINY = {"corridor": dataclasses.replace(SCENES["corridor"], length=14.0, junctions=1),
        "parking_garage": dataclasses.replace(SCENES["parking_garage"], length=30.0,
                                              modules=1)}
E2E_CELLS = ("vlp16/parking_garage", "os0_128/corridor")


def test_cli_end_to_end(checkpoint, tmp_path):
    cells = [c for c in sensor_tests.SENSOR_TEST_MATRIX if c.name in E2E_CELLS]
    data, out = tmp_path / "sensor_tests", tmp_path / "out"
    sensor_tests.make_sensor_tests(data, pairs=1, seed=0, cells=cells, scenes=TINY,
                                   progress=False)
    common = [f"--data_dir={data}", f"--output_dir={out}", f"--checkpoint={checkpoint}",
              "--methods=ours", "--max_pairs=1", "--num_points=2048", "--max_keypoints=64",
              "--ransac_max_iterations=1000", "--detector_stride=2", "--detector_nsample=32",
              "--noprogress"]
    r = run_cli("evaluate_sensors", *common)
    assert r.returncode == 0, r.stderr
    table = json.loads((out / "sensor_table.json").read_text())
    per_cell = {}
    for row in table["cells"]:
        res = json.loads((out / row["sensor"] / row["scene"] / "results.json").read_text())
        assert row["methods"]["ours"] == st.method_figures(res, "ours")
        per_cell[f"{row['sensor']}/{row['scene']}"] = res["ours"]
    assert sorted(per_cell) == sorted(E2E_CELLS)
    assert [s["sensor"] for s in table["sensors"]] == ["vlp16", "os0_128"]   # matrix order
    mean = table["mean"]["methods"]["ours"]
    assert mean["avg_iterations"] == pytest.approx(
        sum(r["avg_iterations"] for r in per_cell.values()) / 2)
    assert table["settings"]["detector_stride"] == 2
    assert "| vlp16 | parking_garage | 1 |" in (out / "sensor_table.md").read_text()

    stamp = {c: (out / c / "results.json").stat().st_mtime_ns for c in E2E_CELLS}
    r = run_cli("evaluate_sensors", *common, f"--compare={out}", "--compare_label=A")
    assert r.returncode == 0, r.stderr
    assert r.stdout.count("done before, skipped") == 2
    assert stamp == {c: (out / c / "results.json").stat().st_mtime_ns for c in E2E_CELLS}
    table = json.loads((out / "sensor_table.json").read_text())
    assert {row["compare"]["verdict"]["verdict"]
            for row in table["cells"] + table["sensors"] + [table["mean"]]} == {"same"}
    paired = [row["compare"]["paired"] for row in table["cells"] + [table["mean"]]]
    assert [p["pairs"] for p in paired] == [1, 1, 2]         # matched from pairs.csv
    assert {(p["mcnemar"]["p_value"], p["precision"]["difference"]) for p in paired} == {
        (1.0, 0.0)}                                          # itself: no difference

    r = run_cli("evaluate_sensors", *[a for a in common if "detector_stride" not in a])
    assert r.returncode == 2, r.stderr
    assert "detector_stride: 2 -> 1" in r.stderr and "--overwrite" in r.stderr


def test_methods_flag_and_data_dir_are_checked(tmp_path):
    """One parser of --methods for evaluate and evaluate_sensors: order kept, repeats dropped,
    an unknown or empty value a one-line UserError naming the flag and the choices."""
    from experiments._cli import parse_methods
    from featnet_jax.errors import UserError

    assert parse_methods(" ours, iss_fpfh,ours ", ["ours", "iss_fpfh"], "--methods") == [
        "ours", "iss_fpfh"]
    for bad in ("ours,nope", " , "):
        with pytest.raises(UserError, match=r"--methods: unknown .*choose from ours, iss_fpfh"):
            parse_methods(bad, ["ours", "iss_fpfh"], "--methods")
    r = run_cli("evaluate_sensors", f"--data_dir={tmp_path}", f"--output_dir={tmp_path / 'o'}",
                "--methods=ours,nope")
    assert r.returncode == 2 and "Traceback" not in r.stderr, r.stderr
    assert "--methods: unknown ['nope']" in r.stderr, r.stderr
    r = run_cli("evaluate_sensors", f"--data_dir={tmp_path / 'missing'}",
                f"--output_dir={tmp_path / 'o'}", "--methods=ours")
    assert r.returncode == 2 and "Traceback" not in r.stderr, r.stderr
    assert "no such folder" in r.stderr, r.stderr
    r = run_cli("evaluate_sensors", f"--data_dir={tmp_path}", f"--output_dir={tmp_path / 'o'}",
                "--methods=ours")                           # a folder without cells
    assert r.returncode == 2 and "no finished sensor test cell" in r.stderr, r.stderr
