"""RANSAC speed: ours (JAX, batched hypotheses) beside Open3D's correspondence RANSAC.

    python benchmarks/ransac.py [--num_corr 1024] [--inlier_ratio 0.05] [--runs 5]

Both run exactly 10,000 iterations on the same correspondences with the same 1.0 m threshold:
the inlier ratio is low enough (default 5 %: N = log(0.01) / log(1 - 0.05^3) ~ 36,800) that the
adaptive rule never stops before the 10,000 cap. Also times the minimal-sample fit alone
(10,000 three-point fits): our closed form vs batched ``jnp.linalg.svd`` Kabsch.
Prints a readable report; the last line is one JSON object of the figures.
"""
from __future__ import annotations

import argparse
import os
import statistics
import sys
import time

import numpy as np

sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))
sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))  # for _common (a site-packages
# distribution also installs a package named `benchmarks`, so it is not imported by that name)

import jax  # noqa: E402
import jax.numpy as jnp  # noqa: E402

from featnet_jax.config import RansacConfig  # noqa: E402
from featnet_jax.geometry import make_transform, rre_deg, rte  # noqa: E402
from featnet_jax.registration import _fit_minimal, ransac  # noqa: E402

from _common import machine_load, print_json, time_fn  # noqa: E402


def make_correspondences(num: int, inlier_ratio: float, seed: int = 0):
    """Correspondences in a 60 m cube: a fraction follow a random rigid transform (0.05 m
    noise), the rest are uniform outliers. Returns src, dst (num, 3) float32 and T (4, 4)."""
    from scipy.spatial.transform import Rotation

    rng = np.random.default_rng(seed)
    T = make_transform(Rotation.random(random_state=seed).as_matrix(), rng.uniform(-5, 5, 3))
    src = rng.uniform(-30, 30, (num, 3))
    dst = src @ T[:3, :3].T + T[:3, 3] + rng.normal(scale=0.05, size=(num, 3))
    n_out = num - int(round(inlier_ratio * num))
    out = rng.permutation(num)[:n_out]
    dst[out] = rng.uniform(-30, 30, (n_out, 3))
    return src.astype(np.float32), dst.astype(np.float32), T


