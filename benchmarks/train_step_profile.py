"""Benchmark: where the packed paper-size train step spends its time (issue 20, target 3).

    python benchmarks/train_step_profile.py [--runs 5] [--mode full|pretrain]
                                            [--loss weak|pose|weak+pose] [--trace DIR] [--small]

The step of ``benchmarks/train_step.py``'s packed layout (B = 6 triplets x 4,096 points, K = 512,
nsample 64, float32; tiers planned on batches of other seeds), cut into separately jitted parts,
all timed in one run, interleaved (one call of each in turn), median of ``--runs``:

  step        (a) the whole train step, as ``train_step.py`` times it;
  clusters    (b) FPS + ball query + grouping + packing (``training.batch_clusters``,
                  ``packing.pack_clusters``): what the step does before the networks;
  forward     (c) the networks and the loss on the pre-grouped, packed clusters (no gradient);
  fwd+bwd     (d) the same under ``jax.value_and_grad`` (the parameters' gradients);
  optimizer   (e) the Adam update and the gradient norm alone;
  matmuls     (f) only the per-point layers' matrix products, as plain ``jnp.dot`` chains of
                  the same shapes on the packed row count: per layer ``Y = X W``, ``dX = G W^T``,
                  ``dW = X^T G``: the time these FLOPs take at this machine's speed at these
                  shapes (beside ``_common.matmul_peak_gflops``, the square-product peak).

XLA's cost analysis (FLOPs, bytes) of each compiled part beside it (XLA counts a loop body once,
so it undercounts FPS and the chunked layers, and both branches of the step's packed / dense
``lax.cond``), and the analytic FLOPs of the matrix products (the products the code computes:
the descriptor's concat layer as ``h @ W[:c]`` per point plus ``pooled @ W[c:]`` per cluster, half
of ``train_step.py``'s paper count of that layer). The step's first call is checked
against part (d) on the same state and batch (``metrics_difference``: loss, its terms, gradient
norm), so that the parts measure the step's own computation.
``--trace DIR`` also writes a ``jax.profiler`` trace of one call of each part (TensorBoard /
Perfetto). ``--small``: a tiny configuration for a quick smoke run (K = 32, nsample 16, B = 2,
512 points). Last line: one JSON object.
"""
from __future__ import annotations

import argparse
import os
import sys
import time

sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))  # the repo
sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))

import jax  # noqa: E402
import jax.numpy as jnp  # noqa: E402
import numpy as np  # noqa: E402
import optax  # noqa: E402

import configs  # noqa: E402
from _common import (add_process_flags, describe_process_flags, machine_load,  # noqa: E402
                     matmul_peak_gflops, memory_bandwidth_gbs, print_json,
                     use_process_flags)
from train_step import (compile_step, plan_sample_tiers, synthetic_batch,  # noqa: E402
                        time_alternating)
from featnet_jax.config import FeatNetConfig  # noqa: E402
from featnet_jax.packing import dense_fraction, pack_clusters  # noqa: E402
# the step's own pieces (training.train_step's loss_fn, packed branch, is rebuilt from them)
from featnet_jax.training import (_forward_tiers, _loss_terms, _pose_valid,  # noqa: E402
                                  batch_clusters, combined_loss, create_train_state)

#: the paper's learning rate (Adam 1e-5, configs/oxford.py), as train_step.py's state
LEARNING_RATE = 1e-5
#: --small: a tiny configuration for a smoke run (seconds to compile)
SMALL = dict(num_clusters=32, nsample=16, batch=2, points=512, peak_n=512)
#: the paper's sizes (train_step.py's defaults) and the square product of the matmul peak
FULL = dict(batch=6, points=4096, peak_n=2048)
#: the parts, in the order of the report: (key, label)
PARTS = (("step", "(a) whole train step"), ("clusters", "(b) clusters: FPS, ball query, pack"),
         ("forward", "(c) networks + loss, forward"), ("fwd_bwd", "(d) forward + backward"),
         ("optimizer", "(e) optimizer update"), ("matmuls", "(f) matmul chains alone"))


def descriptor_mid(cfg: FeatNetConfig) -> int:
    """Width of the descriptor's concat layer (as ``model.Descriptor``: 256 when d > 64)."""
    return cfg.descriptor_mid if cfg.descriptor_dim <= 64 else max(cfg.descriptor_mid, 256)


