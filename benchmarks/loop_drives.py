"""Loop closure on the simulated drives held out for figures (issue 29's "done when").

    python benchmarks/loop_drives.py --drives=hdl64e_street,vlp16_street,os0_128_hall \\
        --seeds=101,102,103 --data_dir=data/drives --runs_dir=runs/loop_drives

For each drive and seed: the drive is written (``experiments.make_drive``'s layout, skipped when
finished), loop closure runs on its odometry with its ground truth (``experiments.
loop_closure``'s defaults; cached features and edges are reused, so a rerun after a kill goes
on), and one row per run is printed as a Markdown table: scans, candidates, trusted edges, wrong
trusted edges, true revisits closed, odometry and optimised APE (evo, SE(3)-aligned) and their
ratio, and the cost per scan and per candidate. ``--json`` also writes the rows.
``--nms_radius`` runs the weights at another r_nms (metres; README's figures are at their
config's 0.5 m), ``--checkpoint`` other weights than the shipped default; cached features are
reused only for the same network, config and preparation (their settings record a digest of
the weights), so one ``--runs_dir`` per model keeps both.
"""
from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from featnet_jax.config import inference_config  # noqa: E402
from featnet_jax.errors import UserError  # noqa: E402
from featnet_jax.loop_closure.closure import ClosureSettings, close_loops, list_scans  # noqa: E402
from featnet_jax.loop_closure.tasks import ModelSpec  # noqa: E402
from featnet_jax.pretrained import load_model  # noqa: E402
from featnet_jax.sim import drives  # noqa: E402
from featnet_jax.trajectories import read_trajectory  # noqa: E402


def run_one(name: str, seed: int, data_dir: Path, runs_dir: Path,
            spec: ModelSpec = ModelSpec()) -> dict:
    """One drive: written, closed, summarised (a table row)."""
    out = data_dir / f"{name}_{seed}"
    drive = drives.make_drive(name, seed)
    drives.write_drive(out, drive, progress=False)
    odo = read_trajectory(out / drives.ODOMETRY_FILE)
    stamps = drive.times
    odo = odo._replace(stamps=stamps)
    gt = read_trajectory(out / drives.POSES_FILE)
    t0 = time.perf_counter()
    s = close_loops(list_scans(out / drives.SCAN_DIR), odo, runs_dir / f"{name}_{seed}",
                    spec=spec, settings=ClosureSettings(), gt=gt)
    e, ape = s["loop_edges"], s["ape_rpe"]
    return {"drive": name, "seed": seed, "scans": s["scans"],
            "route_m": round(drive.route_length, 1), "candidates": s["candidates"],
            "trusted": e["trusted"], "trusted_wrong": e["trusted_wrong"],
            "revisits": e["revisits"], "revisits_closed": e["revisits_closed"],
            "ape_odometry_m": round(ape["input"]["ape_rmse_m"], 3),
            "ape_optimised_m": round(ape["optimised"]["ape_rmse_m"], 3),
            "ape_ratio": round(ape["optimised"]["ape_rmse_m"] / ape["input"]["ape_rmse_m"], 3),
            "s_per_scan": s["cost"]["seconds_per_scan"],
            "s_per_candidate": s["cost"]["seconds_per_candidate"],
            "wall_s": round(time.perf_counter() - t0, 1)}


COLUMNS = ("drive", "seed", "scans", "candidates", "trusted", "trusted_wrong", "revisits",
           "revisits_closed", "ape_odometry_m", "ape_optimised_m", "ape_ratio", "s_per_scan",
           "s_per_candidate")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--drives", default="hdl64e_street,vlp16_street,os0_128_hall")
    ap.add_argument("--seeds", default=",".join(map(str, drives.FIGURE_SEEDS)))
    ap.add_argument("--data_dir", default="data/drives")
    ap.add_argument("--runs_dir", default="runs/loop_drives")
    ap.add_argument("--json", default=None, help="also write the rows to this JSON file")
    ap.add_argument("--nms_radius", type=float, default=None,
                    help="r_nms of the weights, metres (default: their config's)")
    ap.add_argument("--checkpoint", default=None,
                    help="weights to run instead of the shipped default (a directory or file)")
    a = ap.parse_args()
    try:   # before any drive is written: a missing checkpoint or a bad r_nms is a usage error
        config = load_model(a.checkpoint, None)[1]
        config = None if a.nms_radius is None else inference_config(config, a.nms_radius)
    except UserError as e:
        ap.error(str(e))
    spec = ModelSpec(checkpoint=a.checkpoint, config=config)
    rows = []
    for name in a.drives.split(","):
        for seed in map(int, a.seeds.split(",")):
            rows.append(run_one(name, seed, Path(a.data_dir), Path(a.runs_dir), spec))
            print(json.dumps(rows[-1]), flush=True)
    print("| " + " | ".join(COLUMNS) + " |")
    print("|" + "---|" * len(COLUMNS))
    for r in rows:
        print("| " + " | ".join(str(r[c]) for c in COLUMNS) + " |")
    wrong = sum(r["trusted_wrong"] for r in rows)
    closed = sum(r["revisits_closed"] for r in rows) / max(sum(r["revisits"] for r in rows), 1)
    print(f"wrong trusted edges {wrong}; revisits closed {closed:.1%}; worst APE ratio "
          f"{max(r['ape_ratio'] for r in rows):.3f}")
    if a.json:
        Path(a.json).write_text(json.dumps(rows, indent=1))


if __name__ == "__main__":
    main()
