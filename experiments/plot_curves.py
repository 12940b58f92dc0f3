r"""Validation curves of several training runs in one PNG (FPR@95 against the global step).

Examples:
  python -m experiments.plot_curves --runs=runs/study_weak,runs/study_weak+pose,runs/study_pose \
      --out=docs/supervision_study.png
  python -m experiments.plot_curves --runs=runs/a,runs/b --labels=A,B --reference=0.573:FPFH \
      --out=curves.png

Each run folder holds the ``metrics.jsonl`` that ``experiments.train`` writes; the records with a
validation ``fpr95`` are plotted, the phase boundary is marked. ``--reference=VALUE:LABEL`` adds a
horizontal line (for example a hand-crafted descriptor's FPR@95 on the same clusters).
"""
from __future__ import annotations

from absl import app, flags

from experiments._cli import run_main
from featnet_jax.errors import UserError
from featnet_jax.evaluation.plots import plot_validation_curves, read_validation_curve

FLAGS = flags.FLAGS
flags.DEFINE_list("runs", None, "training run folders (each with metrics.jsonl)", required=True)
flags.DEFINE_list("labels", None, "a label per run (default: the folder names)")
flags.DEFINE_multi_string("reference", [], "VALUE:LABEL of a horizontal reference line")
flags.DEFINE_string("metric", "fpr95", "the validation metric to plot")
flags.DEFINE_string("out", "curves.png", "output PNG")


def main(argv):
    del argv
    labels = FLAGS.labels or [r.rstrip("/").split("/")[-1] for r in FLAGS.runs]
    if len(labels) != len(FLAGS.runs):
        raise app.UsageError(f"--labels has {len(labels)} entries for {len(FLAGS.runs)} runs")
    try:
        curves = {label: read_validation_curve(run, FLAGS.metric)
                  for label, run in zip(labels, FLAGS.runs)}
    except FileNotFoundError as e:
        raise UserError(str(e)) from None
    references = {}
    for ref in FLAGS.reference:
        value, _, label = ref.partition(":")
        try:
            references[label or value] = float(value)
        except ValueError:
            raise UserError(f"--reference={ref!r}: expected VALUE:LABEL, e.g. 0.573:FPFH") from None
    plot_validation_curves(curves, FLAGS.out, metric=FLAGS.metric, references=references)
    for label, (steps, values, _) in curves.items():
        last = f"{values[-1]:.4f} at step {steps[-1]}" if len(steps) else "no validation yet"
        print(f"{label}: {len(steps)} points, last {last}")
    print(f"written: {FLAGS.out}")


if __name__ == "__main__":
    run_main(main)
