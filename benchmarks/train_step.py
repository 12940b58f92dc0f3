"""Benchmark: the paper-configuration train step (B = 6 triplets, 4,096 points, K = 512, ns 64).

    python benchmarks/train_step.py [--mode full|pretrain] [--loss weak|pose|weak+pose] [--runs 5]
                                    [--dtypes float32,bfloat16] [--layouts dense,packed]

Prints a readable report, then one JSON line (median_s, compile_s, gflops, gflops_per_s,
matmul_peak_gflops, load1, ...; the bfloat16 mixed-precision step's figures with a ``bf16_``
prefix, the packed layout's (clusters packed by occupancy, featnet_jax/packing.py) with a
``packed_`` prefix, packed_over_dense; all timed in the same run, interleaved). FLOPs: XLA's
cost analysis of the compiled step when available, and the analytic count of the networks'
matrix products (forward + 2x backward) beside it.
"""
from __future__ import annotations

import argparse
import os
import statistics
import sys
import time

sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))  # the repo
sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))

import jax  # noqa: E402
import numpy as np  # noqa: E402
import optax  # noqa: E402

import configs  # noqa: E402
from _common import (add_process_flags, describe_process_flags, gemm_gflops,  # noqa: E402
                     machine_load, matmul_peak_gflops, print_json, use_process_flags)
from featnet_jax.config import FeatNetConfig  # noqa: E402
from featnet_jax.errors import UserError  # noqa: E402
from featnet_jax.packing import dense_fraction, plan_tiers  # noqa: E402
from featnet_jax.training import (batch_cluster_counts, create_train_state,  # noqa: E402
                                  make_train_step)


def analytic_gflop(cfg: FeatNetConfig, clouds: int, mode: str) -> float:
    """Matmul FLOPs of forward + backward (3x forward) for all clusters of ``clouds`` clouds."""
    rows = clouds * cfg.num_clusters * cfg.nsample  # per-point rows
    clusters = clouds * cfg.num_clusters
    f = 0.0
    if mode == "full":
        widths = (3,) + tuple(cfg.detector_mlp)
        f += sum(2 * rows * a * b for a, b in zip(widths[:-1], widths[1:]))
        hw = (cfg.detector_mlp[-1],) + tuple(cfg.detector_head)
        f += sum(2 * clusters * a * b for a, b in zip(hw[:-1], hw[1:]))
    dw = (3,) + tuple(cfg.descriptor_mlp)
    f += sum(2 * rows * a * b for a, b in zip(dw[:-1], dw[1:]))
    c = cfg.descriptor_mlp[-1]
    mid = cfg.descriptor_mid
    f_concat_naive = 2 * rows * 2 * c * mid          # concat([h, pooled]) @ W as the paper
    f += f_concat_naive
    f += 2 * clusters * mid * cfg.descriptor_dim
    return 3.0 * f / 1e9


def synthetic_batch(rng: np.random.Generator, b: int, n: int) -> dict[str, np.ndarray]:
    """Road-like clouds: a ground plane, two facades and poles within a 20 m radius."""
    def cloud():
        k = n // 4
        ground = np.c_[rng.uniform(-20, 20, (k, 2)), rng.normal(0, 0.05, k)]
        wall1 = np.c_[rng.uniform(-20, 20, k), np.full(k, -8.0) + rng.normal(0, .05, k),
                      rng.uniform(0, 6, k)]
        wall2 = np.c_[rng.uniform(-20, 20, k), np.full(k, 8.0) + rng.normal(0, .05, k),
                      rng.uniform(0, 6, k)]
        poles = np.c_[rng.normal(0, 0.2, (n - 3 * k, 2)) + rng.choice([-10, 0, 10], (n - 3 * k, 1)),
                      rng.uniform(0, 4, n - 3 * k)]
        return np.concatenate([ground, wall1, wall2, poles]).astype(np.float32)
    anc = np.stack([cloud() for _ in range(b)])
    return {"anchor": anc, "positive": anc + rng.normal(0, 0.02, anc.shape).astype(np.float32),
            "negative": np.stack([cloud() for _ in range(b)]),
            "T_pos_to_anchor": np.tile(np.eye(4, dtype=np.float32), (b, 1, 1)),
            "has_pose": np.ones(b, bool)}


