"""Shared helpers of the command-line entry points."""
from __future__ import annotations

import gc
import os
import sys
import traceback
import warnings
from pathlib import Path
from typing import Callable

from absl import app, flags

from featnet_jax import allocator, pretrained, xla_options
from featnet_jax.acceptance import TRUST_RULES
# the cache folder is the library's (featnet_jax/compilation_cache.py): the Python API shares it
from featnet_jax.compilation_cache import default_cache_dir as default_compilation_cache
from featnet_jax.compilation_cache import enable_compilation_cache
from featnet_jax.errors import UserError

flags.DEFINE_string(
    "compilation_cache", None,
    "Folder of JAX's persistent compilation cache, so that a later run skips compiling what an "
    "earlier one compiled (register on the Oxford example pair: 16.8 s -> 8.4 s wall here). "
    "Default: "
    "$JAX_COMPILATION_CACHE_DIR, else ~/.cache/featnet_jax/xla-<jax version>-<CPU hash> "
    "($XDG_CACHE_HOME honoured), the folder `import featnet_jax` uses too; 'none' (or "
    "$FEATNET_JAX_COMPILATION_CACHE=none) turns it off.")
flags.DEFINE_bool(
    "retain_freed_memory", True,
    "Keep freed memory in the process (glibc mallopt, featnet_jax/allocator.py): XLA's large "
    "temporary buffers then reuse mapped pages instead of page-faulting fresh ones every step "
    "(benchmarks/allocator.py measures the gain). Results are identical either way.")
flags.DEFINE_bool(
    "xla_loop_emitters", True,
    "Compile with XLA:CPU's loop emitters (--xla_cpu_use_fusion_emitters=false, "
    "featnet_jax/xla_options.py): the train step compiles in ~0.75x and runs in ~0.8x the time "
    "of XLA's default fusion emitters here. An XLA_FLAGS value of that flag takes precedence.")


USER_ERROR_STATUS = 2      # bad input: one line on stderr
INTERRUPTED_STATUS = 130   # Ctrl-C: 128 + SIGINT, as shells report it
HELP_FLAGS = (app.HelpFlag, app.HelpfullFlag, app.HelpXMLFlag)   # HelpshortFlag is a HelpFlag
#: the project's packages: their warnings are printed as one line (:func:`format_warning`)
PROJECT_PACKAGES = ("featnet_jax", "experiments")
PROJECT_ROOT = Path(__file__).resolve().parents[1]
_python_format_warning = warnings.formatwarning


def is_project_warning(category: type[Warning], filename: str) -> bool:
    """Whether a warning is the project's own: its class is defined in, or it was issued
    from a file of, :data:`PROJECT_PACKAGES`."""
    if category.__module__.split(".")[0] in PROJECT_PACKAGES:
        return True
    try:
        return Path(filename).resolve().relative_to(PROJECT_ROOT).parts[0] in PROJECT_PACKAGES
    except (ValueError, IndexError, OSError):
        return False


def format_warning(message, category: type[Warning], filename: str, lineno: int,
                   line: str | None = None) -> str:
    """``warnings.formatwarning`` of the entry points: the project's own warnings
    (:func:`is_project_warning`) as one line, ``"warning: MESSAGE"``, without the source file
    and line a user has no use for; others as Python formats them."""
    if is_project_warning(category, filename):
        return f"warning: {message}\n"
    return _python_format_warning(message, category, filename, lineno, line)


def parse_flags(argv: list[str]) -> list[str]:
    """absl's flag parsing (``app.parse_flags_with_usage``), except that ``--help``,
    ``--helpshort``, ``--helpfull`` and ``--helpxml`` exit with status 0: absl prints the help
    and exits with 1, which reads as a failure to scripts."""
    try:
        return app.parse_flags_with_usage(argv)
    except SystemExit as e:
        if e.code == 1 and any(isinstance(frame.f_locals.get("self"), HELP_FLAGS)
                               for frame, _ in traceback.walk_tb(e.__traceback__)):
            sys.exit(0)
        raise


def run_main(main: Callable[[list[str]], int | None], resume: str = "") -> None:
    """``absl.app.run`` that turns a :class:`UserError` into one line on stderr and exit code 2,
    and Ctrl-C (KeyboardInterrupt) into one line (``resume`` says how to go on, e.g. "the same
    command resumes from the last checkpoint") and exit code 130, without a traceback; help
    flags exit 0 (:func:`parse_flags`). The persistent compilation cache of
    ``--compilation_cache`` is switched on first (and freed memory retained,
    ``--retain_freed_memory``, and XLA:CPU's loop emitters chosen, ``--xla_loop_emitters``,
    before any JAX computation). The project's warnings print as one line
    (:func:`format_warning`)."""
    warnings.formatwarning = format_warning

    def wrapped(argv: list[str]) -> int | None:
        # the imported modules' objects live until exit: frozen, the cyclic collector no longer
        # walks them in each full collection nor at interpreter shutdown (benchmarks/cli_startup.py)
        gc.freeze()
        try:
            if flags.FLAGS.retain_freed_memory:
                allocator.retain_freed_memory()
            xla_options.use_loop_emitters(flags.FLAGS.xla_loop_emitters)
            enable_compilation_cache(flags.FLAGS.compilation_cache)
            return main(argv)
        except (UserError, flags.Error) as e:   # flags.Error: e.g. a stray positional argument
            print(f"error: {e}", file=sys.stderr)
            sys.exit(USER_ERROR_STATUS)
        except KeyboardInterrupt:
            # on a terminal the line starts after the "^C" (and any progress bar) it echoed
            print(("\n" if sys.stderr.isatty() else "") + "interrupted (Ctrl-C)"
                  + (f"; {resume}" if resume else ""), file=sys.stderr)
            sys.stdout.flush()
            sys.stderr.flush()
            # not sys.exit: interpreter shutdown with XLA work cut short segfaults (seen in
            # train); what is committed (finished checkpoints, written files) stays
            os._exit(INTERRUPTED_STATUS)

    adopt_project_flags(sys.argv[0])
    app.run(wrapped, flags_parser=parse_flags)


