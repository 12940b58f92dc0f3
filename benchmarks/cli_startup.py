"""Wall time of the command line against its own stages (issue 20, target 2).

    python benchmarks/cli_startup.py [--runs 3] [--src A --tgt B]

Runs ``python -m experiments.register --src A --tgt B --output J`` (default: the real Oxford
example pair in ../shared/data/3dfeatnet_example/; without it the demo alone) and
``python -m experiments.register --demo --output J`` as child processes: each once first (warms
JAX's persistent compilation cache; not counted), then ``--runs`` times, the commands
alternating so that drifts of the machine's load hit both alike. Per run it reads the stage
times that the command writes into its JSON (``timing_s``: load_weights, prepare,
features_src, features_tgt, ransac; --demo also demo_pair, the simulator's work) and reports the
wall time, the sum of the stages, the target's budget ``1.5 x stages + 1.5 s`` and wall / budget
(the target: at most 1). For --demo the ratio is also given with the pair's construction counted
as start-up rather than as a stage.

Where the rest goes, each part in fresh processes ``--runs`` times: the bare interpreter;
importing the command (wall, and ``-X importtime``'s inclusive time of its heavy packages); the
simulator's import that --demo adds (Open3D, then the rest, and whether scipy.signal is among
it); the first JAX computation (import, backend start, one small compiled call); the
interpreter's shutdown after the command's imports (with the imported objects left to the cyclic
garbage collector, and frozen out of it: ``gc.freeze``). Prints a readable report; the last line
is one JSON object of the figures.
"""
from __future__ import annotations

import argparse
import json
import os
import statistics
import subprocess
import sys
import tempfile
import time

_HERE = os.path.dirname(os.path.abspath(__file__))
_ROOT = os.path.dirname(_HERE)
sys.path.insert(0, _HERE)  # for _common (a site-packages `benchmarks` package exists)

from _common import machine_load, print_json  # noqa: E402

EXAMPLE = os.path.join(_ROOT, "..", "shared", "data", "3dfeatnet_example")
#: The target (issue 20): wall <= STAGE_FACTOR x (sum of stages) + STARTUP_ALLOWANCE_S.
STAGE_FACTOR = 1.5
STARTUP_ALLOWANCE_S = 1.5
#: Stage of --demo that is the simulator's work (building the world and scanning the pair).
PAIR_STAGE = "demo_pair"
#: Packages whose inclusive import time is reported (``-X importtime``).
HEAVY_PACKAGES = ("numpy", "jax", "jaxlib", "flax", "scipy", "absl", "open3d", "matplotlib",
                  "optax", "orbax", "tensorboardX", "tqdm", "featnet_jax", "experiments")

FIRST_JAX = """
import time
t0 = time.perf_counter()
import jax, jax.numpy as jnp
t1 = time.perf_counter()
jax.jit(lambda x: x + 1)(jnp.ones(3)).block_until_ready()
print(t1 - t0, time.perf_counter() - t1)
"""
SIM_IMPORT = """
import sys, time
import experiments.register
t0 = time.perf_counter()
import open3d
t1 = time.perf_counter()
import featnet_jax.sim.demo
print(t1 - t0, time.perf_counter() - t1, int("scipy.signal" in sys.modules))
"""
# the stamp is registered before the imports, so that it runs after every other exit handler
SHUTDOWN = """
import atexit, gc, time
atexit.register(lambda: print(time.time(), flush=True))
import experiments.register
{freeze}
"""


def median(xs: list[float]) -> float:
    return statistics.median(xs)


def run_python(args: list[str]) -> tuple[float, str, str]:
    """``python ARGS`` in the repository root: (wall seconds, stdout, stderr); raises on a
    non-zero exit status."""
    t0 = time.perf_counter()
    p = subprocess.run([sys.executable, *args], cwd=_ROOT, capture_output=True, text=True)
    wall = time.perf_counter() - t0
    if p.returncode != 0:
        raise RuntimeError(f"python {' '.join(args)} exited with {p.returncode}:\n{p.stderr}")
    return wall, p.stdout, p.stderr


