"""Benchmark: a folder's worth of clouds of different sizes through ``detect_and_describe``,
padded to ``cloud_bucket_size(N)`` (the default) against unpadded (one compile per size), same
process.

    python benchmarks/cloud_sizes.py [--clouds 8] [--min 12000] [--max 16000] [--seed 0]

The clouds are random subsets of the 16,384-point Oxford example cloud (``../shared/data/``),
so every size is new to the process, as the scans of a raw Lidar folder are. Prints both
totals (compilation included: that is what a new size costs), the number of compiled shapes and
the ratio, then one JSON line (``padded_s``, ``unpadded_s``, ``ratio``, ``shapes_padded``,
``shapes_unpadded``, ``load1``).
"""
from __future__ import annotations

import argparse
import os
import sys
import time

sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))  # the repo
sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))

import jax  # noqa: E402
import numpy as np  # noqa: E402

import _common  # noqa: E402
from featnet_jax.config import FeatNetConfig  # noqa: E402
from featnet_jax.inference import cloud_bucket_size, detect_and_describe  # noqa: E402
from inference import get_variables, load_cloud  # noqa: E402


def main(argv=None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--clouds", type=int, default=8)
    ap.add_argument("--min", type=int, default=12000, help="fewest points of a cloud")
    ap.add_argument("--max", type=int, default=16000, help="most points of a cloud (<= 16,384)")
    ap.add_argument("--seed", type=int, default=0)
    args = ap.parse_args(argv)
    if args.clouds < 1 or not 64 <= args.min <= args.max:
        ap.error("need --clouds >= 1 and 64 <= --min <= --max")

    points = load_cloud()
    variables, config, wsrc = get_variables(FeatNetConfig(), points)
    rng = np.random.default_rng(args.seed)
    sizes = rng.integers(args.min, min(args.max, len(points)) + 1, args.clouds)
    clouds = [points[rng.permutation(len(points))[:n]].copy() for n in sizes]
    load = _common.machine_load()["load1"]
    totals = {}
    for pad in (True, False):     # padded first: its bucket shapes are never the exact sizes
        t0 = time.perf_counter()
        for c in clouds:
            _common.block(detect_and_describe(variables, c, config=config, pad=pad))
        totals[pad] = time.perf_counter() - t0
    shapes = {True: len({cloud_bucket_size(int(n)) for n in sizes}),
              False: len(set(sizes.tolist()))}
    print(f"{args.clouds} clouds of {sizes.min()}-{sizes.max()} points ({wsrc}), "
          f"load {load:.2f}")
    print(f"  padded (cloud_bucket_size) {totals[True]:4.1f} s  ({shapes[True]} compiled shapes)")
    print(f"  unpadded                {totals[False]:7.1f} s  ({shapes[False]} compiled shapes)")
    print(f"  padded / unpadded       {totals[True] / totals[False]:7.2f}")
    _common.print_json({"benchmark": "cloud_sizes", "clouds": args.clouds,
                        "sizes": sizes.tolist(), "padded_s": totals[True],
                        "unpadded_s": totals[False], "ratio": totals[True] / totals[False],
                        "shapes_padded": shapes[True], "shapes_unpadded": shapes[False],
                        "load1": load, "devices": len(jax.devices())})


if __name__ == "__main__":
    main()
