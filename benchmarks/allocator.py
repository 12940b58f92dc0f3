"""Benchmark: glibc's default allocator behaviour against freed memory retained
(featnet_jax/allocator.py, what the entry points do), on the packed paper-configuration train
step and on ``detect_and_describe`` of the 16,384-point Oxford example cloud.

    python benchmarks/allocator.py [--runs 5] [--rounds 2] [--no-train] [--no-inference]

The setting is process-wide and glibc reads part of its state once, so each mode runs in a
child process of its own, started alternately (default, retained, default, retained for
``--rounds 2``; benchmarks/_children.py); the children share a compilation cache, so only the
first compiles, and all use XLA:CPU's loop emitters as the entry points do. Each child calls the
workload once, then times ``--runs`` calls. Reported per mode: the median over all its calls,
and minor page faults per call (``getrusage``: a count, insensitive to the machine's load), then
the ratio retained / default. The last line is one JSON object.
"""
from __future__ import annotations

import argparse
import os
import sys

_HERE = os.path.dirname(os.path.abspath(__file__))
sys.path.insert(0, os.path.dirname(_HERE))  # the repo
sys.path.insert(0, _HERE)

import _children  # noqa: E402
from _common import machine_load, print_json  # noqa: E402
from featnet_jax import allocator, xla_options  # noqa: E402

MODES = ("default", "retained")


def child(workload: str, mode: str, runs: int) -> None:
    """Run in a fresh process: set the mode, time ``runs`` calls, print one JSON line."""
    if mode == "retained":
        allocator.retain_freed_memory()
    xla_options.use_loop_emitters()
    _children.measure(_children.WORKLOADS[workload], runs)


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
    load0 = machine_load()
    figures = {"benchmark": "allocator", "runs": args.runs, "rounds": args.rounds,
               "cpus": load0["cpus"], "load1_before": load0["load1"]}
    for name in _children.workloads(args.no_train, args.no_inference):
        res = _children.alternate(os.path.abspath(__file__), name, MODES, args.runs, args.rounds,
                                  share_cache=True)
        _children.report(name, res, "default", "retained", args.rounds, args.runs, figures,
                         first_is_compile=False)
    figures["load1_after"] = machine_load()["load1"]
    print(f"load average {load0['load1']:.2f} -> {figures['load1_after']:.2f} on {load0['cpus']} "
          f"CPUs (other processes distort timings)")
    print_json(figures)


if __name__ == "__main__":
    main()
