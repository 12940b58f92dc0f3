"""Export a training run's weights as the msgpack + JSON pair that the package ships.

Examples:

  # The best checkpoint (lowest validation FPR@95; the latest, with a warning, for a run
  # without validation set) of a run, into the package's default weights
  python -m experiments.export_weights --workdir=runs/synth --out=featnet_jax/weights

  # One particular step, into a folder that --checkpoint accepts
  python -m experiments.export_weights --workdir=runs/synth/checkpoints/full/1200 --out=my_weights
"""
from __future__ import annotations

import json
from pathlib import Path

from absl import flags

from experiments._cli import run_main

FLAGS = flags.FLAGS
flags.DEFINE_string("workdir", None, "Training workdir, its checkpoints/ folder, or a step folder.")
flags.DEFINE_string("out", None, "Output folder (default.msgpack + default_config.json).")
# the choices are checkpointing.WHICH, spelt out so that --help does not import Orbax
flags.DEFINE_enum("which", "best", ["best", "latest"],
                  "best: lowest validation FPR@95 (the latest, with a warning, when the run had "
                  "no validation set, e.g. real Oxford data without --config.val_dir); latest.")
flags.DEFINE_string("note", "", "Free text stored in the metadata (e.g. how the run was made).")
flags.mark_flags_as_required(["workdir", "out"])


def main(argv: list[str]) -> None:
    del argv
    import jax

    from featnet_jax import checkpointing, pretrained

    variables, config, sel = checkpointing.restore_selected(FLAGS.workdir, which=FLAGS.which)
    n_params = sum(int(x.size) for x in jax.tree.leaves(variables["params"]))
    metadata = {"source": str(Path(FLAGS.workdir)), "which": FLAGS.which,
                "phase": sel.directory.name, "step": sel.step, "selected_by": sel.selected_by,
                "validation_fpr95": sel.fpr95, "num_params": n_params, "note": FLAGS.note}
    cfg_path = Path(FLAGS.workdir) / "config.json"
    if cfg_path.exists():
        metadata["training_config"] = json.loads(cfg_path.read_text())
    out = pretrained.save_variables(FLAGS.out, variables, config, metadata=metadata)
    print(f"wrote {out} ({n_params:,} parameters; {sel.directory.name} step {sel.step}, "
          f"selected by {sel.selected_by})")


if __name__ == "__main__":
    run_main(main)
