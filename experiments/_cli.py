"""Shared helpers of the command-line entry points."""
from __future__ import annotations

import sys
from typing import Callable

from absl import app

from featnet_jax.errors import UserError


def run_main(main: Callable[[list[str]], int | None]) -> None:
    """``absl.app.run`` that turns a :class:`UserError` into one line on stderr and exit code 2."""

    def wrapped(argv: list[str]) -> int | None:
        try:
            return main(argv)
        except UserError as e:
            print(f"error: {e}", file=sys.stderr)
            sys.exit(2)

    app.run(wrapped)


def define_model_flags() -> None:
    """The weights and inference flags shared by register, evaluate, extract and visualize
    (``None`` keeps the value of the weights' config; protocol.inference_config applies them)."""
    from absl import flags

    flags.DEFINE_string("checkpoint", None, "Weights: a .msgpack file / weights folder, or a "
                        "training workdir (Orbax checkpoints). Default: the shipped weights.")
    flags.DEFINE_float("nms_radius", None, "Non-maximum suppression radius r_nms, metres "
                       "(default from the weights' config: 0.5).")
    flags.DEFINE_float("beta", None, "Drop keypoints with attention < beta * max attention "
                       "(default from the weights' config: 0.01).")
    flags.DEFINE_integer("max_keypoints", None, "Keypoints kept per cloud, M (default 1024).")
    flags.DEFINE_enum("matmul_dtype", None, ["float32", "bfloat16"],
                      "Operand type of the networks' per-point matrix products (default from the "
                      "weights' config: float32). bfloat16: mixed precision, detect_and_describe "
                      "~1.8x faster on CPUs with AVX512-BF16/AMX (BUILD_NOTES.md), slower "
                      "without them.")
