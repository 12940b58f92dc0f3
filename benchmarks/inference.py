"""Speed of ``detect_and_describe`` on the 16,384-point Oxford example cloud, beside Open3D.

    python benchmarks/inference.py [--runs 7] [--no-open3d] [--dtypes float32,bfloat16]

Reports, for each ``matmul_dtype`` (float32, and bfloat16 mixed precision), the compile time
(first call) apart from the median of ``--runs`` calls after it and the achieved GFLOP/s of the
matrix products beside this machine's matmul peak of that type measured in the same run, then
Open3D's time for normals + ISS keypoints + FPFH (r = 2 m) on the same cloud and the ratios, and
the load average (other processes distort timings). The last line is one JSON object (the
float32 figures under the plain keys, bfloat16 ones with a ``bf16_`` prefix).
Weights: the packaged default weights when present, else random ones (timing does not depend on
the values).
"""
from __future__ import annotations

import argparse
import os
import sys
import time

import numpy as np

_ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
sys.path.insert(0, _ROOT)
sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))

import jax  # noqa: E402
import jax.numpy as jnp  # noqa: E402

import _common  # noqa: E402
from featnet_jax.config import FeatNetConfig  # noqa: E402
from featnet_jax.inference import detect_and_describe  # noqa: E402
from featnet_jax.model import FeatNet  # noqa: E402

CLOUD = os.path.join(_ROOT, "..", "shared", "data", "3dfeatnet_example", "oxford_270.bin")


def load_cloud(path: str = CLOUD) -> np.ndarray:
    if not os.path.exists(path):
        sys.exit(f"benchmarks/inference.py: example cloud not found: {os.path.normpath(path)} "
                 f"(expected ../shared/data/3dfeatnet_example/ beside the repository)")
    return np.fromfile(path, np.float32).reshape(-1, 6)[:, :3].copy()


def get_variables(config: FeatNetConfig, points: np.ndarray):
    """(variables, config, source): the packaged default weights if available (with their
    config), else random weights with BN statistics of real clusters."""
    try:
        from featnet_jax.pretrained import load_default
        variables, cfg = load_default()
        return variables, cfg.replace(chunk_size=config.chunk_size), "default weights"
    except Exception:  # noqa: BLE001 - fall back to random weights
        pass
    net = FeatNet(config)
    x = jnp.asarray(points[: 64 * config.nsample].reshape(64, config.nsample, 3))
    x = (x - x[:, :1]) / config.radius

    @jax.jit
    def init(key, x):
        v = net.init(key, x, False)
        _, upd = net.apply(v, x, True, mutable=["batch_stats"])
        return {"params": v["params"], "batch_stats": upd["batch_stats"]}

    return init(jax.random.PRNGKey(0), x), config, "random weights"