def point_chains(cfg: FeatNetConfig, mode: str) -> list[list[tuple[int, int]]]:
    """(C_in, C_out) of the per-point products of each network, in order: the detector's MLP
    (full mode only), the descriptor's MLP then its concat layer's per-point half
    (``h @ W[:c]``, model.Descriptor)."""
    chains = []
    if mode == "full":
        widths = (3,) + tuple(cfg.detector_mlp)
        chains.append(list(zip(widths[:-1], widths[1:])))
    widths = (3,) + tuple(cfg.descriptor_mlp)
    chains.append(list(zip(widths[:-1], widths[1:]))
                  + [(cfg.descriptor_mlp[-1], descriptor_mid(cfg))])
    return chains


def cluster_products(cfg: FeatNetConfig, mode: str) -> list[tuple[int, int]]:
    """(C_in, C_out) of the per-cluster products (one row per cluster): the detector's head MLP
    and its attention / orientation heads (full mode), the descriptor's pooled half of the concat
    layer and its output layer."""
    out = []
    if mode == "full":
        widths = (cfg.detector_mlp[-1],) + tuple(cfg.detector_head)
        out += list(zip(widths[:-1], widths[1:])) + [(cfg.detector_head[-1], 1),
                                                     (cfg.detector_head[-1], 2)]
    mid = descriptor_mid(cfg)
    return out + [(cfg.descriptor_mlp[-1], mid), (mid, cfg.descriptor_dim)]


def product_gflop(shapes, rows: int) -> float:
    """Forward FLOPs (GFLOP) of ``rows``-row products of the (C_in, C_out) ``shapes``."""
    return sum(2.0 * rows * a * b for a, b in shapes) / 1e9


def packed_flops(cfg: FeatNetConfig, mode: str, rows: int, clusters: int) -> dict[str, float]:
    """GFLOP of the networks' matrix products on ``rows`` packed rows and ``clusters`` clusters:
    ``point`` (per-point, forward + dx + dW: 3x the forward), ``forward`` (all products, forward
    only), ``total`` (all products, 3x forward), ``recompute`` (the pooled last layers' forward
    that ``layers.pooled_dense`` recomputes in the backward pass)."""
    point = product_gflop([s for c in point_chains(cfg, mode) for s in c], rows)
    cluster = product_gflop(cluster_products(cfg, mode), clusters)
    recompute = product_gflop([c[-1] for c in point_chains(cfg, mode)], rows)
    return {"point": 3.0 * point, "forward": point + cluster, "total": 3.0 * (point + cluster),
            "recompute": recompute}


def chain_products(x0: jax.Array, kernels: list[jax.Array]):
    """Plain products of one network's per-point layers: forward ``Y_l = Y_{l-1} W_l`` from
    ``x0 (R, C_0)``, then backward from ``G_L = Y_L``: ``dW_l = Y_{l-1}^T G_l``,
    ``G_{l-1} = G_l W_l^T``. Returns (dX_0 (R, C_0), [dW_l (C_in, C_out)]): every product is
    used, none is dead code."""
    acts = [x0]
    for w in kernels:
        acts.append(jnp.dot(acts[-1], w))
    g, grads = acts[-1], []
    for x, w in zip(reversed(acts[:-1]), reversed(kernels)):
        grads.append(jnp.dot(x.T, g))
        g = jnp.dot(g, w.T)
    return g, grads


def matmul_inputs(chains, rows: int, key: jax.Array):
    """Random inputs of :func:`chain_products` for each chain: ``x0 (rows, C_0)`` and kernels
    scaled by ``1 / sqrt(C_in)`` (activations stay of unit size)."""
    out = []
    for i, chain in enumerate(chains):
        k0, *ks = jax.random.split(jax.random.fold_in(key, i), len(chain) + 1)
        x0 = jax.random.normal(k0, (rows, chain[0][0]), jnp.float32)
        ws = [jax.random.normal(k, (a, b), jnp.float32) / np.sqrt(a)
              for k, (a, b) in zip(ks, chain)]
        out.append((x0, ws))
    return out


def xla_cost(compiled) -> tuple[float, float]:
    """(GFLOP, GB accessed) of XLA's cost analysis of a compiled function (NaN when missing)."""
    try:
        ca = compiled.cost_analysis()
        ca = ca[0] if isinstance(ca, (list, tuple)) else ca
        return (float(ca.get("flops", float("nan"))) / 1e9,
                float(ca.get("bytes accessed", float("nan"))) / 1e9)
    except Exception:  # cost analysis is best effort
        return float("nan"), float("nan")


def compiled_part(fn, *args) -> dict:
    """``fn`` jitted and compiled for ``args``: a ``run`` callable, compile_s, XLA's costs."""
    t0 = time.perf_counter()
    compiled = jax.jit(fn).lower(*args).compile()
    compile_s = time.perf_counter() - t0
    gflop, gbytes = xla_cost(compiled)
    return {"run": lambda: compiled(*args), "compile_s": compile_s, "xla_gflop": gflop,
            "xla_gbytes": gbytes}


