"""Data time per training batch of the input pipeline (B=6 triplets, 4,096 points per cloud).

Generates a tiny Oxford-layout training set in a temporary folder (12 clouds of ~20k points, as
real clouds after the 0.2 m VoxelGrid), then measures
  * cold_batch_s: the first batch (reads + crops the clouds, fills the cache);
  * warm_batch_s: median time of ``batch_at`` with the clouds cached (one thread, no prefetch);
  * prefetch_wait_s: median time the consumer waits per batch when iterating with background
    prefetch while "training" (a sleep of --step_s seconds per step stands in for the step).
The last line is one JSON object.

  python benchmarks/data_pipeline.py [--points_per_cloud=20000] [--steps=30] [--step_s=0.2]
"""
from __future__ import annotations

import argparse
import statistics
import sys
import tempfile
import time
from pathlib import Path

HERE = Path(__file__).resolve().parent
sys.path.insert(0, str(HERE.parent / "tests"))
sys.path.insert(0, str(HERE))

from _common import machine_load, print_json  # noqa: E402
from _layouts import write_train_layout  # noqa: E402

from featnet_jax.datasets import OxfordDataset  # noqa: E402
from featnet_jax.datasets.pipeline import PipelineConfig, TripletPipeline  # noqa: E402


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--points_per_cloud", type=int, default=20000)
    ap.add_argument("--steps", type=int, default=30)
    ap.add_argument("--step_s", type=float, default=0.2)
    ap.add_argument("--threads", type=int, default=2)
    args = ap.parse_args()
    cfg = PipelineConfig(batch_size=6, num_points=4096, rotate_1d=True,
                         num_threads=args.threads, prefetch=4)
    with tempfile.TemporaryDirectory() as tmp:
        write_train_layout(tmp, points_per_place=args.points_per_cloud)
        # clouds span +-6 m here; real ones 30 m: crop keeps all points either way
        pipe = TripletPipeline(OxfordDataset(tmp), cfg)
        t0 = time.perf_counter()
        pipe.batch_at(0)
        cold = time.perf_counter() - t0
        warm = []
        for s in range(1, 11):
            t0 = time.perf_counter()
            pipe.batch_at(s)
            warm.append(time.perf_counter() - t0)
        waits = []
        for b in pipe.iterate(0, args.steps):
            t0 = time.perf_counter()
            time.sleep(args.step_s)
            waits.append(pipe.wait_time)
        per_step = [b - a for a, b in zip([0.0] + waits[:-1], waits)]
    print_json({
        "benchmark": "data_pipeline", "batch_size": 6, "num_points": 4096,
        "points_per_cloud": args.points_per_cloud, "cold_batch_s": round(cold, 4),
        "warm_batch_s": round(statistics.median(warm), 4),
        "prefetch_wait_median_s": round(statistics.median(per_step[1:]), 5),
        "prefetch_wait_first_s": round(per_step[0], 4), "simulated_step_s": args.step_s,
        "threads": args.threads, **machine_load(),
    })


if __name__ == "__main__":
    main()