def matmul_flops(n: int, config: FeatNetConfig) -> float:
    """FLOPs of the matrix products: detector on every ``detector_stride``-th of the n points
    with ``detector_nsample`` samples (0: ``nsample``), descriptor on M clusters."""
    ns = config.nsample
    n = -(-n // config.detector_stride)
    widths = (3,) + tuple(config.detector_mlp)
    det = sum(a * b for a, b in zip(widths[:-1], widths[1:])) * (config.detector_nsample or ns)
    head = (config.detector_mlp[-1],) + tuple(config.detector_head)
    det += sum(a * b for a, b in zip(head[:-1], head[1:])) + config.detector_head[-1] * 3
    dw = (3,) + tuple(config.descriptor_mlp)
    mid = config.descriptor_mid if config.descriptor_dim <= 64 else max(config.descriptor_mid, 256)
    desc = (sum(a * b for a, b in zip(dw[:-1], dw[1:])) + dw[-1] * mid) * ns
    desc += dw[-1] * mid + mid * config.descriptor_dim
    return 2.0 * (n * det + config.max_keypoints * desc)


def time_open3d(points: np.ndarray, runs: int) -> float:
    from featnet_jax.evaluation.baselines import (estimate_normals, fpfh_descriptors,
                                                  iss_keypoints)

    def run():
        normals = estimate_normals(points)
        idx = iss_keypoints(points, np.random.default_rng(0), max_keypoints=1024)
        return fpfh_descriptors(points, idx, normals)

    run()
    times = []
    for _ in range(runs):
        t0 = time.perf_counter()
        run()
        times.append(time.perf_counter() - t0)
    return float(np.median(times))


def main(argv=None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--runs", type=int, default=7)
    ap.add_argument("--no-open3d", action="store_true", help="skip the Open3D baseline")
    ap.add_argument("--chunk-size", type=int, default=FeatNetConfig().chunk_size)
    ap.add_argument("--dtypes", default="float32,bfloat16",
                    help="comma-separated matmul_dtype values to time, side by side")
    ap.add_argument("--detector_work", default="32:1,0:2,32:2",
                    help="comma-separated detector_nsample:detector_stride settings timed in "
                         "float32 beside the default 0:1 (issue 20's less-work options); "
                         "'' for none")
    _common.add_process_flags(ap)
    args = ap.parse_args(argv)
    settings = _common.use_process_flags(args)
    dtypes = [d for d in args.dtypes.split(",") if d]

    points = load_cloud()
    variables, config, wsrc = get_variables(FeatNetConfig(chunk_size=args.chunk_size), points)
    pts = jnp.asarray(points)
    load_before = _common.machine_load()["load1"]
    flops = matmul_flops(len(points), config)
    # the detector's widest layer on one tile of centres (128 centres x nsample points)
    tile_rows = 128 * config.nsample
    rows = {}
    for dt in dtypes:
        cfg = config.replace(matmul_dtype=dt)
        peak = _common.matmul_peak_gflops(dtype=dt)
        layer_rate = _common.gemm_gflops(tile_rows, config.detector_mlp[-2],
                                         config.detector_mlp[-1], runs=20, dtype=dt)
        t = _common.time_fn(lambda: detect_and_describe(variables, pts, config=cfg),
                            runs=args.runs)
        feats = detect_and_describe(variables, pts, config=cfg)
        rows[dt] = dict(t=t, peak=peak, layer_rate=layer_rate, num_valid=int(feats.num_valid),
                        compile_s=t["first_s"] - t["median_s"],
                        gflops=flops / t["median_s"] / 1e9)
    work = {}
    for item in [w for w in args.detector_work.split(",") if w]:
        ds, st = (int(x) for x in item.split(":"))
        cfg = config.replace(detector_nsample=ds, detector_stride=st)
        t = _common.time_fn(lambda: detect_and_describe(variables, pts, config=cfg),
                            runs=args.runs)
        work[item] = dict(t=t, gflop=matmul_flops(len(points), cfg) / 1e9)
    o3d_s = None if args.no_open3d else time_open3d(points, max(3, args.runs // 2))
    load_after = _common.machine_load()["load1"]

    print(f"detect_and_describe on {os.path.basename(CLOUD)}: {len(points)} points, {wsrc}, "
          f"M = {config.max_keypoints}, chunk_size = {config.chunk_size}; "
          f"matrix products {flops / 1e9:.1f} GFLOP")
    for dt, r in rows.items():
        t = r["t"]
        print(f"  matmul_dtype={dt}")
        print(f"    valid keypoints          {r['num_valid']}")
        print(f"    compile (first call - median)  {r['compile_s']:8.3f} s")
        print(f"    median of {args.runs} runs       {t['median_s']:8.3f} s "
              f"(min {t['min_s']:.3f}, max {t['max_s']:.3f}; target <= 0.45 s)")
        print(f"    matrix products at       {r['gflops']:8.1f} GFLOP/s ({dt} matmul peak measured "
              f"now: {r['peak']:.1f} GFLOP/s, floor {flops / 1e9 / r['peak']:.3f} s)")
        print(f"    widest layer on a tile   {r['layer_rate']:8.1f} GFLOP/s as one ({tile_rows} x "
              f"{config.detector_mlp[-2]}) @ ({config.detector_mlp[-2]} x "
              f"{config.detector_mlp[-1]}) product -> {flops / 1e9 / r['layer_rate']:.3f} s at "
              f"that rate")
        if o3d_s is not None:
            print(f"    ratio ours / Open3D      {t['median_s'] / o3d_s:8.2f}")
    for item, r in work.items():
        base = rows.get("float32", {}).get("t", {}).get("median_s")
        print(f"  float32, detector_nsample:detector_stride = {item} ({r['gflop']:.1f} GFLOP): "
              f"median {r['t']['median_s']:.3f} s"
              + (f", / default {r['t']['median_s'] / base:.2f}" if base else "")
              + (f", / Open3D {r['t']['median_s'] / o3d_s:.2f}" if o3d_s else ""))
    if "float32" in rows and "bfloat16" in rows:
        print(f"  bfloat16 / float32 time  {rows['bfloat16']['t']['median_s'] / rows['float32']['t']['median_s']:8.2f}")
    if o3d_s is not None:
        print(f"  Open3D normals + ISS + FPFH (r = 2 m)  {o3d_s:8.3f} s")
    print(f"  {_common.describe_process_flags(settings)}")
    print(f"  load average (1 min) before {load_before:.2f}, after {load_after:.2f} "
          f"on {os.cpu_count()} CPUs; jax {jax.__version__} on {jax.devices()[0].platform}")
    out = {"gflop": round(flops / 1e9, 2), "num_points": len(points),
           "open3d_s": None if o3d_s is None else round(o3d_s, 4),
           "load1_before": load_before, "load1_after": load_after, "weights": wsrc,
           **settings}
    for dt, r in rows.items():
        pre = "" if dt == "float32" else "bf16_"
        t = r["t"]
        out.update({
            pre + "median_s": round(t["median_s"], 4), pre + "min_s": round(t["min_s"], 4),
            pre + "compile_s": round(r["compile_s"], 3),
            pre + "ratio": None if o3d_s is None else round(t["median_s"] / o3d_s, 3),
            pre + "gflops": round(r["gflops"], 1), pre + "matmul_peak_gflops": round(r["peak"], 1),
            pre + "layer_gemm_gflops": round(r["layer_rate"], 1),
            pre + "floor_at_layer_rate_s": round(flops / 1e9 / r["layer_rate"], 3),
            pre + "num_valid": r["num_valid"]})
    for item, r in work.items():
        key = "work_" + item.replace(":", "_")
        out[key + "_median_s"] = round(r["t"]["median_s"], 4)
        out[key + "_ratio"] = None if o3d_s is None else round(r["t"]["median_s"] / o3d_s, 3)
    if "float32" in rows and "bfloat16" in rows:
        out["bf16_over_f32"] = round(rows["bfloat16"]["t"]["median_s"]
                                     / rows["float32"]["t"]["median_s"], 3)
    _common.print_json(out)


if __name__ == "__main__":
    main()
