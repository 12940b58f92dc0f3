"""Registration evaluation of every cell of a per-sensor test set, and one table of them all.

    python -m experiments.make_sensor_tests --out=data/sensor_tests --pairs=10 --seed=0
    python -m experiments.evaluate_sensors --data_dir=data/sensor_tests \\
        --output_dir=out/sensors --methods=ours,iss_fpfh
    # another model on the same cells, its 'ours' beside the first's, better / worse per row
    python -m experiments.evaluate_sensors --data_dir=data/sensor_tests \\
        --output_dir=out/sensors_b --checkpoint=runs/b --methods=ours --compare=out/sensors
    # a few cells, the first pairs only, the faster detector settings
    python -m experiments.evaluate_sensors --data_dir=data/sensor_tests --output_dir=out/quick \\
        --sensors=vlp16,os0_128 --scenes=street,corridor --max_pairs=2 \\
        --detector_stride=2 --detector_nsample=32

Each finished cell ROOT/<sensor>/<scene>/ (featnet_jax/sim/sensor_tests.py's find_cells, in the
matrix's order) is evaluated as `experiments.evaluate --dataset=synthetic` evaluates it, by the
same library functions (evaluation/protocol.py, evaluation/report.py), the network loaded once
for all cells: OUT/<sensor>/<scene>/results.json, settings.json, results.md, pairs.csv,
precision.png. A cell whose results.json and settings.json hold these settings is skipped, so
the same command resumes a killed run (and with finished cells only rewrites the table); a cell
evaluated with other settings is refused unless --overwrite. Then OUT/sensor_table.md and
OUT/sensor_table.json (evaluation/sensor_table.py): per cell and method success %, mean RANSAC
iterations and precision @1 m %, the cells of each sensor pooled (weighted by pairs), the mean
over cells; --compare=OUT2 (another finished output root of the same cells) adds OUT2's 'ours'
columns and whether this root's 'ours' is better or worse, per cell and per sensor, with
paired tests of the two on the same pairs (matched by cell, pair and trial from each cell's
pairs.csv): McNemar's p on success and a paired-bootstrap 95 % interval of the precision @1 m
difference. Every success rate is shown with its Wilson 95 % interval.
The table covers the cells chosen (--sensors / --scenes); output folders written by
`experiments.evaluate` with the same settings count as finished.
"""
from __future__ import annotations

import csv
import json
import os
import time
import warnings
from pathlib import Path
from typing import Any

from absl import flags, logging

from experiments._cli import (define_model_flags, inference_config_from_flags, parse_methods,
                             run_main)
from featnet_jax.config import FeatNetConfig, RansacConfig, ransac_config
from featnet_jax.datasets import get_dataset
from featnet_jax.errors import UserError
from featnet_jax.evaluation import protocol, report, sensor_table
from featnet_jax.evaluation.baselines import METHODS, NEEDS_MODEL
from featnet_jax.pretrained import load_model
from featnet_jax.sim.completion import MARKER
from featnet_jax.sim.sensor_tests import find_cells

FLAGS = flags.FLAGS
flags.DEFINE_string("data_dir", None, "Root of a per-sensor test set (experiments."
                    "make_sensor_tests --out): one finished cell per <sensor>/<scene>/.")
flags.DEFINE_string("output_dir", None, "Output root: OUT/<sensor>/<scene>/ per cell (as "
                    "experiments.evaluate writes), OUT/sensor_table.md, OUT/sensor_table.json.")
flags.DEFINE_string("methods", "ours,iss_fpfh", "Comma-separated registration methods: "
                    + ", ".join(METHODS) + ".")
flags.DEFINE_integer("max_pairs", None, "Evaluate only the first N pairs of each cell.")
flags.DEFINE_list("sensors", None, "Only the cells of these sensors (comma-separated; default "
                  "all of --data_dir).")
flags.DEFINE_list("scenes", None, "Only the cells of these scenes (comma-separated; default all "
                  "of --data_dir).")
flags.DEFINE_string("compare", None, "Another finished output root of the same cells (e.g. "
                    "another model's): its 'ours' columns beside this root's, and better / worse "
                    "per cell and per sensor.")
