"""README.md's Python snippet runs verbatim on a fresh clone (no ../shared): extracted and run
in a subprocess from an empty folder."""
from __future__ import annotations

import os
import re
import subprocess
import sys

from _cli import CACHE, REPO

SNIPPET = re.compile(r"## Use it from Python\n\n```python\n(.*?)```", re.S)


def test_readme_python_snippet_runs(tmp_path):
    text = (REPO / "README.md").read_text()
    m = SNIPPET.search(text)
    assert m, "README.md: no ```python block under '## Use it from Python'"
    code = m.group(1)
    assert "../shared" not in code
    env = dict(os.environ, JAX_PLATFORMS="cpu", PYTHONPATH=str(REPO), **CACHE)
    r = subprocess.run([sys.executable, "-c", code], cwd=tmp_path, capture_output=True,
                       text=True, timeout=900, env=env)
    assert r.returncode == 0, r.stderr
    assert r.stdout.startswith(("True None ", "False ")), r.stdout   # success, failure, ...