def run_command(extra: list[str], output: str) -> dict:
    """One ``python -m experiments.register EXTRA --output OUTPUT``: wall time and its stages."""
    wall, _, _ = run_python(["-m", "experiments.register", *extra, "--output", output])
    with open(output) as fh:
        res = json.load(fh)
    timing = res["timing_s"]
    return {"wall_s": wall, "stages_s": sum(timing.values()), "timing_s": timing,
            "inliers": res["num_inliers"], "iterations": res["ransac_iterations"]}


def budget(stages_s: float) -> float:
    return STAGE_FACTOR * stages_s + STARTUP_ALLOWANCE_S


def summarize(runs: list[dict]) -> dict:
    """Medians over the runs of one command; ``ratio``: wall / budget (target <= 1)."""
    out = {"wall_s": median([r["wall_s"] for r in runs]),
           "stages_s": median([r["stages_s"] for r in runs]),
           "ratio": median([r["wall_s"] / budget(r["stages_s"]) for r in runs]),
           "ratios": [r["wall_s"] / budget(r["stages_s"]) for r in runs],
           "outside_stages_s": median([r["wall_s"] - r["stages_s"] for r in runs]),
           "timing_s": {k: median([r["timing_s"][k] for r in runs])
                        for k in runs[0]["timing_s"]},
           "inliers": runs[0]["inliers"], "iterations": runs[0]["iterations"]}
    out["budget_s"] = budget(out["stages_s"])
    if PAIR_STAGE in out["timing_s"]:
        # the pair's construction counted as start-up instead of as a stage
        out["ratio_pair_as_startup"] = median(
            [r["wall_s"] / budget(r["stages_s"] - r["timing_s"][PAIR_STAGE]) for r in runs])
    return out


def import_packages(stderr: str) -> dict[str, float]:
    """``-X importtime`` output -> inclusive seconds per package of :data:`HEAVY_PACKAGES`: the
    cumulative times of its outermost modules (those not imported by a module of the same
    package); a package's time includes what it was the first to import."""
    rows = []
    for line in stderr.splitlines():
        if not line.startswith("import time:") or "[us]" in line:
            continue
        _, cumulative, name = line.split("|")
        depth = len(name) - len(name.lstrip(" "))
        rows.append((depth, name.strip(), int(cumulative)))
    totals: dict[str, float] = {}
    # children are listed before their parent: a module's parent is the next row less deep
    for i, (depth, name, cumulative) in enumerate(rows):
        pkg = name.split(".")[0]
        if pkg not in HEAVY_PACKAGES:
            continue
        parent = next((n for d, n, _ in rows[i + 1:] if d < depth), "")
        if parent.split(".")[0] != pkg:
            totals[pkg] = totals.get(pkg, 0.0) + cumulative * 1e-6
    return totals


def shutdown_s(freeze: bool) -> float:
    """Seconds from the last exit handler to the end of a process that imported the command."""
    code = SHUTDOWN.format(freeze="gc.freeze()" if freeze else "")
    p = subprocess.Popen([sys.executable, "-c", code], cwd=_ROOT, stdout=subprocess.PIPE,
                         text=True)
    out, _ = p.communicate()
    end = time.time()
    if p.returncode != 0:
        raise RuntimeError(f"shutdown probe exited with {p.returncode}")
    return end - float(out.split()[-1])


def startup_parts(runs: int) -> dict:
    """Medians over ``runs`` fresh processes of each start-up part, seconds."""
    bare, imp, packages, jax_import, jax_first, sim, down, down_frozen = ([] for _ in range(8))
    for _ in range(runs):
        bare.append(run_python(["-c", "pass"])[0])
        imp.append(run_python(["-c", "import experiments.register"])[0])
        packages.append(import_packages(run_python(
            ["-X", "importtime", "-c", "import experiments.register"])[2]))
        a, b = map(float, run_python(["-c", FIRST_JAX])[1].split())
        jax_import.append(a)
        jax_first.append(b)
        sim.append([float(x) for x in run_python(["-c", SIM_IMPORT])[1].split()])
        down.append(shutdown_s(False))
        down_frozen.append(shutdown_s(True))
    return {"interpreter_s": median(bare), "import_command_s": median(imp),
            "import_packages_s": {k: median([p.get(k, 0.0) for p in packages])
                                  for k in sorted(set().union(*packages))},
            "jax_import_s": median(jax_import), "jax_first_call_s": median(jax_first),
            "sim_import_s": {"open3d": median([s[0] for s in sim]),
                             "rest": median([s[1] for s in sim])},
            "sim_imports_scipy_signal": bool(sim[0][2]),
            "shutdown_s": median(down), "shutdown_frozen_s": median(down_frozen)}


