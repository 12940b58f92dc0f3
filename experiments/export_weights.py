"""Export a training run's weights as the msgpack + JSON pair that the package ships.

Examples:

  # The best checkpoint (lowest validation FPR@95; the latest, with a warning, for a run
  # without validation set) of a run, into the package's default weights
  python -m experiments.export_weights --workdir=runs/synth --out=featnet_jax/weights

  # One particular step, into a folder that --checkpoint accepts
  python -m experiments.export_weights --workdir=runs/synth/checkpoints/full/1200 --out=my_weights

  # A run shipped beside the default under a name of its own (--weights=weak on every entry point)
  python -m experiments.export_weights --workdir=runs/weak --out=featnet_jax/weights --name=weak
"""
from __future__ import annotations

import json
from pathlib import Path

import jax
from absl import flags

from experiments._cli import run_main
from featnet_jax import pretrained

FLAGS = flags.FLAGS
flags.DEFINE_string("workdir", None, "Training workdir, its checkpoints/ folder, or a step folder.")
flags.DEFINE_string("out", None, "Output folder (NAME.msgpack + NAME_config.json, --name).")
flags.DEFINE_string("name", pretrained.DEFAULT_NAME, "Name of the weights: the files "
                    "NAME.msgpack + NAME_config.json. In featnet_jax/weights, --weights=NAME "
                    "selects them; a weights folder given as --checkpoint loads its 'default'.")
# the choices are checkpointing.WHICH, spelt out so that --help does not import Orbax
flags.DEFINE_enum("which", "best", ["best", "latest"],
                  "best: lowest validation FPR@95 (the latest, with a warning, when the run had "
                  "no validation set, e.g. real Oxford data without --config.val_dir); latest.")
flags.DEFINE_string("note", "", "Free text stored in the metadata (e.g. how the run was made).")
flags.mark_flags_as_required(["workdir", "out"])


def main(argv: list[str]) -> None:
    del argv
    # lazy: Orbax (~0.3 s to import) only once the flags are parsed, so that --help and a flag
    # error stay quick (as pretrained loads checkpointing only for a training workdir)
    from featnet_jax import checkpointing

    weights_file, _ = pretrained.weights_files(FLAGS.name)   # a bad name fails before restoring
    variables, config, sel = checkpointing.restore_selected(FLAGS.workdir, which=FLAGS.which)
    n_params = sum(int(x.size) for x in jax.tree.leaves(variables["params"]))
    metadata = {"source": str(Path(FLAGS.workdir)), "which": FLAGS.which,
                "phase": sel.directory.name, "step": sel.step, "selected_by": sel.selected_by,
                "validation_fpr95": sel.fpr95, "num_params": n_params, "note": FLAGS.note}
    cfg_path = Path(FLAGS.workdir) / "config.json"
    if cfg_path.exists():
        metadata["training_config"] = json.loads(cfg_path.read_text())
    out = pretrained.save_variables(FLAGS.out, variables, config, metadata=metadata,
                                    name=FLAGS.name)
    print(f"wrote {out / weights_file} ({n_params:,} parameters; {sel.directory.name} step "
          f"{sel.step}, selected by {sel.selected_by})")


if __name__ == "__main__":
    run_main(main)