flags.DEFINE_string("compare_label", None, "Name of --compare in the table (default: the "
                    "folder's name).")
flags.DEFINE_bool("overwrite", False, "Evaluate again the cells whose results were made with "
                  "other settings (default: refuse).")
flags.DEFINE_integer("trials", 1, "Random rotation/downsampling trials per pair.")
flags.DEFINE_integer("seed", 0, "Seed of each cell's evaluation.")
flags.DEFINE_integer("num_points", protocol.EvalSettings.num_points,
                     "Points per cloud after random downsampling.")
flags.DEFINE_bool("rotate", True, "Rotate each cloud by a random yaw (the paper's protocol).")
# the choices are protocol.MATCH_DIRECTIONS (experiments.evaluate's flag)
flags.DEFINE_enum("match_direction", protocol.MATCH_DIRECTIONS[0],
                  list(protocol.MATCH_DIRECTIONS),
                  "1to2 (the original's) or 2to1, as experiments.evaluate's flag.")
define_model_flags()
flags.DEFINE_float("ransac_threshold", RansacConfig.threshold, "RANSAC inlier threshold, metres.")
flags.DEFINE_integer("ransac_max_iterations", RansacConfig.max_iterations,
                     "RANSAC iteration cap.")
flags.DEFINE_bool("progress", True, "Show a progress bar per cell.")

#: The files of the table, in the output root.
TABLE_MD, TABLE_JSON = "sensor_table.md", "sensor_table.json"
#: Most cells named in an error about cells evaluated with other settings.
MAX_LISTED = 5


def _methods() -> list[str]:
    return parse_methods(FLAGS.methods, list(METHODS), "--methods")


def _chosen(values: list[str] | None, found: list[str], flag: str) -> set[str] | None:
    """The names of a list flag (None: not given); ``UserError`` naming the flag and the names
    the test set has."""
    if values is None:
        return None
    names = [v.strip() for v in values if v.strip()]
    bad = [n for n in names if n not in found]
    if not names or bad:
        raise UserError(f"--{flag}: {', '.join(map(repr, bad)) or '(none given)'} not in "
                        f"--data_dir={FLAGS.data_dir}; it has {', '.join(found)}")
    return set(names)


def select_cells(root: str) -> list[Path]:
    """The finished cells of the test set ``root`` chosen by --sensors / --scenes, in the
    matrix's order; ``UserError`` for a root without cells or a selection without one."""
    if not os.path.isdir(root):
        raise UserError(f"--data_dir={root}: no such folder")
    cells = find_cells(root)
    if not cells:
        hint = (" (it is one cell: pass the folder above its sensor folder)"
                if (Path(root) / MARKER).is_file() else
                " (experiments.make_sensor_tests makes one)")
        raise UserError(f"--data_dir={root}: no finished sensor test cell <sensor>/<scene>/"
                        f"{MARKER}{hint}")
    sensors = _chosen(FLAGS.sensors, list(dict.fromkeys(c.parent.name for c in cells)),
                      "sensors")
    scenes = _chosen(FLAGS.scenes, list(dict.fromkeys(c.name for c in cells)), "scenes")
    chosen = [c for c in cells if (sensors is None or c.parent.name in sensors)
              and (scenes is None or c.name in scenes)]
    if not chosen:
        raise UserError(f"--data_dir={root} has no cell of --sensors={','.join(FLAGS.sensors)} "
                        f"in --scenes={','.join(FLAGS.scenes)}; its cells: "
                        + ", ".join(_name(c) for c in cells))
    return chosen


def _name(cell: Path) -> str:
    return f"{cell.parent.name}/{cell.name}"


def _read_json(path: Path) -> Any:
    """A JSON file's contents; None when missing or unreadable (a write cut short)."""
    try:
        return json.loads(path.read_text())
    except (OSError, ValueError):
        return None


def cell_state(out_dir: Path, settings: dict[str, Any]) -> tuple[str, list[str]]:
    """``("done", [])`` when ``out_dir`` holds results of ``settings``, ``("other", [the
    differences])`` when of other settings, ``("todo", [])`` when it holds none (or a write was
    cut short)."""
    results = _read_json(out_dir / "results.json")
    old = _read_json(out_dir / "settings.json")
    if results is None or old is None:
        return "todo", []
    diff = sensor_table.settings_differences(old, settings)
    if not diff and not all(m in results for m in settings["methods"]):
        diff = ["results.json lacks methods"]
    return ("other", diff) if diff else ("done", [])


