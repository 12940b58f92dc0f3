"""Whether a synthetic dataset folder is finished, and how to finish it (no JAX).

:func:`featnet_jax.sim.generate.generate` writes ``OUT/.config.json`` (its settings) first and
``OUT/COMPLETE`` last; a folder with the first and without the second is an interrupted run,
which the same ``make_synthetic`` command resumes (units already written are kept).
"""
from __future__ import annotations

import dataclasses
import json
import os
from pathlib import Path

from featnet_jax.sim.mixture_presets import preset_name as mixture_preset_name
from featnet_jax.sim.presets import PRESETS

MARKER = "COMPLETE"          # written last: the dataset is finished
SETTINGS = ".config.json"    # written first: version, seed and preset of the run


#: ``settings["kind"]`` of a training mixture (``sim/mixture.py``; ``make_synthetic``'s have none).
MIXTURE_KIND = "mixture"


def resume_command(root: str | os.PathLike, settings: dict) -> str:
    """The ``make_synthetic`` (or ``make_mixture``) command that resumes the run of
    ``settings`` in ``root``."""
    if settings.get("kind") == MIXTURE_KIND:
        name = mixture_preset_name(settings.get("config"))
        if name is None:
            return (f"featnet_jax.sim.mixture.make_mixture({str(root)!r}, <the MixtureConfig in "
                    f"{Path(root) / SETTINGS}>, seed={settings.get('seed')})")
        return (f"python -m experiments.make_mixture --preset={name} "
                f"--seed={settings.get('seed')} --out={root}")
    preset = settings.get("preset")
    names = [n for n, p in PRESETS.items() if dataclasses.asdict(p) == preset]
    if not names:   # a Preset built in Python, not one of the named presets
        return (f"featnet_jax.sim.generate.generate({str(root)!r}, <the Preset in "
                f"{Path(root) / SETTINGS}>, seed={settings.get('seed')})")
    return (f"python -m experiments.make_synthetic --preset={names[0]} "
            f"--seed={settings.get('seed')} --out={root}")


def unfinished_message(root: str | os.PathLike) -> str | None:
    """A message saying that ``root`` is an unfinished synthetic dataset and how to finish it,
    or None when it is not one (finished, or not made by the simulator)."""
    root = Path(root)
    settings_path = root / SETTINGS
    if not settings_path.is_file() or (root / MARKER).exists():
        return None
    try:
        settings = json.loads(settings_path.read_text())
    except (OSError, ValueError):
        settings = {}
    tool = "make_mixture" if settings.get("kind") == MIXTURE_KIND else "make_synthetic"
    return (f"{root}: the synthetic dataset is incomplete (no {MARKER} marker: {tool} "
            f"was interrupted); finish it with `{resume_command(root, settings)}`, which keeps "
            "what is already written and makes the rest")
