"""Validation curves of training runs: the metrics.jsonl reader and the PNG writer."""
import json

import numpy as np
import pytest

from _cli import run_cli
from featnet_jax.evaluation.plots import plot_validation_curves, read_validation_curve


def _write_run(path, records, cut_line=False):
    path.mkdir()
    lines = [json.dumps(r) for r in records]
    if cut_line:
        lines.append('{"phase": "full", "ste')   # a line cut by a kill
    (path / "metrics.jsonl").write_text("\n".join(lines) + "\n")


def test_read_validation_curve_keeps_the_last_record_of_a_step(tmp_path):
    run = tmp_path / "run"
    _write_run(run, [
        {"phase": "pretrain", "step": 10, "global_step": 10, "loss": 1.0},
        {"phase": "pretrain", "step": 100, "global_step": 100, "fpr95": 0.6},
        {"phase": "full", "step": 50, "global_step": 150, "fpr95": 0.7},
        {"phase": "full", "step": 50, "global_step": 150, "fpr95": 0.5},   # re-logged on resume
        {"phase": "full", "step": 100, "global_step": 200, "fpr95": 0.4},
    ], cut_line=True)
    steps, values, full_start = read_validation_curve(run)
    np.testing.assert_array_equal(steps, [100, 150, 200])
    np.testing.assert_allclose(values, [0.6, 0.5, 0.4])
    assert full_start == 100


def test_plot_validation_curves_writes_a_png(tmp_path):
    run = tmp_path / "run"
    _write_run(run, [{"phase": "pretrain", "step": s, "global_step": s, "fpr95": 1.0 / s}
                     for s in (10, 20, 30)])
    out = plot_validation_curves({"a": read_validation_curve(run)}, tmp_path / "c.png",
                                 references={"FPFH": 0.5})
    with open(out, "rb") as f:
        assert f.read(8) == b"\x89PNG\r\n\x1a\n"


def test_missing_run_folder_names_it(tmp_path):

    with pytest.raises(FileNotFoundError, match="no metrics.jsonl"):
        read_validation_curve(tmp_path / "nothing")


def test_plot_curves_cli_names_a_missing_run(tmp_path):
    r = run_cli("plot_curves", f"--runs={tmp_path / 'nothing'}", f"--out={tmp_path / 'c.png'}")
    assert r.returncode == 2, r.stderr
    assert "no metrics.jsonl" in r.stderr and "Traceback" not in r.stderr
