"""Export a training run's weights as the msgpack + JSON pair that the package ships.

Examples:

  # The best checkpoint (lowest validation FPR@95; the latest, with a warning, for a run
  # without validation set) of a run, into a new folder that --checkpoint accepts
  # (register --checkpoint=runs/synth_weights)
  python -m experiments.export_weights --workdir=runs/synth --out=runs/synth_weights

  # One particular step
  python -m experiments.export_weights --workdir=runs/synth/checkpoints/full/1200 \\
      --out=runs/synth_step1200

  # Under a name of its own: runs/weak_weights/weak.msgpack (--checkpoint=that file)
  python -m experiments.export_weights --workdir=runs/weak --out=runs/weak_weights --name=weak

Existing weights files are never written over without --overwrite: the shipped ones in
featnet_jax/weights/ (loaded by --weights=NAME) are compared with their SHA-256 digests in
featnet_jax/weights/SHA256SUMS when loaded, and a modified one loads with a warning until that
file is updated (cd featnet_jax/weights && sha256sum *.msgpack *_config.json > SHA256SUMS).
"""
from __future__ import annotations

import json
from pathlib import Path

import jax
from absl import flags

from experiments._cli import run_main
from featnet_jax import pretrained
from featnet_jax.errors import UserError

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
flags.DEFINE_bool("overwrite", False, "Write over NAME.msgpack / NAME_config.json already in "
                  "--out (e.g. the shipped featnet_jax/weights/default.msgpack); without it an "
                  "existing file is an error.")
flags.mark_flags_as_required(["workdir", "out"])


def refuse_overwrite(out: Path, name: str) -> None:
    """A UserError naming the first of ``NAME.msgpack`` / ``NAME_config.json`` that already
    exists in ``out`` (saying so when it is one of the shipped weights)."""
    digests = pretrained.read_digests(out) if out.is_dir() else {}
    for file_name in pretrained.weights_files(name):
        path = out / file_name
        if path.exists():
            what = " (weights shipped with the package)" if file_name in digests else ""
            raise UserError(f"{pretrained.display_path(path)}: already exists{what}; pass "
                            "--overwrite to replace it, or a new --out folder")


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
    if not FLAGS.overwrite:
        refuse_overwrite(Path(FLAGS.out), FLAGS.name)
    cfg_path = Path(FLAGS.workdir) / "config.json"
    if cfg_path.exists():
        metadata["training_config"] = json.loads(cfg_path.read_text())
    out = pretrained.save_variables(FLAGS.out, variables, config, metadata=metadata,
                                    name=FLAGS.name)
    print(f"wrote {out / weights_file} ({n_params:,} parameters; {sel.directory.name} step "
          f"{sel.step}, selected by {sel.selected_by})")
    modified = pretrained.modified_files(FLAGS.name, out)
    if modified:
        print(f"note: {', '.join(pretrained.display_path(p) for p in modified)} no longer "
              f"match {pretrained.display_path(out / pretrained.DIGESTS_FILE)} (the shipped "
              "files' SHA-256): loading them by name warns so until that file is updated")


if __name__ == "__main__":
    run_main(main)
