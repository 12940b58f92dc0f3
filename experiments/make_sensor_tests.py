"""Per-sensor synthetic test sets: pairs of scans of two visits of a scene for each (sensor,
scene) cell of featnet_jax/sim/sensor_tests.py's SENSOR_TEST_MATRIX, each cell a test_models/
folder that experiments.evaluate reads (--dataset=synthetic).

    python -m experiments.make_sensor_tests --out=data/sensor_tests --pairs=10 --seed=0 \\
        [--sensors=vlp16,os0_128] [--scenes=corridor]
    python -m experiments.evaluate --dataset=synthetic --data_dir=data/sensor_tests/vlp16/street \\
        --output_dir=out/vlp16_street --methods=ours,iss_fpfh
    python -m experiments.sim_stats --data_dir=data/sensor_tests     # one row per cell

Re-running the same command skips finished cells (OUT/<sensor>/<scene>/COMPLETE) and redoes an
interrupted one; the same seed gives the same bytes.
"""
from __future__ import annotations

import json

from absl import flags

from experiments._cli import run_main
from featnet_jax.errors import UserError
from featnet_jax.sim.sensor_tests import (DEFAULT_PAIRS, SENSOR_TEST_MATRIX, make_sensor_tests,
                                          select_cells)

FLAGS = flags.FLAGS
flags.DEFINE_string("out", None, "output folder (one sub-folder <sensor>/<scene> per cell)")
flags.DEFINE_integer("pairs", DEFAULT_PAIRS, "pairs of scans per cell")
flags.DEFINE_integer("seed", 0, "random seed (same seed, same bytes)")
flags.DEFINE_list("sensors", None, "only these sensors of the matrix (comma-separated; default "
                  "all: " + ", ".join(dict.fromkeys(c.sensor for c in SENSOR_TEST_MATRIX)) + ")")
flags.DEFINE_list("scenes", None, "only these scenes of the matrix (comma-separated; default "
                  "all: " + ", ".join(dict.fromkeys(c.scene for c in SENSOR_TEST_MATRIX)) + ")")
flags.DEFINE_bool("progress", True, "show a progress bar")


def _names(values: list[str] | None, valid: list[str], flag: str) -> list[str] | None:
    """The names of a list flag, or None when not given; ``UserError`` naming the flag."""
    if values is None:
        return None
    names = [v.strip() for v in values if v.strip()]
    bad = [n for n in names if n not in valid]
    if not names or bad:
        raise UserError(f"--{flag}: unknown {', '.join(map(repr, bad)) or '(none given)'}; "
                        f"choose from {', '.join(valid)}")
    return names


def main(argv):
    if len(argv) > 1:
        raise flags.Error(f"unexpected arguments: {argv[1:]}")
    if not FLAGS.out:
        raise UserError("--out is required (the folder of the test sets)")
    if FLAGS.pairs < 1:
        raise UserError(f"--pairs must be >= 1, got {FLAGS.pairs}")
    sensors = _names(FLAGS.sensors, list(dict.fromkeys(c.sensor for c in SENSOR_TEST_MATRIX)),
                     "sensors")
    scenes = _names(FLAGS.scenes, list(dict.fromkeys(c.scene for c in SENSOR_TEST_MATRIX)),
                    "scenes")
    cells = select_cells(sensors, scenes)
    summaries = make_sensor_tests(FLAGS.out, FLAGS.pairs, FLAGS.seed, cells,
                                  progress=FLAGS.progress)
    for s in summaries:
        print(json.dumps(s, sort_keys=True))


if __name__ == "__main__":
    run_main(main, resume="the same command resumes, keeping the finished cells")
