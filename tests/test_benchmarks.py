"""Smoke runs of the benchmarks at tiny sizes: they run, and their figures are consistent.

No timing is asserted beyond coarse consistency (tiny sizes on a shared machine are noisy)."""
from __future__ import annotations

import json
import math
import os
import subprocess
import sys

import pytest

from _cli import CACHE, REPO

#: the parts of benchmarks/train_step_profile.py, by their JSON prefix
PROFILE_PARTS = ("step", "clusters", "forward", "fwd_bwd", "optimizer", "matmuls")
#: (b) + (d) + (e) against (a): the same work cut in pieces, within this factor either way
#: (tiny sizes: dispatch overheads and load dominate, so only an absurd split fails)
PARTS_SUM_FACTOR = 3.0


def run_benchmark(script: str, *args: str) -> dict:
    """``python benchmarks/<script> args...``; the JSON object of its last line."""
    env = dict(os.environ, JAX_PLATFORMS="cpu", **CACHE)
    r = subprocess.run([sys.executable, str(REPO / "benchmarks" / script), *args], cwd=REPO,
                       capture_output=True, text=True, timeout=600, env=env)
    assert r.returncode == 0, r.stderr[-3000:]
    return json.loads(r.stdout.strip().splitlines()[-1])


def test_train_step_profile_small():
    f = run_benchmark("train_step_profile.py", "--small", "--runs", "1")
    assert f["benchmark"] == "train_step_profile" and f["small"] and f["runs"] == 1
    for part in PROFILE_PARTS:
        for suffix in ("median_s", "share", "compile_s", "xla_gflop", "xla_gbytes"):
            assert f"{part}_{suffix}" in f, f"{part}_{suffix}"
        assert f[f"{part}_median_s"] > 0, part
    for key in ("floor_at_peak_s", "step_over_floor", "outside_matmuls_share", "parts_sum_s",
                "matmul_peak_gflops", "packed_gflop", "packed_rows", "metrics_difference"):
        assert key in f and math.isfinite(f[key]), key
    # the parts compute the step's function: its first metrics equal part (d)'s
    assert f["metrics_difference"] < 1e-3
    ratio = (f["clusters_median_s"] + f["fwd_bwd_median_s"] + f["optimizer_median_s"]) \
        / f["step_median_s"]
    assert 1.0 / PARTS_SUM_FACTOR <= ratio <= PARTS_SUM_FACTOR, ratio
    # the packed rows are the tiers' slots; the analytic count of the per-point products is
    # XLA's count of the plain product chains (part (f): no loops, nothing fused away)
    assert f["packed_rows"] == sum(cap * n for cap, n in f["packed_tiers"])
    assert sum(n for _, n in f["packed_tiers"]) == 3 * f["batch_triplets"] * f["num_clusters"]
    assert math.isclose(f["matmuls_xla_gflop"], f["point_gflop"], rel_tol=1e-3)
    assert math.isclose(f["floor_at_peak_s"], f["packed_gflop"] / f["matmul_peak_gflops"])


@pytest.mark.parametrize("args, message", [
    (["--replay=nope:1"], "unknown drive 'nope'"),
    (["--replay=vlp16_street"], "seeds '' are not"),
    (["--drive_seeds=110,x"], "seeds '110,x' are not"),
    (["--curve_steps=650"], "multiple of 200 below --steps=600"),
    (["--curve_steps=600"], "multiple of 200 below --steps=600"),
    (["--set", "model.radius"], "each must be KEY=VALUE"),
])
def test_weak_finetune_usage_errors(args, message, tmp_path):
    """benchmarks/weak_finetune.py refuses malformed drives and curve steps before it writes or
    trains anything (usage error, exit 2, naming the value)."""
    r = subprocess.run([sys.executable, str(REPO / "benchmarks" / "weak_finetune.py"), *args,
                        f"--root={tmp_path / 'run'}", f"--data={tmp_path / 'data'}"], cwd=REPO,
                       capture_output=True, text=True, timeout=120)
    assert r.returncode == 2 and message in r.stderr, r.stderr[-2000:]
    assert not (tmp_path / "run").exists() and not (tmp_path / "data").exists()


@pytest.mark.parametrize("args, message", [
    (["--checkpoint=/nonexistent/weights"], "no such checkpoint file or folder"),
    (["--nms_radius=nan"], "invalid inference settings"),
])
def test_loop_drives_usage_errors(args, message, tmp_path):
    """benchmarks/loop_drives.py checks its weights and r_nms before it writes a drive: a
    usage error (exit 2) naming the problem, no traceback."""
    r = subprocess.run([sys.executable, str(REPO / "benchmarks" / "loop_drives.py"), *args,
                        "--drives=hdl64e_street", "--seeds=101",
                        f"--data_dir={tmp_path / 'data'}", f"--runs_dir={tmp_path / 'runs'}"],
                       cwd=REPO, capture_output=True, text=True, timeout=120)
    assert r.returncode == 2 and message in r.stderr, r.stderr[-2000:]
    assert "Traceback" not in r.stderr
    assert not (tmp_path / "data").exists() and not (tmp_path / "runs").exists()
