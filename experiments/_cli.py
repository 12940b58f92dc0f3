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