def time_open3d(src, dst, threshold, iterations, runs):
    import open3d as o3d

    reg = o3d.pipelines.registration
    ps = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(src.astype(np.float64)))
    pt = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(dst.astype(np.float64)))
    idx = np.arange(len(src), dtype=np.int32)
    corres = o3d.utility.Vector2iVector(np.stack([idx, idx], 1))
    # confidence ~1: Open3D's adaptive stop would need far more than `iterations` here.
    crit = reg.RANSACConvergenceCriteria(max_iteration=iterations, confidence=0.999999)
    times, result = [], None
    for _ in range(runs):
        t0 = time.perf_counter()
        result = reg.registration_ransac_based_on_correspondence(
            ps, pt, corres, threshold, reg.TransformationEstimationPointToPoint(False), 3, [],
            crit)
        times.append(time.perf_counter() - t0)
    return statistics.median(times), np.asarray(result.transformation), len(result.correspondence_set)


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--num_corr", type=int, default=1024)
    ap.add_argument("--inlier_ratio", type=float, default=0.05)
    ap.add_argument("--runs", type=int, default=5)
    ap.add_argument("--batch_size", type=int, default=RansacConfig().batch_size)
    args = ap.parse_args()

    cfg = RansacConfig(batch_size=args.batch_size)
    src, dst, T = make_correspondences(args.num_corr, args.inlier_ratio)
    n_adaptive = np.log(1 - cfg.confidence) / np.log(1 - args.inlier_ratio ** 3)
    print(f"RANSAC benchmark: {args.num_corr} correspondences, {args.inlier_ratio:.0%} inliers "
          f"(adaptive N would be {n_adaptive:,.0f} > cap {cfg.max_iterations:,}), threshold "
          f"{cfg.threshold} m, batch {cfg.batch_size}; {jax.devices()[0].platform}, "
          f"load {machine_load()}")

    s, d, key = jnp.asarray(src), jnp.asarray(dst), jax.random.key(0)
    t0 = time.perf_counter()
    compiled = ransac.lower(s, d, key, config=cfg).compile()
    compile_s = time.perf_counter() - t0
    fn = lambda: compiled(s, d, key)  # noqa: E731
    t = time_fn(fn, runs=args.runs)
    res = fn()
    ours_iters = int(res.iterations)
    assert ours_iters == cfg.max_iterations, ours_iters
    print(f"  ours:   median {t['median_s'] * 1e3:8.1f} ms over {args.runs} runs "
          f"(min {t['min_s'] * 1e3:.1f}, max {t['max_s'] * 1e3:.1f}); compile {compile_s:.2f} s; "
          f"iterations {ours_iters}, inliers {int(res.num_inliers)}, success "
          f"{bool(res.success)}, RTE {rte(np.asarray(res.transform), T):.3f} m, "
          f"RRE {rre_deg(np.asarray(res.transform), T):.3f} deg")

    o3d_s, T_o3d, o3d_inl = time_open3d(src, dst, cfg.threshold, cfg.max_iterations, args.runs)
    print(f"  Open3D: median {o3d_s * 1e3:8.1f} ms over {args.runs} runs "
          f"(registration_ransac_based_on_correspondence, {cfg.max_iterations} iterations); "
          f"inliers {o3d_inl}, RTE {rte(T_o3d, T):.3f} m, RRE {rre_deg(T_o3d, T):.3f} deg")

    # Minimal-sample fits alone: closed form (ours) vs batched SVD Kabsch.
    B = cfg.max_iterations
    rng = np.random.default_rng(1)
    tri_s = jnp.asarray(rng.normal(size=(B, 3, 3)), jnp.float32)
    tri_d = jnp.asarray(rng.normal(size=(B, 3, 3)), jnp.float32)

    @jax.jit
    def fit_closed(a, b):
        sp = lambda x, i: (x[:, i, 0], x[:, i, 1], x[:, i, 2])  # noqa: E731
        R, t, deg = _fit_minimal(*(sp(a, i) for i in range(3)), *(sp(b, i) for i in range(3)))
        return jnp.stack(R, -1), jnp.stack(t, -1), deg

    @jax.jit
    def fit_svd(a, b):
        ca, cb = a.mean(1, keepdims=True), b.mean(1, keepdims=True)
        H = jnp.einsum("bni,bnj->bij", a - ca, b - cb)
        U, _, Vt = jnp.linalg.svd(H)
        dsign = jnp.sign(jnp.linalg.det(jnp.einsum("bji,bkj->bik", Vt, U)))
        D = jnp.ones((B, 3)).at[:, 2].set(dsign)
        R = jnp.einsum("bji,bj,bkj->bik", Vt, D, U)
        return R, cb[:, 0] - jnp.einsum("bij,bj->bi", R, ca[:, 0])

    closed = time_fn(lambda: fit_closed(tri_s, tri_d), runs=args.runs)
    svd = time_fn(lambda: fit_svd(tri_s, tri_d), runs=args.runs)
    print(f"  {B} minimal fits: closed form {closed['median_s'] * 1e3:.2f} ms, batched SVD "
          f"{svd['median_s'] * 1e3:.2f} ms")

    ratio = o3d_s / t["median_s"]
    print(f"  ours is {ratio:.1f}x faster than Open3D (target: <= 100 ms for 10,000 hypotheses)")
    print_json({"median_s": t["median_s"], "min_s": t["min_s"], "compile_s": compile_s,
                "open3d_s": o3d_s, "ratio": ratio, "iterations": ours_iters,
                "num_corr": args.num_corr, "batch_size": cfg.batch_size,
                "fit_closed_form_s": closed["median_s"], "fit_svd_s": svd["median_s"],
                **machine_load()})


if __name__ == "__main__":
    main()
