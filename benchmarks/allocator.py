"""Benchmark: glibc's default allocator behaviour against freed memory retained
(featnet_jax/allocator.py, what the entry points do), on the packed paper-configuration train
step and on ``detect_and_describe`` of the 16,384-point Oxford example cloud.

    python benchmarks/allocator.py [--runs 5] [--rounds 2] [--no-train] [--no-inference]

The setting is process-wide and glibc reads part of its state once, so each mode runs in a
child process of its own, started alternately (default, retained, default, retained for
``--rounds 2``: drifts of the machine's speed hit both alike); the children share a
compilation cache, so only the first compiles. Each child calls the workload once, then times
``--runs`` calls. Reported per mode: the median over all its calls, and minor page faults per
call (``getrusage``: a count, insensitive to the machine's load), then the ratio retained /
default. The last line is one JSON object.
"""
from __future__ import annotations

import argparse
import json
import os
import resource
import statistics
import subprocess
import sys
import tempfile
import time

_HERE = os.path.dirname(os.path.abspath(__file__))
sys.path.insert(0, os.path.dirname(_HERE))  # the repo
sys.path.insert(0, _HERE)

from _common import machine_load, print_json  # noqa: E402
from featnet_jax import allocator  # noqa: E402

MODES = ("default", "retained")


def _minor_faults() -> int:
    return resource.getrusage(resource.RUSAGE_SELF).ru_minflt


def child(workload: str, mode: str, runs: int) -> None:
    """Run in a fresh process: set the mode, time ``runs`` calls, print one JSON line."""
    if mode == "retained":
        allocator.retain_freed_memory()
    import jax

    run = train_workload() if workload == "train_step" else inference_workload()
    jax.block_until_ready(run())
    times, faults = [], []
    for _ in range(runs):
        f0, t0 = _minor_faults(), time.perf_counter()
        jax.block_until_ready(run())
        times.append(time.perf_counter() - t0)
        faults.append(_minor_faults() - f0)
    print(json.dumps({"times": times, "faults": faults}))


def train_workload():
    """The packed float32 train step of benchmarks/train_step.py: its synthetic batch, tiers
    planned on two batches of other seeds with the training config's packing step and margin."""
    import numpy as np

    import configs
    from featnet_jax.config import FeatNetConfig
    from train_step import compile_step, plan_sample_tiers, synthetic_batch

    cfg = FeatNetConfig()
    packing = configs.get_config("oxford").packing
    samples = [synthetic_batch(np.random.default_rng(s), 6, 4096) for s in (1, 2)]
    tiers = plan_sample_tiers(cfg, samples, False, packing.step, packing.margin)
    batch = synthetic_batch(np.random.default_rng(0), 6, 4096)
    return compile_step(cfg, "full", "weak", batch, tiers)["run"]


def inference_workload():
    """detect_and_describe (float32) on the Oxford example cloud, as benchmarks/inference.py."""
    import jax.numpy as jnp

    from featnet_jax.config import FeatNetConfig
    from featnet_jax.inference import detect_and_describe
    from inference import get_variables, load_cloud

    points = load_cloud()
    variables, config, _ = get_variables(FeatNetConfig(), points)
    pts = jnp.asarray(points)
    return lambda: detect_and_describe(variables, pts, config=config)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--runs", type=int, default=5, help="timed calls per child process")
    ap.add_argument("--rounds", type=int, default=2, help="child processes per mode")
    ap.add_argument("--no-train", action="store_true", help="skip the train step")
    ap.add_argument("--no-inference", action="store_true", help="skip detect_and_describe")
    ap.add_argument("--child", nargs=2, metavar=("WORKLOAD", "MODE"), help=argparse.SUPPRESS)
    args = ap.parse_args()
    if args.runs < 1 or args.rounds < 1:
        ap.error("--runs and --rounds must be positive")
    if args.child:
        return child(args.child[0], args.child[1], args.runs)
    if not allocator.retain_freed_memory(False):
        sys.exit("benchmarks/allocator.py: this C library has no mallopt (not glibc): "
                 "retain_freed_memory does nothing here")
    workloads = [] if args.no_train else ["train_step"]
    if not args.no_inference:
        from inference import CLOUD
        if os.path.exists(CLOUD):
            workloads.append("detect_and_describe")
        else:
            print("detect_and_describe skipped: ../shared/data/3dfeatnet_example/ not found")
    load0 = machine_load()
    figures = {"benchmark": "allocator", "runs": args.runs, "rounds": args.rounds,
               "cpus": load0["cpus"], "load1_before": load0["load1"]}
    with tempfile.TemporaryDirectory() as cache:
        env = dict(os.environ, JAX_COMPILATION_CACHE_DIR=cache)
        for name in workloads:
            res = {m: {"times": [], "faults": []} for m in MODES}
            for _ in range(args.rounds):
                for mode in MODES:
                    out = subprocess.run([sys.executable, os.path.abspath(__file__), "--child",
                                          name, mode, "--runs", str(args.runs)], env=env,
                                         capture_output=True, text=True)
                    if out.returncode:
                        sys.exit(f"benchmarks/allocator.py: {name} ({mode}) failed:\n"
                                 + out.stderr[-2000:])
                    r = json.loads(out.stdout.strip().splitlines()[-1])
                    for k in ("times", "faults"):
                        res[mode][k] += r[k]
            med = {m: statistics.median(res[m]["times"]) for m in MODES}
            flt = {m: statistics.median(res[m]["faults"]) for m in MODES}
            ratio = med["retained"] / med["default"]
            print(f"{name} ({args.rounds} processes x {args.runs} calls per mode)")
            for mode in MODES:
                print(f"  {mode:9s} median {med[mode]:8.3f} s (min {min(res[mode]['times']):.3f})"
                      f"   minor page faults a call {flt[mode]:10.0f}")
            print(f"  retained / default time {ratio:.2f}")
            for mode in MODES:
                figures[f"{name}_{mode}_median_s"] = med[mode]
                figures[f"{name}_{mode}_faults"] = flt[mode]
            figures[f"{name}_ratio"] = ratio
    figures["load1_after"] = machine_load()["load1"]
    print(f"load average {load0['load1']:.2f} -> {figures['load1_after']:.2f} on {load0['cpus']} "
          f"CPUs (other processes distort timings)")
    print_json(figures)


if __name__ == "__main__":
    main()
