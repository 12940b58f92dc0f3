"""Compare process-wide settings fairly: each mode in child processes of its own, alternating.

A setting that a process reads once (glibc's allocator parameters, XLA's flags) cannot be
switched within one run, so each mode runs in a fresh child process, started alternately
(``a, b, a, b`` for two rounds: drifts of the machine's speed hit both alike). Each child calls
its workload once (set-up, compiling and the first call: timed together as ``first_s``), then
times ``runs`` calls and counts the minor page faults of each (``getrusage``: a count,
insensitive to the machine's load). Used by benchmarks/allocator.py and benchmarks/emitters.py.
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
from typing import Any, Callable


def _minor_faults() -> int:
    return resource.getrusage(resource.RUSAGE_SELF).ru_minflt


def measure(workload: Callable[[], Callable[[], Any]], runs: int) -> None:
    """In a child: make the call of ``workload()`` and call it once (``first_s``: set-up,
    compile and run), then time ``runs`` calls; print one JSON line."""
    import jax

    t0 = time.perf_counter()
    run = workload()
    jax.block_until_ready(run())
    first = time.perf_counter() - t0
    times, faults = [], []
    for _ in range(runs):
        f0, t0 = _minor_faults(), time.perf_counter()
        jax.block_until_ready(run())
        times.append(time.perf_counter() - t0)
        faults.append(_minor_faults() - f0)
    print(json.dumps({"first_s": [first], "times": times, "faults": faults}))


def train_workload() -> Callable[[], Any]:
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


def inference_workload() -> Callable[[], Any]:
    """detect_and_describe (float32) on the Oxford example cloud, as benchmarks/inference.py."""
    import jax.numpy as jnp

    from featnet_jax.config import FeatNetConfig
    from featnet_jax.inference import detect_and_describe
    from inference import get_variables, load_cloud

    points = load_cloud()
    variables, config, _ = get_variables(FeatNetConfig(), points)
    pts = jnp.asarray(points)
    return lambda: detect_and_describe(variables, pts, config=config)


WORKLOADS: dict[str, Callable[[], Callable[[], Any]]] = {
    "train_step": train_workload, "detect_and_describe": inference_workload}


def workloads(no_train: bool, no_inference: bool) -> list[str]:
    """The workload names to run (detect_and_describe needs ../shared/data/)."""
    names = [] if no_train else ["train_step"]
    if not no_inference:
        from inference import CLOUD
        if os.path.exists(CLOUD):
            names.append("detect_and_describe")
        else:
            print("detect_and_describe skipped: ../shared/data/3dfeatnet_example/ not found")
    return names


def alternate(script: str, workload: str, modes: tuple[str, ...], runs: int, rounds: int,
              share_cache: bool) -> dict[str, dict[str, list[float]]]:
    """Run ``script --child WORKLOAD MODE --runs RUNS`` for each mode, ``rounds`` times,
    alternating; ``share_cache``: one compilation cache for all (only the first child of a mode
    compiles), else none (every ``first_s`` includes the compile). Returns, per mode, the
    children's ``first_s``, ``times`` and ``faults`` lists joined."""
    res = {m: {"first_s": [], "times": [], "faults": []} for m in modes}
    with tempfile.TemporaryDirectory() as cache:
        env = dict(os.environ)
        if share_cache:
            env["JAX_COMPILATION_CACHE_DIR"] = cache
        else:
            env.pop("JAX_COMPILATION_CACHE_DIR", None)
        for _ in range(rounds):
            for mode in modes:
                out = subprocess.run([sys.executable, script, "--child", workload, mode,
                                      "--runs", str(runs)], env=env, capture_output=True,
                                     text=True)
                if out.returncode:
                    sys.exit(f"{os.path.basename(script)}: {workload} ({mode}) failed:\n"
                             + out.stderr[-2000:])
                r = json.loads(out.stdout.strip().splitlines()[-1])
                for k in res[mode]:
                    res[mode][k] += r[k]
    return res


def report(workload: str, res: dict, base: str, new: str, rounds: int, runs: int,
           figures: dict, first_is_compile: bool) -> None:
    """Print the medians per mode and the ratio ``new / base``; add them to ``figures``."""
    med = {m: statistics.median(r["times"]) for m, r in res.items()}
    flt = {m: statistics.median(r["faults"]) for m, r in res.items()}
    print(f"{workload} ({rounds} processes x {runs} calls per mode)")
    for mode, r in res.items():
        first = (f"   set-up + compile + 1st call {statistics.median(r['first_s']):6.2f} s"
                 if first_is_compile else "")
        print(f"  {mode:9s} median {med[mode]:8.3f} s (min {min(r['times']):.3f})"
              f"   minor page faults a call {flt[mode]:10.0f}{first}")
        figures[f"{workload}_{mode}_median_s"] = med[mode]
        figures[f"{workload}_{mode}_faults"] = flt[mode]
        if first_is_compile:
            figures[f"{workload}_{mode}_first_s"] = statistics.median(r["first_s"])
    ratio = med[new] / med[base]
    print(f"  {new} / {base} time {ratio:.2f}")
    figures[f"{workload}_ratio"] = ratio
    if first_is_compile:
        figures[f"{workload}_first_ratio"] = (statistics.median(res[new]["first_s"])
                                              / statistics.median(res[base]["first_s"]))
        print(f"  {new} / {base} set-up + compile + first call "
              f"{figures[f'{workload}_first_ratio']:.2f}")


def main(doc: str, script: str, benchmark: str, modes: tuple[str, str],
         child: Callable[[str, str, int], None], share_cache: bool,
         check: Callable[[], str | None] = lambda: None) -> None:
    """The command line of a two-mode comparison (``--runs``, ``--rounds``, ``--no-train``,
    ``--no-inference``; the hidden ``--child WORKLOAD MODE`` runs ``child``): each workload
    alternated over ``modes`` (base, new), reported, then one JSON line. ``check()``: why the
    comparison cannot run here, or None. ``share_cache``: see :func:`alternate`; without it the
    first calls (compiles) are reported too."""
    from _common import machine_load, print_json

    ap = argparse.ArgumentParser(description=doc.splitlines()[0])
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
    why = check()
    if why:
        sys.exit(f"{os.path.basename(script)}: {why}")
    load0 = machine_load()
    figures = {"benchmark": benchmark, "runs": args.runs, "rounds": args.rounds,
               "cpus": load0["cpus"], "load1_before": load0["load1"]}
    for name in workloads(args.no_train, args.no_inference):
        res = alternate(script, name, modes, args.runs, args.rounds, share_cache=share_cache)
        report(name, res, modes[0], modes[1], args.rounds, args.runs, figures,
               first_is_compile=not share_cache)
    figures["load1_after"] = machine_load()["load1"]
    print(f"load average {load0['load1']:.2f} -> {figures['load1_after']:.2f} on {load0['cpus']} "
          f"CPUs (other processes distort timings)")
    print_json(figures)
