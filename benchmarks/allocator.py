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

import os
import sys

_HERE = os.path.dirname(os.path.abspath(__file__))
sys.path.insert(0, os.path.dirname(_HERE))  # the repo
sys.path.insert(0, _HERE)

import _children  # noqa: E402
from featnet_jax import allocator, xla_options  # noqa: E402

MODES = ("default", "retained")


def child(workload: str, mode: str, runs: int) -> None:
    """Run in a fresh process: set the mode, time ``runs`` calls, print one JSON line."""
    if mode == "retained":
        allocator.retain_freed_memory()
    xla_options.use_loop_emitters()
    _children.measure(_children.WORKLOADS[workload], runs)


def check() -> str | None:
    if not allocator.retain_freed_memory(False):
        return "this C library has no mallopt (not glibc): retain_freed_memory does nothing here"
    return None


if __name__ == "__main__":
    _children.main(__doc__, os.path.abspath(__file__), "allocator", MODES, child,
                   share_cache=True, check=check)
