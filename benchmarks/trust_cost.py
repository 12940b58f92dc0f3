"""What the trust checks of featnet_jax/verification.py cost inside ``register`` (issue 26: under
20 % of its compute), measured side by side in one run: every stage of ``pipeline.register`` on
the built-in demo pair and, where ../shared is present, the real Oxford example pair; compiled
first, then the median of ``--runs`` warm runs per stage.

    python benchmarks/trust_cost.py [--runs 5] [--example_dir ../shared/data/3dfeatnet_example] \
        [--scan_pair A.bin B.bin]

``--scan_pair``: two raw scans in their sensor frames (e.g. of ``make_drive``), whose viewpoints
``register`` finds, so that the free-space check runs (the demo and Oxford clouds are not single
scans seen from their frames' origins: no free-space check there).

Prints one row per pair: each stage's median seconds, the checks (``distinct_mode`` +
``dense_check``, ``free_space`` when both viewpoints are known) and their share of the whole;
the last line is one JSON object.
"""
from __future__ import annotations

import argparse
import json
import os
import sys

sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))  # the repo

import numpy as np  # noqa: E402

from featnet_jax import pipeline  # noqa: E402
from featnet_jax.preparation import load_points  # noqa: E402
from featnet_jax.pretrained import load_default  # noqa: E402

#: The stages of ``PairRegistration.timing_s`` that are the trust checks.
CHECKS = ("distinct_mode", "dense_check", "free_space")


def pairs(example_dir: str, scan_pair=None) -> dict[str, tuple[np.ndarray, np.ndarray]]:
    from featnet_jax.sim.demo import demo_pair   # the simulator only for the built-in pair

    src, tgt, _ = demo_pair(0)
    out = {"demo pair (simulated)": (src, tgt)}
    a, b = (os.path.join(example_dir, f) for f in ("oxford_270.bin", "oxford_456.bin"))
    if os.path.isfile(a) and os.path.isfile(b):
        out["real Oxford pair"] = (load_points(a), load_points(b))
    else:
        print(f"({example_dir} not found: the real pair is left out)")
    if scan_pair:
        out["raw scan pair"] = tuple(load_points(p) for p in scan_pair)
    return out


def main(argv=None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--runs", type=int, default=5)
    ap.add_argument("--example_dir", default=os.path.join(
        os.path.dirname(os.path.dirname(os.path.abspath(__file__))), "..", "shared", "data",
        "3dfeatnet_example"))
    ap.add_argument("--scan_pair", nargs=2, default=None, metavar=("A", "B"))
    args = ap.parse_args(argv)
    variables, config = load_default()
    figures = {}
    for name, (src, tgt) in pairs(args.example_dir, args.scan_pair).items():
        pipeline.register(src, tgt, variables, config)          # compile
        runs = [pipeline.register(src, tgt, variables, config).timing_s
                for _ in range(args.runs)]
        med = {k: float(np.median([r[k] for r in runs])) for k in runs[0]}
        total = sum(med.values())
        checks = sum(med.get(k, 0.0) for k in CHECKS)   # free_space: with both viewpoints
        figures[name] = {"median_s": med, "checks_s": checks, "total_s": total,
                         "checks_share": checks / total}
        print(f"{name}: " + ", ".join(f"{k} {v:.3f}" for k, v in med.items())
              + f" s; checks {checks:.3f} s of {total:.3f} s = {checks / total:.1%}")
    print(json.dumps(figures))


if __name__ == "__main__":
    main()