def make_parts(cfg: FeatNetConfig, mode: str, loss: str, batch, tiers, key) -> tuple[dict, dict]:
    """The separately compiled parts (b)-(f) of the packed step on ``batch`` and ``key``, and
    what they computed: {'clusters' (part (b)'s output), 'metrics' (the loss and its scalars
    from part (d), on the initial state), 'rows' (packed rows)}."""
    terms = _loss_terms("train_step_profile", cfg, mode, loss)
    use_pose = terms[1]
    use_detector = mode == "full"
    b = batch["anchor"].shape[0]
    state = create_train_state(jax.random.PRNGKey(0), cfg, optax.adam(LEARNING_RATE))

    def clusters_fn(batch, key):
        c = batch_clusters(batch, key, cfg, use_pose)
        ns = c["grouped"].shape[-2]
        packed, order, fits = pack_clusters(c["grouped"].reshape(-1, ns, 3),
                                            c["counts"].reshape(-1), tiers)
        return dict(c, tiers=packed, order=order, fits=fits)

    def loss_fn(params, batch_stats, batch, c):
        """train_step's loss_fn on the packed layout, from the grouped clusters ``c``."""
        counts = c["counts"]
        valid = _pose_valid(batch, counts, b, cfg) if use_pose else None
        (att, _, desc), upd = state.apply_fn(
            {"params": params, "batch_stats": batch_stats}, c["tiers"], use_detector,
            method=lambda m, t, u: _forward_tiers(m, t, c["order"], c["grouped"], counts, u),
            mutable=["batch_stats"])
        total, metrics = combined_loss(att, desc, c["centres"][:b], valid, counts[b:2 * b] > 0,
                                       cfg, terms)
        return total, (metrics, upd["batch_stats"])

    def fwd_bwd_fn(params, batch_stats, batch, c):
        return jax.value_and_grad(loss_fn, has_aux=True)(params, batch_stats, batch, c)

    def optimizer_fn(state, grads, new_stats):
        return (state.apply_gradients(grads=grads, batch_stats=new_stats),
                optax.tree.norm(grads))

    def matmuls_fn(inputs):
        return [chain_products(x0, ws) for x0, ws in inputs]

    parts = {"clusters": compiled_part(clusters_fn, batch, key)}
    clusters = jax.block_until_ready(parts["clusters"]["run"]())
    args = (state.params, state.batch_stats, batch, clusters)
    parts["forward"] = compiled_part(loss_fn, *args)
    parts["fwd_bwd"] = compiled_part(fwd_bwd_fn, *args)
    (total, (metrics, new_stats)), grads = jax.block_until_ready(parts["fwd_bwd"]["run"]())
    parts["optimizer"] = compiled_part(optimizer_fn, state, grads, new_stats)
    rows = int(clusters["tiers"].rows.shape[0])
    inputs = matmul_inputs(point_chains(cfg, mode), rows, jax.random.PRNGKey(2))
    parts["matmuls"] = compiled_part(matmuls_fn, inputs)
    metrics = {k: float(v) for k, v in dict(metrics, loss=total,
                                             grad_norm=optax.tree.norm(grads)).items()}
    return parts, {"clusters": clusters, "metrics": metrics, "rows": rows}


def metric_difference(step: dict[str, float], part: dict[str, float]) -> float:
    """Largest relative difference between the scalars both metric dicts hold (the loss and its
    terms: ``d_pos``, ``d_neg``, ``attention_mean``, ...), relative to ``max(|x|, 1)``."""
    common = sorted(set(step) & set(part))
    if not common:
        raise ValueError("train_step_profile: the step and part (d) share no metric")
    return max(abs(step[k] - part[k]) / max(abs(step[k]), 1.0) for k in common)


def write_trace(parts: dict, trace_dir: str) -> None:
    """One call of each part under ``jax.profiler.trace`` (each in a named annotation)."""
    with jax.profiler.trace(trace_dir):
        for name, p in parts.items():
            with jax.profiler.TraceAnnotation(f"part_{name}"):
                jax.block_until_ready(p["run"]())


