"""Benchmark: the train step's per-point products by kind (forward, dx, dW), all cores vs one.

    python benchmarks/layer_products.py [--dtypes float32,bfloat16] [--runs 5] [--chunk 4096]

The paper step (B = 6 triplets, K = 512, nsample 64: 589,824 rows) computes each per-point layer
``Y = X W`` and, in the backward pass, ``dX = G W^T`` and ``dW = X^T G``, chunk by chunk inside a
``lax.map`` (``layers.pooled_dense``). This times the three kinds at the step's widest layer
shapes (128 -> 256 and 64 -> 128) over the same 589,824 rows in chunks of ``--chunk`` rows,
first with every core, then again in a subprocess pinned to one core
(``os.sched_setaffinity``), and prints GFLOP/s side by side with the ratio: a kind that runs as
fast on one core as on all is not parallelised by XLA:CPU. Last line: one JSON object.
"""
from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))

ROWS = 3 * 6 * 512 * 64          # the paper step's per-point rows
LAYERS = ((128, 256), (64, 128))  # (C_in, C_out) of the detector's widest layers


def measure(dtypes: list[str], runs: int, chunk: int) -> dict[str, float]:
    """GFLOP/s of fwd / dx / dW for each dtype and layer, {'<dtype>_<kind>_<cin>x<cout>': rate}."""
    import jax
    import jax.numpy as jnp

    import _common

    out = {}
    n = ROWS // chunk
    for dt in dtypes:
        f32 = jnp.float32
        for cin, cout in LAYERS:
            key = jax.random.PRNGKey(0)
            x = jax.random.normal(key, (n, chunk, cin), f32).astype(dt)
            g = jax.random.normal(key, (n, chunk, cout), f32).astype(dt)
            w = jax.random.normal(key, (cin, cout), f32).astype(dt)
            kinds = {
                "fwd": (jax.jit(lambda x, w: jax.lax.map(
                    lambda c: jnp.max(jnp.dot(c, w, preferred_element_type=f32), 0), x)), (x, w)),
                "dx": (jax.jit(lambda g, w: jax.lax.map(
                    lambda c: jnp.max(jax.lax.dot_general(c, w, (((1,), (1,)), ((), ())),
                                                          preferred_element_type=f32), 0), g)),
                       (g, w)),
                "dW": (jax.jit(lambda x, g: jax.lax.map(
                    lambda c: jax.lax.dot_general(c[0], c[1], (((0,), (0,)), ((), ())),
                                                  preferred_element_type=f32), (x, g)).sum(0)),
                       (x, g)),
            }
            for kind, (fn, args) in kinds.items():
                t = _common.time_fn(lambda: fn(*args), runs=runs)
                out[f"{dt}_{kind}_{cin}x{cout}"] = 2.0 * ROWS * cin * cout / t["median_s"] / 1e9
    return out


def main(argv=None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--dtypes", default="float32,bfloat16")
    ap.add_argument("--runs", type=int, default=5)
    ap.add_argument("--chunk", type=int, default=4096, help="rows per lax.map step")
    ap.add_argument("--one-core", action="store_true", help=argparse.SUPPRESS)  # the subprocess
    args = ap.parse_args(argv)
    dtypes = [d for d in args.dtypes.split(",") if d]
    if args.runs < 1 or args.chunk < 1 or ROWS % args.chunk:
        ap.error(f"--runs must be >= 1 and --chunk a divisor of {ROWS} (e.g. 1024, 4096, 16384)")
    if args.one_core:
        os.sched_setaffinity(0, {min(os.sched_getaffinity(0))})
        print(json.dumps(measure(dtypes, args.runs, args.chunk)))
        return

    import _common

    load = _common.machine_load()
    every = measure(dtypes, args.runs, args.chunk)
    one = None
    if hasattr(os, "sched_setaffinity") and len(os.sched_getaffinity(0)) > 1:
        cmd = [sys.executable, os.path.abspath(__file__), "--one-core", f"--dtypes={args.dtypes}",
               f"--runs={args.runs}", f"--chunk={args.chunk}"]
        r = subprocess.run(cmd, capture_output=True, text=True, check=True)
        one = json.loads(r.stdout.strip().splitlines()[-1])
    print(f"per-point products over {ROWS} rows in chunks of {args.chunk} (GFLOP/s; load "
          f"{load['load1']:.2f} on {load['cpus']} CPUs)")
    print(f"  {'product':28s} {'all cores':>10s} {'one core':>10s} {'all / one':>10s}")
    for k, v in every.items():
        o = one.get(k) if one else None
        print(f"  {k:28s} {v:10.1f} " + (f"{o:10.1f} {v / o:10.2f}" if o else f"{'-':>10s}"))
    figures = {"benchmark": "layer_products", "rows": ROWS, "chunk": args.chunk,
               "load1": load["load1"], "cpus": load["cpus"]}
    figures.update({f"{k}_gflops": v for k, v in every.items()})
    if one:
        figures.update({f"{k}_one_core_gflops": v for k, v in one.items()})
    _common.print_json(figures)


if __name__ == "__main__":
    main()
