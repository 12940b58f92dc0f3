"""Weak-only fine-tuning on "a user's drives" (issue 30 point 2), one sensor x scene cell.

    python benchmarks/weak_finetune.py --drive=vlp16_garage --drive_seeds=110,111,112 \\
        --test_seed=7 --pairs=40 --steps=600 --root=runs/weak_ft_vlp16_garage

Steps (each skipped when its output exists, so a rerun goes on):

1. the user's drives: ``make_drive --drive=D --seed=S`` for each seed (other layouts of the scene
   kind, e.g. three garages), put side by side in one folder as one drive whose GPS positions
   are offset ``DRIVE_OFFSET_M`` apart (drives in different parts of a town: the weak loss needs
   negatives beyond 50 m); only the noisy GPS positions are used (``gps.csv``), no pose;
2. ``make_training_set`` on it;
3. ``train --init_from=default`` with the weak loss only, ``--steps`` steps (Adam, cosine from
   ``--lr``), the last checkpoint taken (no exact pose used in selection either);
4. held-out test pairs of the cell: ``make_sensor_tests --seed=T --pairs=P`` (other layouts);
5. ``evaluate_sensors`` with the shipped default and with the fine-tuned weights (``--compare``:
   McNemar on success, paired bootstrap on precision), and ``evaluate --dataset=example``
   (the real Oxford pair, 30 trials) for both when ``../shared`` has it.

``--track_poses`` writes the GPS track's rough poses (positions, level, yaw the direction of
travel) into the training set and trains ``weak+pose``: still nothing but the GPS fixes, now
also at the cluster level (negatives a few metres apart, which whole-cloud triplets never
have); ``--set model.pose_neg_radius=8.0`` widens its negatives beyond the fixes' errors.
Experimental: its one run so far (VLP-16 garages) broke the network (BUILD_NOTES.md section 11).
``--replay=vlp16_street:120,121`` adds drives of other scenes to the user's (GPS only as
well), so that the fine-tune keeps seeing the streets the default was good at.
``--set model.radius=4.0`` passes more overrides to ``train`` after the recipe's (here a wider
ball for detector and descriptor). ``--curve_steps=600,1200`` also exports and evaluates those
earlier checkpoints of the same run (``weights_STEP``, ``eval_weak_ft_STEP``, against the
default on the same pairs): a curve of success over steps. The figure the run is judged by stays
the last checkpoint's (no selection on the test pairs).
"""
from __future__ import annotations

import argparse
import os
import subprocess
import sys
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from featnet_jax.sim import drives  # noqa: E402

#: GPS offset between the user's drives, metres (beyond the 50 m non-negative radius).
DRIVE_OFFSET_M = 500.0
EXAMPLE = ROOT.parent / "shared" / "data" / "3dfeatnet_example"


def run(*args: str) -> None:
    print("+", " ".join(args), flush=True)
    subprocess.run([sys.executable, "-m", *args], check=True, cwd=ROOT)


def combined_drive(drives_seeds: list[tuple[str, int]], data: Path) -> Path:
    """The drives ``[(preset name, seed), ...]`` as one folder: ``velodyne/`` (links to each
    drive's scans) and ``gps.csv`` (each drive's fixes, offset by ``DRIVE_OFFSET_M`` m in x per
    drive)."""
    names = list(dict.fromkeys(n for n, _ in drives_seeds))      # in order of first use
    parts = [f"{n}_{'_'.join(str(s) for m, s in drives_seeds if m == n)}" for n in names]
    out = data / "_".join([parts[0].replace(f"{names[0]}_", f"{names[0]}_user_", 1), *parts[1:]])
    if (out / "gps.csv").exists():
        return out
    (out / "velodyne").mkdir(parents=True, exist_ok=True)
    rows, k = [], 0
    for d, (name, seed) in enumerate(drives_seeds):
        src = data / f"{name}_{seed}"
        run("experiments.make_drive", f"--drive={name}", f"--seed={seed}", f"--out={src}")
        gps = np.loadtxt(src / drives.GPS_FILE, delimiter=",", skiprows=1, ndmin=2)
        for i, scan in enumerate(sorted((src / drives.SCAN_DIR).glob("*.bin"))):
            link = out / "velodyne" / f"{k:06d}.bin"
            if not link.exists():
                os.symlink(scan.resolve(), link)
            t, x, y, z = gps[i]
            rows.append(f"{t + d * 1e6:.3f},{x + d * DRIVE_OFFSET_M:.4f},{y:.4f},{z:.4f}")
            k += 1
    (out / "gps.csv").write_text("timestamp,x,y,z\n" + "\n".join(rows) + "\n")
    return out


def parse_drives(ap: argparse.ArgumentParser, a: argparse.Namespace) -> list[tuple[str, int]]:
    """``[(preset name, seed), ...]`` of ``--drive`` / ``--drive_seeds`` and ``--replay``
    (``NAME:SEED,SEED;...``); a malformed item or an unknown preset is a usage error."""
    items = [(a.drive, a.drive_seeds)] + [tuple(i.split(":", 1)) if ":" in i else (i, "")
                                          for i in filter(None, a.replay.split(";"))]
    out = []
    for name, seeds in items:
        if name not in drives.DRIVES:
            ap.error(f"unknown drive {name!r}; known: {', '.join(drives.DRIVES)}")
        try:
            out += [(name, int(x)) for x in seeds.split(",")]
        except ValueError:
            ap.error(f"drive {name!r}: seeds {seeds!r} are not SEED,SEED,... integers")
    return out