def conclusions(res: dict, flops: dict, peak: float, bandwidth: float) -> dict[str, float]:
    """The figures of issue 20 target 3: the packed FLOPs' floor at the peak, the step's ratio
    to it, the part of the step outside the matrix products, and the time XLA's bytes of the
    parts (b) + (d) + (e) take at the measured memory ``bandwidth`` (GB/s): a second floor, for
    the memory-bound work."""
    step, mm = res["step"]["median_s"], res["matmuls"]["median_s"]
    part_bytes = sum(res[k]["xla_gbytes"] for k in ("clusters", "fwd_bwd", "optimizer"))
    parts_sum = sum(res[k]["median_s"] for k in ("clusters", "fwd_bwd", "optimizer"))
    floor = flops["total"] / peak
    return {
        "floor_at_peak_s": floor, "step_over_floor": step / floor,
        "floor_with_recompute_s": (flops["total"] + flops["recompute"]) / peak,
        "point_floor_at_peak_s": flops["point"] / peak,
        "matmuls_gflops_per_s": flops["point"] / mm, "matmuls_over_peak_time": mm / (
            flops["point"] / peak),
        "step_over_matmuls": step / mm, "outside_matmuls_s": step - mm,
        "outside_matmuls_share": 1.0 - mm / step,
        "networks_outside_matmuls_s": res["fwd_bwd"]["median_s"] - mm,
        "parts_sum_s": parts_sum, "parts_sum_over_step": parts_sum / step,
        "memory_bandwidth_gbs": bandwidth, "parts_xla_gbytes": part_bytes,
        "bytes_at_bandwidth_s": part_bytes / bandwidth,
    }