def plan_sample_tiers(cfg: FeatNetConfig, samples, use_pose: bool, step: int,
                      margin: float) -> tuple:
    """Tier sizes planned on the cluster counts of ``samples`` (batches other than the timed
    one, with keys 0, 1, ...), as the train loop plans them on a phase's first batches."""
    counts = np.stack([np.asarray(batch_cluster_counts(
        sb, jax.random.PRNGKey(s), cfg, use_pose)).ravel() for s, sb in enumerate(samples)])
    return plan_tiers(counts, cfg.nsample, step, margin)


def layout_batches(dataset: str, data_dir: str, b: int, n: int):
    """``batch_at(step)`` of the train loop's full-phase pipeline on a training layout."""
    from featnet_jax import train_loop
    from featnet_jax.datasets import get_dataset
    c = configs.get_config("oxford")
    c.dataset, c.data_dir, c.batch_size, c.num_points = dataset, data_dir, b, n
    pipeline = train_loop.make_pipeline(c, get_dataset(dataset, data_dir), "full")
    return lambda step: {k: np.asarray(v) for k, v in pipeline.batch_at(step).items()}


def compile_step(cfg: FeatNetConfig, mode: str, loss: str, batch, tiers=None) -> dict:
    """Compile one train step of ``cfg`` (``tiers``: clusters packed by occupancy): a ``run``
    callable, compile_s, XLA's FLOP and byte counts (GFLOP, GB)."""
    state = create_train_state(jax.random.PRNGKey(0), cfg, optax.adam(1e-5))
    step = make_train_step(cfg, mode, loss, tiers=tiers)
    key = jax.random.PRNGKey(1)
    t0 = time.perf_counter()
    compiled = step.lower(state, batch, key).compile()
    compile_s = time.perf_counter() - t0
    xla_gflop = xla_gbytes = float("nan")
    try:
        ca = compiled.cost_analysis()
        ca = ca[0] if isinstance(ca, (list, tuple)) else ca
        xla_gflop = float(ca.get("flops", float("nan"))) / 1e9
        xla_gbytes = float(ca.get("bytes accessed", float("nan"))) / 1e9
    except Exception:  # cost analysis is best effort
        pass
    holder = {"state": state}

    def run():
        holder["state"], m = compiled(holder["state"], batch, key)
        return m

    return {"run": run, "compile_s": compile_s, "xla_gflop": xla_gflop, "xla_gbytes": xla_gbytes}