def parse_curve(ap: argparse.ArgumentParser, a: argparse.Namespace) -> list[int]:
    """``--curve_steps`` as integers: each a checkpointed step before ``--steps`` (checkpoints
    every ``min(200, steps)``), else a usage error."""
    every = min(200, a.steps)
    try:
        steps = [int(x) for x in a.curve_steps.split(",") if x]
    except ValueError:
        ap.error(f"--curve_steps={a.curve_steps!r}: not STEP,STEP,... integers")
    bad = [s for s in steps if not 0 < s < a.steps or s % every]
    if bad:
        ap.error(f"--curve_steps {bad}: each must be a multiple of {every} below --steps={a.steps}")
    return steps


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--drive", default="vlp16_garage")
    ap.add_argument("--drive_seeds", default="110,111,112")
    ap.add_argument("--test_seed", type=int, default=7)
    ap.add_argument("--pairs", type=int, default=40)
    ap.add_argument("--steps", type=int, default=600)
    ap.add_argument("--lr", type=float, default=3e-4)
    ap.add_argument("--root", default=None)
    ap.add_argument("--replay", default="",
                    help="more of the user's drives of other scenes trained on beside the "
                         "cell's, NAME:SEED,SEED;... (e.g. vlp16_street:120,121)")
    ap.add_argument("--curve_steps", default="",
                    help="earlier full-phase steps also evaluated, e.g. 600,1200 (a curve)")
    ap.add_argument("--set", action="append", default=[], metavar="KEY=VALUE",
                    help="more train overrides after the recipe's, e.g. model.radius=4.0 (the "
                         "ball of detector and descriptor: wider context); repeatable")
    ap.add_argument("--track_poses", action="store_true",
                    help="the GPS track's rough poses in the training set (make_training_set "
                         "--track_poses) and the loss weak+pose: GPS-only supervision at the "
                         "cluster level; its tolerance via --set model.pose_neg_radius=M")
    ap.add_argument("--data", default="data/drives")
    a = ap.parse_args()
    bad = [s for s in a.set if "=" not in s]
    if bad:
        ap.error(f"--set {bad}: each must be KEY=VALUE")
    user_drives, curve = parse_drives(ap, a), parse_curve(ap, a)
    preset = drives.DRIVES[a.drive]
    root = Path(a.root or f"runs/weak_ft_{a.drive}")
    data = Path(a.data)
    user = combined_drive(user_drives, data)
    train_set = root / "training_set"
    run("experiments.make_training_set", f"--scans={user / 'velodyne'}",
        f"--poses={user / 'gps.csv'}", f"--out={train_set}",
        *(["--track_poses"] if a.track_poses else []))
    workdir = root / "train"
    run("experiments.train", "--dataset=oxford", f"--data_dir={train_set}", f"--workdir={workdir}",
        "--init_from=default", "--set", "loss=weak", "--set", f"full_steps={a.steps}",
        "--set", f"optimizer.lr={a.lr}", "--set", "optimizer.schedule=cosine",
        "--set", "model.num_clusters=256", "--set", f"checkpoint_every_steps={min(200, a.steps)}",
        "--set", f"keep_checkpoints={a.steps // min(200, a.steps) + 1}",
        *(["--set", "loss=weak+pose"] if a.track_poses else []),
        *[x for kv in a.set for x in ("--set", kv)])
    run("experiments.export_weights", f"--workdir={workdir}", f"--out={root / 'weights'}",
        "--which=latest", "--overwrite")
    for step in curve:
        run("experiments.export_weights", f"--workdir={workdir / 'checkpoints' / 'full' / str(step)}",
            f"--out={root / f'weights_{step}'}", "--overwrite")
    tests = Path("data") / f"sensor_tests_s{a.test_seed}"
    run("experiments.make_sensor_tests", f"--out={tests}", f"--pairs={a.pairs}",
        f"--seed={a.test_seed}", f"--sensors={preset.sensor}", f"--scenes={preset.scene}")
    run("experiments.evaluate_sensors", f"--data_dir={tests}", f"--output_dir={root / 'eval_default'}",
        "--methods=ours,iss_fpfh", f"--sensors={preset.sensor}", f"--scenes={preset.scene}")
    for name, weights in [(f"eval_weak_ft_{step}", f"weights_{step}") for step in curve] + [
            ("eval_weak_ft", "weights")]:
        run("experiments.evaluate_sensors", f"--data_dir={tests}", f"--output_dir={root / name}",
            "--methods=ours", f"--checkpoint={root / weights}", f"--sensors={preset.sensor}",
            f"--scenes={preset.scene}", f"--compare={root / 'eval_default'}")
    if EXAMPLE.exists():
        for name, extra in (("example_default", []),
                            ("example_weak_ft", [f"--checkpoint={root / 'weights'}"])):
            run("experiments.evaluate", "--dataset=example", f"--data_dir={EXAMPLE}",
                f"--output_dir={root / name}", "--methods=ours", "--trials=30", *extra)


if __name__ == "__main__":
    main()
