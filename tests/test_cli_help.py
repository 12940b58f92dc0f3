"""Every flag an entry point defines for its users is listed by its ``--help`` (issue 27: the
preparation flags of register showed only under ``--helpfull``), whichever module defines it
(the entry point, experiments/_cli.py, experiments/_preparation.py, ...)."""
from __future__ import annotations

import json
import os
import re
import subprocess
import sys

import pytest

from _cli import ENTRY_POINTS, REPO

#: packages whose absl flags are the project's (absl's own, Orbax's and JAX's are not)
PROJECT_PACKAGES = ("experiments", "featnet_jax", "configs")

# Runs ``experiments.<name> --help`` as ``python -m`` does (runpy, as __main__, sys.argv[0] its
# file) and, at exit, prints every absl flag by the module that defined it: one process gives
# both the real help text and the flags behind it.
DRIVER = r"""
import atexit, json, runpy, sys
from absl import flags

def dump():
    by_module = flags.FLAGS.flags_by_module_dict()
    defined = {m: sorted(f.name for f in fl) for m, fl in by_module.items()}
    sys.stderr.write("\nDEFINED " + json.dumps(defined) + "\n")

atexit.register(dump)
name = sys.argv[1]
sys.argv = [name, "--help"]
runpy.run_module(name, run_name="__main__", alter_sys=True)
"""
#: a flag's entry in absl's help: ``  --name: ...`` or ``  --[no]name: ...``
HELP_ENTRY = re.compile(r"^\s+--(?:\[no\])?(\w+):", re.MULTILINE)


def is_project_module(module: str) -> bool:
    """Whether absl's module name (a dotted name, or the main module's file path) is the
    project's."""
    if os.path.isabs(module):
        return os.path.realpath(module).startswith(str(REPO) + os.sep)
    return module.split(".")[0] in PROJECT_PACKAGES


@pytest.mark.parametrize("name", ENTRY_POINTS)
def test_help_lists_every_project_flag(name):
    r = subprocess.run([sys.executable, "-c", DRIVER, f"experiments.{name}"], cwd=REPO,
                       capture_output=True, text=True, timeout=300,
                       env=dict(os.environ, JAX_PLATFORMS="cpu"))
    assert r.returncode == 0 and "Traceback" not in r.stderr, r.stderr
    defined = json.loads(r.stderr.split("\nDEFINED ")[-1])
    project = {f: m for m, names in defined.items() if is_project_module(m) for f in names}
    assert len(project) >= 4, (name, defined)          # its own flags and _cli.py's at least
    listed = set(HELP_ENTRY.findall(r.stdout))
    missing = sorted(f"--{f} (defined in {m})" for f, m in project.items() if f not in listed)
    assert not missing, f"experiments.{name} --help does not list: {', '.join(missing)}"