def _read_pairs(path: Path) -> list[dict[str, str]] | None:
    """The rows of a ``pairs.csv``; None when missing or unreadable."""
    try:
        with open(path, newline="") as fh:
            return list(csv.DictReader(fh))
    except (OSError, csv.Error, UnicodeDecodeError):
        return None


def _read_cells(root: Path, cells: list[Path]) -> list[sensor_table.CellResults]:
    return [sensor_table.CellResults(c.parent.name, c.name,
                                     _read_json(root / c.parent.name / c.name / "results.json"),
                                     _read_pairs(root / c.parent.name / c.name / "pairs.csv"))
            for c in cells]


def _unpaired(mine: list[sensor_table.CellResults],
              compare: list[sensor_table.CellResults]) -> list[str]:
    """The cells compared without per-pair records of 'ours' on both sides."""
    m = sensor_table.COMPARED_METHOD
    return [f"{a.sensor}/{a.scene}" for a, b in zip(mine, compare)
            if sensor_table.method_figures(b.results, m) is not None
            and (sensor_table.pair_records(a.pairs, m) is None
                 or sensor_table.pair_records(b.pairs, m) is None)]


def _weights_of(root: Path, cells: list[Path]) -> str | None:
    """The ``weights`` of the first cell of ``root`` with a settings.json."""
    for c in cells:
        s = _read_json(root / c.parent.name / c.name / "settings.json")
        if isinstance(s, dict) and "weights" in s:
            return s["weights"]
    return None


def _pairs(cell: sensor_table.CellResults) -> int | None:
    """Pairs of the compared method in ``cell`` (None without its figures)."""
    f = sensor_table.method_figures(cell.results, sensor_table.COMPARED_METHOD)
    return None if f is None else f["num_pairs"]


def write_table(out_root: Path, cells: list[Path], methods: list[str],
                base: dict[str, Any]) -> str:
    """``OUT/sensor_table.json`` and ``OUT/sensor_table.md`` of ``cells``; returns the
    Markdown."""
    mine = _read_cells(out_root, cells)
    compare = label = None
    notes = [f"Weights: {_weights_of(out_root, cells) or 'not used'}; settings as in each "
             "cell's settings.json."]
    if FLAGS.compare:
        other_root = Path(FLAGS.compare)
        if sensor_table.COMPARED_METHOD not in methods:
            raise UserError(f"--compare compares '{sensor_table.COMPARED_METHOD}': add it to "
                            "--methods")
        compare = _read_cells(other_root, cells)
        if all(sensor_table.method_figures(c.results, sensor_table.COMPARED_METHOD) is None
               for c in compare):
            raise UserError(f"--compare={FLAGS.compare}: no results.json with "
                            f"'{sensor_table.COMPARED_METHOD}' in any of the cells "
                            + ", ".join(_name(c) for c in cells))
        label = FLAGS.compare_label or other_root.resolve().name
        notes.append(f"{label}: {FLAGS.compare} (weights: "
                     f"{_weights_of(other_root, cells) or 'unknown'}).")
        uneven = [f"{a.sensor}/{a.scene}" for a, b in zip(mine, compare)
                  if _pairs(a) is not None and _pairs(b) is not None and _pairs(a) != _pairs(b)]
        if uneven:
            notes.append(f"Pairs differ between the two roots in {', '.join(uneven)}.")
        try:
            unpaired = _unpaired(mine, compare)
        except ValueError as e:
            raise UserError(f"--compare={FLAGS.compare}: a pairs.csv does not parse: {e}")
        if unpaired:
            notes.append("No paired tests in " + ", ".join(unpaired) + ": a pairs.csv with "
                         "the columns " + ", ".join(sensor_table.PAIR_KEYS) + " is missing on "
                         "one side (evaluate the cell again to write it).")
    table = sensor_table.sensor_table(mine, methods, compare)
    md = sensor_table.table_markdown(
        table, f"Registration per sensor ({len(cells)} cells of {FLAGS.data_dir})", label, notes)
    with open(out_root / TABLE_JSON, "w") as fh:
        json.dump({"data_dir": FLAGS.data_dir, "output_dir": FLAGS.output_dir,
                   "compare": FLAGS.compare, "compare_label": label,
                   "settings": {k: v for k, v in base.items() if k != "data_dir"},
                   **table}, fh, indent=2)
    (out_root / TABLE_MD).write_text(md)
    return md