def time_alternating(variants: dict[str, dict], runs: int) -> dict[str, dict]:
    """Time every variant's ``run`` ``runs`` times, interleaved (one call of each in turn, so
    that drifts of the machine's speed hit all alike), after one warm-up call each."""
    times = {name: [] for name in variants}
    cpu = {name: 0.0 for name in variants}
    last = {}
    for name, v in variants.items():
        last[name] = jax.block_until_ready(v["run"]())
    for _ in range(runs):
        for name, v in variants.items():
            c0, t0 = time.process_time(), time.perf_counter()
            last[name] = jax.block_until_ready(v["run"]())
            times[name].append(time.perf_counter() - t0)
            cpu[name] += time.process_time() - c0
    return {name: dict(v, median_s=statistics.median(times[name]), min_s=min(times[name]),
                       max_s=max(times[name]), runs=runs, cpu_s_per_step=cpu[name] / runs,
                       metrics=last[name])
            for name, v in variants.items()}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--mode", default="full", choices=["full", "pretrain"])
    ap.add_argument("--loss", default="weak", choices=["weak", "pose", "weak+pose"])
    ap.add_argument("--runs", type=int, default=5)
    ap.add_argument("--batch", type=int, default=6)
    ap.add_argument("--points", type=int, default=4096)
    ap.add_argument("--dtypes", default="float32,bfloat16",
                    help="comma-separated matmul_dtype values to time, side by side")
    ap.add_argument("--layouts", default="dense,packed",
                    help="comma-separated cluster layouts to time, side by side: dense (every "
                         "cluster nsample slots) and packed (tiers by occupancy, "
                         "featnet_jax/packing.py, planned on batches of other seeds)")
    packing = configs.get_config("oxford").packing   # the training default
    ap.add_argument("--pack_step", type=int, default=packing.step,
                    help="tier capacity step (slots)")
    ap.add_argument("--pack_margin", type=float, default=packing.margin,
                    help="tier margin, a fraction of the clusters")
    ap.add_argument("--data_dir", default="",
                    help="time batches of this training layout (e.g. experiments.make_synthetic "
                         "output) through the train loop's pipeline (configs/oxford.py sizes, "
                         "full phase): tiers planned on its batches 0-3, batch 4 timed; default: "
                         "built-in synthetic road-like clouds")
    ap.add_argument("--dataset", default="synthetic", help="reader of --data_dir")
    add_process_flags(ap)
    args = ap.parse_args()
    settings = use_process_flags(args)
    dtypes = [d for d in args.dtypes.split(",") if d]
    layouts = [x for x in args.layouts.split(",") if x]
    if args.runs < 1 or args.batch < 1 or args.points < 1:
        ap.error("--runs, --batch and --points must be positive")
    bad = [x for x in layouts if x not in ("dense", "packed")] + [
        d for d in dtypes if d not in ("float32", "bfloat16")]
    if bad or not layouts or not dtypes:
        ap.error(f"unknown or missing --layouts/--dtypes value(s): {bad}")

    if args.data_dir:   # read first: a bad folder fails before the long measurements
        try:
            batch_at = layout_batches(args.dataset, args.data_dir, args.batch, args.points)
            data_batch, data_samples = batch_at(4), [batch_at(i) for i in range(4)]
        except UserError as e:
            ap.error(f"--data_dir: {e}")

    cfg = FeatNetConfig()
    load_before = machine_load()
    peak = matmul_peak_gflops()
    # the step's widest layer as one product: detector 128 -> 256 on every point of 3B clouds
    rows = 3 * args.batch * cfg.num_clusters * cfg.nsample
    layer_rate = gemm_gflops(rows, cfg.detector_mlp[-2], cfg.detector_mlp[-1])
    if args.data_dir:
        batch, samples = data_batch, data_samples
        source = f"{args.dataset} layout {args.data_dir}, batch 4 (tiers from batches 0-3)"
    else:
        batch = synthetic_batch(np.random.default_rng(0), args.batch, args.points)
        samples = [synthetic_batch(np.random.default_rng(s), args.batch, args.points)
                   for s in (1, 2)]
        source = "built-in synthetic clouds (tiers from 2 batches of other seeds)"
    gflop = analytic_gflop(cfg, 3 * args.batch, args.mode)
    use_pose = "pose" in args.loss
    tiers, frac, counts = None, 1.0, None
    if "packed" in layouts:   # planned on other batches, as the train loop does
        tiers = plan_sample_tiers(cfg, samples, use_pose, args.pack_step, args.pack_margin)
        frac = dense_fraction(tiers, cfg.nsample)
        counts = np.asarray(batch_cluster_counts(batch, jax.random.PRNGKey(1), cfg, use_pose))
    variants = {}
    for dt in dtypes:
        for layout in layouts:
            variants[(dt, layout)] = compile_step(cfg.replace(matmul_dtype=dt), args.mode,
                                                  args.loss, batch,
                                                  tiers if layout == "packed" else None)
    res = time_alternating(variants, args.runs)
    load_after = machine_load()
    figures = {
        "benchmark": "train_step", "mode": args.mode, "loss": args.loss,
        "batch_triplets": args.batch, "points": args.points, "num_clusters": cfg.num_clusters,
        "nsample": cfg.nsample, "gflops": gflop, "matmul_peak_gflops": peak,
        "layer_gemm_gflops": layer_rate, "floor_at_layer_rate_s": gflop / layer_rate,
        "load1_before": load_before["load1"], "load1_after": load_after["load1"],
        "cpus": load_before["cpus"], "target_s": 1.2, "data": args.data_dir or "built-in",
        **settings,
    }
    if tiers is not None:
        figures.update(packed_tiers=[list(t) for t in tiers], packed_rows_fraction=frac,
                       mean_cluster_points=float(counts.mean()))
    for (dt, layout), r in res.items():
        pre = ("" if dt == "float32" else "bf16_") + ("" if layout == "dense" else "packed_")
        figures.update({pre + "median_s": r["median_s"], pre + "min_s": r["min_s"],
                        pre + "max_s": r["max_s"], pre + "runs": r["runs"],
                        pre + "compile_s": r["compile_s"],
                        pre + "cpu_s_per_step": r["cpu_s_per_step"],
                        pre + "xla_cost_gflops": r["xla_gflop"],
                        pre + "gflops_per_s": gflop / r["median_s"]})
        if layout == "packed":
            figures[pre + "ran_packed"] = float(r["metrics"]["packed"])
    for dt in dtypes:
        pre = "" if dt == "float32" else "bf16_"
        if (dt, "dense") in res and (dt, "packed") in res:
            figures[pre + "packed_over_dense"] = (res[(dt, "packed")]["median_s"]
                                                  / res[(dt, "dense")]["median_s"])
    if ("float32", "dense") in res and ("bfloat16", "dense") in res:
        figures["bf16_over_f32"] = (res[("bfloat16", "dense")]["median_s"]
                                    / res[("float32", "dense")]["median_s"])
    print(f"train step ({args.mode}, loss {args.loss}), B={args.batch} triplets x "
          f"{args.points} points, K={cfg.num_clusters}, nsample={cfg.nsample}")
    print(f"  data             {source}")
    print(f"  matmul FLOPs     {gflop:8.1f} GFLOP (paper layers, fwd+bwd, dense layout)")
    if tiers is not None:
        print(f"  packed layout    tiers {tiers}: {frac:.3f} of the "
              f"dense rows; this batch's clusters hold {counts.mean():.1f} of "
              f"{cfg.nsample} points on average")
    for (dt, layout), r in res.items():
        print(f"  matmul_dtype={dt}, {layout} layout"
              + (f" (ran packed: {bool(r['metrics']['packed'])})" if layout == "packed" else ""))
        print(f"    compile          {r['compile_s']:8.2f} s")
        print(f"    median of {r['runs']}      {r['median_s']:8.3f} s   (min {r['min_s']:.3f}, "
              f"max {r['max_s']:.3f}; target <= 1.2 s)")
        print(f"    CPU time a step  {r['cpu_s_per_step']:8.3f} s   (all threads; less sensitive "
              f"to load)")
        print(f"    achieved         {gflop / r['median_s']:8.1f} GFLOP/s (dense-layout FLOPs); "
              f"XLA cost analysis {r['xla_gflop']:.1f} GFLOP")
    for dt in dtypes:
        pre = "" if dt == "float32" else "bf16_"
        if pre + "packed_over_dense" in figures:
            print(f"  {dt}: packed / dense time {figures[pre + 'packed_over_dense']:8.2f}")
    if "bf16_over_f32" in figures:
        print(f"  bfloat16 / float32 time (dense) {figures['bf16_over_f32']:8.2f}")
    print(f"  float32 matmul peak {peak:.1f} GFLOP/s; widest layer {layer_rate:.1f} GFLOP/s as "
          f"one ({rows} x {cfg.detector_mlp[-2]}) @ ({cfg.detector_mlp[-2]} x "
          f"{cfg.detector_mlp[-1]}) product -> {gflop / layer_rate:.2f} s for the step's FLOPs "
          f"at that rate")
    print(f"  {describe_process_flags(settings)}")
    print(f"  load average     {load_before['load1']:.2f} -> {load_after['load1']:.2f} on "
          f"{load_before['cpus']} CPUs (other processes distort timings)")
    print_json(figures)


if __name__ == "__main__":
    main()