def report(name: str, s: dict) -> None:
    t = s["timing_s"]
    stages = ", ".join(f"{k} {v:.2f}" for k, v in t.items())
    print(f"{name}: wall {s['wall_s']:.2f} s; stages {s['stages_s']:.2f} s ({stages}); budget "
          f"{STAGE_FACTOR} x stages + {STARTUP_ALLOWANCE_S} s = {s['budget_s']:.2f} s; wall / "
          f"budget {s['ratio']:.2f} (runs: {', '.join(f'{r:.2f}' for r in s['ratios'])}) -> "
          f"{'met' if s['ratio'] <= 1 else 'NOT met'}; outside the stages "
          f"{s['outside_stages_s']:.2f} s")
    if "ratio_pair_as_startup" in s:
        print(f"  with {PAIR_STAGE} counted as start-up instead: wall / budget "
              f"{s['ratio_pair_as_startup']:.2f}")
    print(f"  first cloud's features {t['features_src']:.2f} s against the second's "
          f"{t['features_tgt']:.2f} s (the first loads the compiled programs); "
          f"{s['inliers']} inliers, {s['iterations']} RANSAC iterations")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--runs", type=int, default=3, help="timed runs of each command and part")
    ap.add_argument("--src", default=os.path.join(EXAMPLE, "oxford_456.bin"))
    ap.add_argument("--tgt", default=os.path.join(EXAMPLE, "oxford_270.bin"))
    args = ap.parse_args()
    commands = {"demo": ["--demo"]}
    if os.path.exists(args.src) and os.path.exists(args.tgt):
        commands = {"pair": ["--src", args.src, "--tgt", args.tgt], **commands}
    else:
        print(f"real pair not found ({args.src}, {args.tgt}): the demo pair only")
    load_before = machine_load()
    results: dict[str, list[dict]] = {name: [] for name in commands}
    with tempfile.TemporaryDirectory() as tmp:
        out = os.path.join(tmp, "result.json")
        for extra in commands.values():
            run_command(extra, out)   # warms the compilation cache
        for _ in range(args.runs):
            for name, extra in commands.items():
                results[name].append(run_command(extra, out))
    summaries = {name: summarize(runs) for name, runs in results.items()}
    parts = startup_parts(args.runs)
    load = machine_load()

    print(f"register's wall time, warm compilation cache, median of {args.runs} runs (load "
          f"{load_before['load1']:.1f} -> {load['load1']:.1f} on {load['cpus']} CPUs)")
    for name, s in summaries.items():
        report({"pair": f"register {os.path.basename(args.src)} -> "
                        f"{os.path.basename(args.tgt)}", "demo": "register --demo"}[name], s)
    pk = parts["import_packages_s"]
    print(f"start-up parts: interpreter {parts['interpreter_s']:.2f} s; importing the command "
          f"{parts['import_command_s']:.2f} s wall (inclusive: "
          + ", ".join(f"{k} {v:.2f}" for k, v in sorted(pk.items(), key=lambda kv: -kv[1]))
          + ")")
    sim = parts["sim_import_s"]
    print(f"  JAX alone: import {parts['jax_import_s']:.2f} s, then the first compiled call "
          f"{parts['jax_first_call_s']:.2f} s (backend start + compile)")
    print(f"  --demo's simulator import: Open3D {sim['open3d']:.2f} s, the rest {sim['rest']:.2f} s"
          f" ({'with' if parts['sim_imports_scipy_signal'] else 'without'} scipy.signal)")
    print(f"  interpreter shutdown after the command's imports: {parts['shutdown_s']:.2f} s "
          f"({parts['shutdown_frozen_s']:.2f} s with the imported objects frozen: gc.freeze)")
    print_json({"commands": summaries, "startup": parts, "runs": args.runs,
                "load_before": load_before, "load": load})


if __name__ == "__main__":
    main()
