"""Benchmark: ``register``'s stages on raw Lidar scans of ~16k, ~70k and ~130k points, with the
default preparation (VoxelGrid 0.2 m, at most 16,384 points; featnet_jax.preparation).

    python benchmarks/raw_clouds.py [--data_dir DATA] [--frames 0,3] [--seed 0]

The pair: two raw spinning 64-beam scans (4-column ``.bin``, ~127k points) a few metres apart,
frames ``--frames`` of ``DATA/kitti/sequences/00/velodyne`` of a synthetic dataset
(experiments.make_synthetic) or, without ``--data_dir``, made here by the simulator (one small
world, the KITTI sensor). The ~70k and ~16k clouds are seeded random subsets of the same scans
(fewer points of the same scene, as a sparser sensor gives). Every size is registered once to
compile and once timed; prints the per-stage seconds side by side with the ratio to the 16k
cloud, then one JSON line.
"""
from __future__ import annotations

import argparse
import json
import os
import sys
import time

sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))  # the repo
sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))

import numpy as np  # noqa: E402

import _common  # noqa: E402
from featnet_jax.pipeline import register  # noqa: E402
from featnet_jax.preparation import load_points  # noqa: E402
from featnet_jax.pretrained import load_model  # noqa: E402

#: Raw point counts of the three clouds (the largest: the whole scan when it has fewer).
SIZES = (16_000, 70_000, 130_000)
STAGES = ("prepare", "features_src", "features_tgt", "ransac")


def simulated_scans(seed: int, frames: tuple[int, ...]) -> list[np.ndarray]:
    """Raw scans (sensor frame, (M, 3) float64) of the simulator's spinning sensor at
    ``frames`` (10 Hz, ~10 m/s) of one drive through a small world."""
    # lazy: the simulator is needed only without --data_dir
    from featnet_jax.sim.sensors import Scene, Spinning
    from featnet_jax.sim.trajectory import make_drive
    from featnet_jax.sim.world import build_world

    margin, route = 60.0, 120.0
    rng = np.random.default_rng(seed)
    world = build_world(seed, route, margin)
    scene = Scene({**world.static, **world.traversal_meshes(rng)})
    drive = make_drive(world, rng, margin, margin + route, 10.0, speed_range=(8.0, 12.0))
    sensor = Spinning()
    return [np.asarray(sensor.scan(scene, drive.poses[f], rng)[0], np.float64) for f in frames]


def main(argv=None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--data_dir", default=None, help="synthetic dataset with kitti/ scans")
    ap.add_argument("--frames", default="0,3", help="the two frames of the pair")
    ap.add_argument("--seed", type=int, default=0)
    args = ap.parse_args(argv)
    frames = tuple(int(f) for f in args.frames.split(","))
    if args.data_dir:
        velo = os.path.join(args.data_dir, "kitti", "sequences", "00", "velodyne")
        scans = [load_points(os.path.join(velo, f"{f:06d}.bin"), 4) for f in frames]
        source = velo
    else:
        scans = simulated_scans(args.seed, frames)
        source = "simulator"
    variables, config, wname = load_model()
    rng = np.random.default_rng(args.seed)
    rows = {}
    for n in SIZES:
        pair = [s[np.sort(rng.permutation(len(s))[:n])] for s in scans]
        register(*pair, variables, config, seed=args.seed)                 # compile
        t0 = time.perf_counter()
        r = register(*pair, variables, config, seed=args.seed)
        total = time.perf_counter() - t0
        rows[n] = {"points": len(pair[0]), **{k: r.timing_s[k] for k in STAGES},
                   "total": total, "prepared": len(r.points_src),
                   "inliers": r.num_inliers, "success": r.success}
    base = rows[SIZES[0]]
    print(f"register's stages on raw scans ({source}, frames {frames}; weights: {wname}; "
          f"default preparation), seconds (ratio to the {base['points']}-point cloud):")
    print(f"  {'raw points':>10} {'prepared':>8} " + " ".join(f"{k:>18}" for k in
                                                                 (*STAGES, "total")))
    for n, row in rows.items():
        cells = " ".join(f"{row[k]:8.3f} ({row[k] / max(base[k], 1e-9):5.2f}x)"
                         for k in (*STAGES, "total"))
        print(f"  {row['points']:10d} {row['prepared']:8d} {cells}   inliers {row['inliers']}"
              f"{'' if row['success'] else ' (not trusted)'}")
    print(f"  load average: {_common.machine_load()}")
    _common.print_json({"rows": {str(k): v for k, v in rows.items()}, "source": source,
                        "load": _common.machine_load()})


if __name__ == "__main__":
    main()