def main(argv):
    if len(argv) > 1:
        raise flags.Error(f"unexpected arguments: {argv[1:]}")
    warnings.filterwarnings("default")
    logging.set_verbosity(logging.WARNING)   # no INFO lines of JAX backend probing
    if not FLAGS.data_dir or not FLAGS.output_dir:
        raise UserError("pass --data_dir (a per-sensor test set) and --output_dir (results root)")
    if FLAGS.max_pairs is not None and FLAGS.max_pairs < 1:
        raise UserError("--max_pairs must be >= 1")
    if FLAGS.trials < 1:
        raise UserError("--trials must be >= 1")
    if FLAGS.compare and not os.path.isdir(FLAGS.compare):
        raise UserError(f"--compare={FLAGS.compare}: no such folder")
    methods = _methods()
    cells = select_cells(FLAGS.data_dir)
    out_root = Path(FLAGS.output_dir)

    if any(m in NEEDS_MODEL for m in methods):
        variables, config, wname = load_model(FLAGS.checkpoint, FLAGS.weights)
    else:
        variables, config, wname = None, FeatNetConfig(), None
    config = inference_config_from_flags(config)
    rcfg = ransac_config(FLAGS.ransac_threshold, FLAGS.ransac_max_iterations)
    eval_settings = protocol.EvalSettings(num_points=FLAGS.num_points, rotate=FLAGS.rotate,
                                          trials=FLAGS.trials, seed=FLAGS.seed,
                                          match_direction=FLAGS.match_direction)
    # the keys and values experiments.evaluate writes to settings.json
    base = report.registration_settings("synthetic", None, methods, wname, eval_settings,
                                        FLAGS.max_pairs, config, rcfg)
    plan = []
    for cell in cells:
        settings = {**base, "data_dir": os.path.abspath(cell)}
        out_dir = out_root / cell.parent.name / cell.name
        state, diff = cell_state(out_dir, settings)
        plan.append((cell, out_dir, settings, state, diff))
    other = [(c, d) for c, _, _, s, d in plan if s == "other"]
    if other and not FLAGS.overwrite:
        listed = "; ".join(f"{_name(c)} ({', '.join(d)})" for c, d in other[:MAX_LISTED])
        more = f" and {len(other) - MAX_LISTED} more" if len(other) > MAX_LISTED else ""
        raise UserError(f"--output_dir={FLAGS.output_dir}: {len(other)} cell(s) hold results of "
                        f"other settings: {listed}{more}; pass --overwrite to evaluate them "
                        "again, or choose another --output_dir")

    for i, (cell, out_dir, settings, state, _) in enumerate(plan):
        head = f"[{i + 1}/{len(plan)}] {_name(cell)}"
        if state == "done":
            print(f"{head}: done before, skipped", flush=True)
            continue
        print(f"{head}: evaluating {', '.join(methods)}", flush=True)
        out_dir.mkdir(parents=True, exist_ok=True)
        t0 = time.perf_counter()
        results = protocol.evaluate_registration(
            get_dataset("synthetic", str(cell)), methods, variables, config, rcfg,
            eval_settings, FLAGS.max_pairs, pairs_csv=out_dir / "pairs.csv",
            progress=FLAGS.progress)
        wall = time.perf_counter() - t0
        report.write_registration_report(out_dir, results, {**settings, "wall_s": wall})
        print(f"{head}: " + ", ".join(f"{m} {100 * r['success_rate']:.0f} %"
                                      for m, r in results.items()) + f" ({wall:.0f} s)",
              flush=True)

    print(write_table(out_root, cells, methods, base))
    print(f"written: {out_root / TABLE_MD}, {out_root / TABLE_JSON}")
    return 0


if __name__ == "__main__":
    run_main(main, resume="the same command resumes, keeping the finished cells")
