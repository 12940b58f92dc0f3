"""Simulated drives with loops (featnet_jax/sim/drives.py): a route that revisits places, one
scan every few metres in the sensor frame, in the KITTI odometry layout (velodyne/*.bin,
poses.txt ground truth, odometry.txt drifting odometry, gps.csv noisy fixes, times.txt,
drive.json with the true revisits and the final drift).

    python -m experiments.make_drive --drive=hdl64e_street --seed=0   # data/drives/hdl64e_street_0
    python -m experiments.make_drive --drive=os0_128_campus --seed=101 --out=data/drives/campus_101
    python -m experiments.make_drive --drive=vlp16_street --max_scans=20  # a short test drive

Seeds 0-99 are for tests, 100 and up for reported figures (101, 102, 103). Re-running the same
command skips a finished drive (OUT/COMPLETE) and resumes an interrupted one (scans already
written are kept); the same settings give the same bytes; other settings in the same folder
are refused.
"""
from __future__ import annotations

from pathlib import Path

from absl import flags

from experiments._cli import run_main
from featnet_jax.errors import UserError
from featnet_jax.sim.completion import MARKER
from featnet_jax.sim.drives import DRIVES, TEST_SEED, drive_finished, make_drive, write_drive

#: The default output folder: ``DEFAULT_ROOT/<drive>_<seed>``.
DEFAULT_ROOT = Path("data") / "drives"

FLAGS = flags.FLAGS
flags.DEFINE_enum("drive", "hdl64e_street", list(DRIVES), "the drive preset")
flags.DEFINE_integer("seed", TEST_SEED, "random seed (same preset and seed, same bytes; 0-99 "
                     "tests, 100+ reported figures)")
flags.DEFINE_string("out", None, "output folder (default data/drives/<drive>_<seed>)")
flags.DEFINE_integer("max_scans", None, "keep only the first N scans (a prefix of the whole "
                     "drive; default all)")
flags.DEFINE_float("spacing_m", None, "travel between scans, m (default the preset's: 3 m by "
                   "car, 1.5-2 m on foot)")
flags.DEFINE_bool("progress", True, "show a progress bar")


def main(argv):
    if len(argv) > 1:
        raise flags.Error(f"unexpected arguments: {argv[1:]}")
    if FLAGS.max_scans is not None and FLAGS.max_scans < 1:
        raise UserError(f"--max_scans must be >= 1, got {FLAGS.max_scans}")
    if FLAGS.spacing_m is not None and not FLAGS.spacing_m > 0:
        raise UserError(f"--spacing_m must be > 0, got {FLAGS.spacing_m}")
    out = Path(FLAGS.out) if FLAGS.out else DEFAULT_ROOT / f"{FLAGS.drive}_{FLAGS.seed}"
    drive = make_drive(FLAGS.drive, FLAGS.seed, FLAGS.max_scans, FLAGS.spacing_m)
    skipped = drive_finished(out, drive.settings())
    write_drive(out, drive, progress=FLAGS.progress)
    s = drive.summary()
    print(f"{s['drive']} seed {s['seed']}: {s['scans']} scans, route {s['route_length_m']:.1f} m, "
          f"{s['revisits']} revisits, final odometry drift {s['final_drift_m']:.2f} m "
          f"({s['final_drift_pct']:.2f} %), {s['final_drift_deg']:.2f} deg -> {out}"
          + (f" (already written: {out / MARKER})" if skipped else ""))


if __name__ == "__main__":
    run_main(main, resume="the same command resumes the drive, keeping the scans written")