def adopt_project_flags(main_module: str) -> None:
    """Make every flag that a module of :data:`PROJECT_PACKAGES` defined (this module's
    ``--compilation_cache`` and :func:`define_model_flags`, ``_preparation``'s
    ``define_preparation_flags``) a key flag of ``main_module`` (``sys.argv[0]``): absl's
    ``--help`` lists only the main module's key flags, and would leave those to ``--helpfull``
    (tests/test_cli_help.py checks every entry point)."""
    for module, module_flags in flags.FLAGS.flags_by_module_dict().items():
        if module.split(".")[0] in PROJECT_PACKAGES:
            for flag in module_flags:
                flags.FLAGS.register_key_flag_for_module(main_module, flag)


def define_model_flags() -> None:
    """The weights and inference flags shared by register, evaluate, extract and visualize
    (``None`` keeps the value of the weights' config; config.inference_config applies them)."""
    flags.DEFINE_string("checkpoint", None, "Weights: a .msgpack file / weights folder, or a "
                        "training workdir (Orbax checkpoints). Default: the shipped weights "
                        "(--weights).")
    shipped = ", ".join(pretrained.available_weights()) or "none"
    flags.DEFINE_string("weights", None, "Shipped weights by name (featnet_jax/weights/"
                        f"NAME.msgpack), instead of --checkpoint; shipped: {shipped}. Default: "
                        f"'{pretrained.DEFAULT_NAME}'.")
    flags.DEFINE_float("nms_radius", None, "Non-maximum suppression radius r_nms, metres "
                       "(default from the weights' config: 0.5). The answer is judged by the "
                       "trust rule calibrated at the nearest of "
                       + ", ".join(f"{r:g}" for r in sorted(TRUST_RULES)) + " m.")
    flags.DEFINE_float("cluster_radius", None, "The cluster ball of the detector and the "
                       "descriptor, metres (default from the weights' config: 4.0 for the "
                       "shipped default, trained at the paper's 2.0). The trust rules were "
                       "calibrated at the default's.")
    flags.DEFINE_float("beta", None, "Drop keypoints with attention < beta * max attention "
                       "(default from the weights' config: 0.01).")
    flags.DEFINE_integer("max_keypoints", None, "Keypoints kept per cloud, M (default 1024).")
    flags.DEFINE_enum("matmul_dtype", None, ["float32", "bfloat16"],
                      "Operand type of the networks' per-point matrix products (default from the "
                      "weights' config: float32). bfloat16: mixed precision, detect_and_describe "
                      "~1.8x faster on CPUs with AVX512-BF16/AMX (BUILD_NOTES.md), slower "
                      "without them.")
    flags.DEFINE_integer("detector_nsample", None, "Points per ball the detector sees (default "
                         "from the weights' config: 0 = all 64); fewer is faster "
                         "(README 'Speed').")
    flags.DEFINE_integer("detector_stride", None, "Every k-th point is a detector centre and "
                         "keypoint candidate (default from the weights' config: 1 = every "
                         "point); larger is faster (README 'Speed').")


def inference_config_from_flags(config):
    """``config`` (the weights' FeatNetConfig) with the inference flags of
    :func:`define_model_flags` applied (config.inference_config; UserError when out of range)."""
    from featnet_jax.config import inference_config
    f = flags.FLAGS
    return inference_config(config, f.nms_radius, f.beta, f.max_keypoints, f.matmul_dtype,
                            f.detector_nsample, f.detector_stride, f.cluster_radius)


def parse_methods(text: str, valid, flag: str) -> list[str]:
    """The names of the comma-separated value ``text`` of the flag ``flag`` (e.g.
    ``"--methods"``), in order without repeats; ``UserError`` naming the flag for an unknown
    name or none."""
    ms = [m.strip() for m in text.split(",") if m.strip()]
    bad = [m for m in ms if m not in valid]
    if not ms or bad:
        raise UserError(f"{flag}: unknown {bad or '(none given)'}; choose from "
                        f"{', '.join(valid)}")
    return list(dict.fromkeys(ms))
