"""Benchmark: XLA:CPU's default fusion emitters against the loop emitters
(``--xla_cpu_use_fusion_emitters=false``, featnet_jax/xla_options.py, what the entry points
use), on the packed paper-configuration train step and on ``detect_and_describe`` of the
16,384-point Oxford example cloud: compile time and the time of a call.

    python benchmarks/emitters.py [--runs 5] [--rounds 2] [--no-train] [--no-inference]

XLA reads its flags once, when its backend starts, so each mode runs in a child process of its
own, started alternately (fusion, loop, fusion, loop for ``--rounds 2``;
benchmarks/_children.py), without a compilation cache: every child compiles, and its set-up,
compile and first call, timed together, are reported beside the median of its ``--runs`` timed
calls. All children retain freed memory as the entry points do. The last line is one JSON object.
"""
from __future__ import annotations

import os
import sys

_HERE = os.path.dirname(os.path.abspath(__file__))
sys.path.insert(0, os.path.dirname(_HERE))  # the repo
sys.path.insert(0, _HERE)

import _children  # noqa: E402
from featnet_jax import allocator, xla_options  # noqa: E402

MODES = ("fusion", "loop")


def child(workload: str, mode: str, runs: int) -> None:
    """Run in a fresh process: set the mode, time ``runs`` calls, print one JSON line."""
    allocator.retain_freed_memory()
    if xla_options.use_loop_emitters(mode == "loop") != (mode == "loop"):
        sys.exit(f"XLA_FLAGS={os.environ.get('XLA_FLAGS')!r} overrides the {mode} emitters")
    _children.measure(_children.WORKLOADS[workload], runs)


def check() -> str | None:
    if xla_options.FLAG in os.environ.get("XLA_FLAGS", ""):
        return f"remove {xla_options.FLAG} from XLA_FLAGS first"
    return None


if __name__ == "__main__":
    _children.main(__doc__, os.path.abspath(__file__), "emitters", MODES, child,
                   share_cache=False, check=check)
