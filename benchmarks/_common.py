"""Shared helpers of the benchmarks: matmul peak, median timing, the final JSON line."""
from __future__ import annotations

import json
import os
import statistics
import time
from typing import Any, Callable

import jax
import jax.numpy as jnp

from featnet_jax.compilation_cache import enable_compilation_cache


def _time_compiles() -> None:
    """Benchmarks time compiling (the first call): the persistent compilation cache that
    ``import featnet_jax`` turns on (featnet_jax/compilation_cache.py) is turned off again in
    this process, unless ``$JAX_COMPILATION_CACHE_DIR`` asks for one (a cache shared on purpose:
    ``_children.alternate(share_cache=True)``, the tests' cache). Commands run by a benchmark
    (cli_startup.py) keep their own default."""
    if not os.environ.get("JAX_COMPILATION_CACHE_DIR"):
        enable_compilation_cache("none")


_time_compiles()


def use_allocator(default: bool) -> bool:
    """Retain freed memory as the entry points do (featnet_jax/allocator.py) unless ``default``;
    call before any JAX work. Returns whether it is retained."""
    from featnet_jax import allocator

    return False if default else allocator.retain_freed_memory()


def use_emitters(fusion: bool) -> bool:
    """Compile with XLA:CPU's loop emitters as the entry points do (featnet_jax/xla_options.py)
    unless ``fusion`` (XLA's default fusion emitters); call before any JAX work. Returns whether
    the loop emitters are used."""
    from featnet_jax import xla_options

    return xla_options.use_loop_emitters(not fusion)


def add_process_flags(ap) -> None:
    """``--default-allocator`` and ``--fusion-emitters``: the process settings of the entry
    points, switched off for comparison (benchmarks/allocator.py and emitters.py compare them)."""
    ap.add_argument("--default-allocator", action="store_true",
                    help="keep glibc's default allocator behaviour (the entry points retain freed "
                         "memory: featnet_jax/allocator.py, benchmarks/allocator.py)")
    ap.add_argument("--fusion-emitters", action="store_true",
                    help="compile with XLA:CPU's default fusion emitters (the entry points use "
                         "the loop emitters: featnet_jax/xla_options.py, benchmarks/emitters.py)")


def use_process_flags(args) -> dict[str, bool]:
    """Apply :func:`add_process_flags`' flags; the settings for the JSON line."""
    return {"retained_freed_memory": use_allocator(args.default_allocator),
            "loop_emitters": use_emitters(args.fusion_emitters)}


def describe_process_flags(settings: dict[str, bool]) -> str:
    """One report line for :func:`use_process_flags`' settings, beside the entry points' own."""
    memory = "retained" if settings["retained_freed_memory"] else "glibc default"
    emitters = "loop" if settings["loop_emitters"] else "fusion"
    return f"freed memory {memory}; XLA:CPU {emitters} emitters (the entry points: retained, loop)"


def block(x: Any) -> Any:
    """Wait for every array in a pytree."""
    return jax.block_until_ready(x)


def time_fn(fn: Callable[[], Any], runs: int = 5, warmup: int = 1) -> dict[str, float]:
    """Time ``fn()`` (which must return JAX arrays): compile/first call apart, then ``runs`` calls.

    Returns {'first_s': first call incl. compilation, 'median_s', 'min_s', 'max_s', 'runs'}.
    """
    t0 = time.perf_counter()
    block(fn())
    first = time.perf_counter() - t0
    for _ in range(max(warmup - 1, 0)):
        block(fn())
    times = []
    for _ in range(runs):
        t0 = time.perf_counter()
        block(fn())
        times.append(time.perf_counter() - t0)
    return {"first_s": first, "median_s": statistics.median(times), "min_s": min(times),
            "max_s": max(times), "runs": runs}


def matmul_peak_gflops(n: int = 2048, runs: int = 5, dtype: str = "float32") -> float:
    """Measured matmul throughput (GFLOP/s) of an n x n x n product on this machine
    (``dtype="bfloat16"``: bfloat16 operands, float32 accumulation)."""
    return gemm_gflops(n, n, n, runs=runs, dtype=dtype)


def gemm_gflops(m: int, k: int, n: int, runs: int = 3, dtype: str = "float32") -> float:
    """Measured throughput (GFLOP/s) of one (m, k) @ (k, n) product: the rate this machine
    reaches on a layer's tall, thin shape, usually far below the square ``n^3`` peak.
    ``dtype="bfloat16"``: operands stored as bfloat16, float32 accumulation and result."""
    a = jax.random.normal(jax.random.PRNGKey(0), (m, k), jnp.float32).astype(dtype)
    b = jax.random.normal(jax.random.PRNGKey(1), (k, n), jnp.float32).astype(dtype)
    f = jax.jit(lambda x, y: jnp.dot(x, y, preferred_element_type=jnp.float32))
    t = time_fn(lambda: f(a, b), runs=runs)
    return 2.0 * m * k * n / t["min_s"] / 1e9


def memory_bandwidth_gbs(megabytes: int = 256, runs: int = 5) -> float:
    """Measured memory bandwidth (GB/s) of a streaming elementwise op (``x * a + b`` over a
    float32 array of ``megabytes``: each byte read once and written once), the rate that bounds
    memory-bound work such as BatchNorm, ReLU and max-pooling over large activations."""
    n = megabytes * (1 << 20) // 4
    x = jnp.ones((n,), jnp.float32)
    f = jax.jit(lambda v: v * 1.0001 + 0.5)
    t = time_fn(lambda: f(x), runs=runs)
    return 2.0 * n * 4 / t["min_s"] / 1e9


def machine_load() -> dict[str, float]:
    """1-minute load average and CPU count (other processes distort timings)."""
    try:
        load1 = os.getloadavg()[0]
    except OSError:
        load1 = float("nan")
    return {"load1": load1, "cpus": os.cpu_count() or 0}


def print_json(figures: dict[str, Any]) -> None:
    """Print the figures as the last line: one JSON object."""
    print(json.dumps(figures, sort_keys=True), flush=True)