def report(args, cfg, tiers, rows, res, flops, peak, bandwidth, c, losses, settings,
           loads) -> None:
    """The readable report (before the JSON line)."""
    g = cfg.num_clusters * 3 * args.batch
    print(f"packed train step profile ({args.mode}, loss {args.loss}), B={args.batch} triplets x "
          f"{args.points} points, K={cfg.num_clusters}, nsample={cfg.nsample}, float32"
          + (" [--small]" if args.small else ""))
    print(f"  tiers {tiers}: {rows} rows = {rows / (g * cfg.nsample):.3f} of the dense "
          f"{g * cfg.nsample}; the batch fits the tiers: {bool(c['fits'])}")
    print(f"  the step's first loss {losses[0]:.6g}; its metrics against part (d)'s on the same "
          f"state and batch: largest difference {losses[1]:.1e} (the same function)")
    mm_gflop = {"step": flops["total"], "forward": flops["forward"], "fwd_bwd": flops["total"],
                "matmuls": flops["point"]}
    step = res["step"]["median_s"]
    print(f"  {'part':38s} {'median s':>9s} {'of (a)':>7s} {'mm GFLOP':>9s} {'GFLOP/s':>8s} "
          f"{'XLA GFLOP':>10s} {'XLA GB':>7s} {'compile s':>9s}")
    for key, label in PARTS:
        r = res[key]
        mf = mm_gflop.get(key)
        mm = (f"{mf:9.2f} {mf / r['median_s']:8.1f}" if mf else f"{'-':>9s} {'-':>8s}")
        print(f"  {label:38s} {r['median_s']:9.3f} {r['median_s'] / step:7.2f} {mm} "
              f"{r['xla_gflop']:10.2f} {r['xla_gbytes']:7.2f} {r['compile_s']:9.1f}")
    k = conclusions(res, flops, peak, bandwidth)
    print(f"  matmul peak (square {args.peak_n}^3 product) {peak:.1f} GFLOP/s; memory bandwidth "
          f"(streaming x * a + b) {bandwidth:.1f} GB/s")
    print(f"  floor: the packed step's {flops['total']:.2f} GFLOP of matrix products (fwd + 2x "
          f"bwd) at the peak = {k['floor_at_peak_s']:.3f} s; the step is "
          f"{k['step_over_floor']:.2f}x that floor (target <= 2x); "
          f"{k['floor_with_recompute_s']:.3f} s with the pooled layers' recomputed forward "
          f"(+{flops['recompute']:.2f} GFLOP)")
    print(f"  the per-point products alone (f): {res['matmuls']['median_s']:.3f} s = "
          f"{k['matmuls_gflops_per_s']:.1f} GFLOP/s, {k['matmuls_over_peak_time']:.2f}x their "
          f"time at the peak (the cost of these shapes)")
    print(f"  outside the matrix products: {k['outside_matmuls_s']:.3f} s = "
          f"{k['outside_matmuls_share']:.0%} of the step (a faster matmul kernel cannot remove "
          f"it): clusters {res['clusters']['median_s']:.3f} s, optimizer "
          f"{res['optimizer']['median_s']:.3f} s, the networks' other work "
          f"{k['networks_outside_matmuls_s']:.3f} s ((d) - (f))")
    print(f"  (b) + (d) + (e) = {k['parts_sum_s']:.3f} s = {k['parts_sum_over_step']:.2f}x (a)")
    print(f"  their memory traffic (XLA's bytes accessed) {k['parts_xla_gbytes']:.2f} GB at "
          f"{bandwidth:.1f} GB/s = {k['bytes_at_bandwidth_s']:.3f} s: with the FLOP floor, "
          f"{k['floor_at_peak_s'] + k['bytes_at_bandwidth_s']:.3f} s if the two never overlap")
    print(f"  {describe_process_flags(settings)}")
    print(f"  load average     {loads[0]['load1']:.2f} -> {loads[1]['load1']:.2f} on "
          f"{loads[0]['cpus']} CPUs (other processes distort timings)")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--mode", default="full", choices=["full", "pretrain"])
    ap.add_argument("--loss", default="weak", choices=["weak", "pose", "weak+pose"])
    ap.add_argument("--runs", type=int, default=5)
    ap.add_argument("--trace", default="", metavar="DIR",
                    help="also write a jax.profiler trace of one call of each part to DIR")
    ap.add_argument("--small", action="store_true",
                    help=f"tiny sizes for a smoke run ({SMALL})")
    add_process_flags(ap)
    args = ap.parse_args()
    if args.runs < 1:
        ap.error("--runs must be positive")
    settings = use_process_flags(args)
    sizes = SMALL if args.small else FULL
    args.batch, args.points, args.peak_n = sizes["batch"], sizes["points"], sizes["peak_n"]
    cfg = FeatNetConfig()
    if args.small:
        cfg = cfg.replace(num_clusters=SMALL["num_clusters"], nsample=SMALL["nsample"])
    packing = configs.get_config("oxford").packing   # the training default, as train_step.py

    load_before = machine_load()
    peak = matmul_peak_gflops(args.peak_n)
    bandwidth = memory_bandwidth_gbs(16 if args.small else 256)
    batch = synthetic_batch(np.random.default_rng(0), args.batch, args.points)
    samples = [synthetic_batch(np.random.default_rng(s), args.batch, args.points) for s in (1, 2)]
    use_pose = "pose" in args.loss
    tiers = plan_sample_tiers(cfg, samples, use_pose, packing.step, packing.margin)
    key = jax.random.PRNGKey(1)
    parts, fed = make_parts(cfg, args.mode, args.loss, batch, tiers, key)
    step = compile_step(cfg, args.mode, args.loss, batch, tiers)
    # the step's first call: the same initial state, batch and key as parts (c) and (d)
    first = {k: float(v) for k, v in step["run"]().items()}
    first_loss, loss_diff = first["loss"], metric_difference(first, fed["metrics"])
    variants = {"step": step, **parts}
    res = time_alternating(variants, args.runs)
    if args.trace:
        write_trace(variants, args.trace)
    load_after = machine_load()

    g = 3 * args.batch * cfg.num_clusters
    flops = packed_flops(cfg, args.mode, fed["rows"], g)
    c = fed["clusters"]
    report(args, cfg, tiers, fed["rows"], res, flops, peak, bandwidth, c, (first_loss, loss_diff),
           settings, (load_before, load_after))
    figures = {
        "benchmark": "train_step_profile", "small": args.small, "mode": args.mode,
        "loss": args.loss, "runs": args.runs, "batch_triplets": args.batch,
        "points": args.points, "num_clusters": cfg.num_clusters, "nsample": cfg.nsample,
        "packed_tiers": [list(t) for t in tiers], "packed_rows": fed["rows"],
        "packed_rows_fraction": dense_fraction(tiers, cfg.nsample),
        "fits_tiers": bool(c["fits"]), "ran_packed": float(res["step"]["metrics"]["packed"]),
        "metrics_difference": loss_diff, "first_loss": first_loss, "matmul_peak_gflops": peak,
        "packed_gflop": flops["total"], "point_gflop": flops["point"],
        "forward_gflop": flops["forward"], "recompute_gflop": flops["recompute"],
        "load1_before": load_before["load1"], "load1_after": load_after["load1"],
        "cpus": load_before["cpus"], "trace_dir": args.trace, **settings,
        **conclusions(res, flops, peak, bandwidth),
    }
    for key_, _ in PARTS:
        r = res[key_]
        figures.update({f"{key_}_median_s": r["median_s"], f"{key_}_min_s": r["min_s"],
                        f"{key_}_max_s": r["max_s"], f"{key_}_compile_s": r["compile_s"],
                        f"{key_}_share": r["median_s"] / res["step"]["median_s"],
                        f"{key_}_xla_gflop": r["xla_gflop"],
                        f"{key_}_xla_gbytes": r["xla_gbytes"]})
    print_json(figures)


if __name__ == "__main__":
    main()
