"""What the entry points say about a problematic input cloud (issue 27, point 4): the project's
warnings as one line without their source, a cloud of duplicates named as such, float32
coordinates too coarse for their size, and no internal function name in the error."""
from __future__ import annotations

import warnings

import numpy as np

from _cli import run_cli

from experiments import _cli
from featnet_jax.io import PointCloudWarning, write_bin


def test_format_warning_one_line_for_the_projects_own():
    line = _cli.format_warning(PointCloudWarning("scan.bin: removed 3 of 50 points"),
                               PointCloudWarning, "/elsewhere/x.py", 175,
                               "    points, _ = clean_points(...)")
    assert line == "warning: scan.bin: removed 3 of 50 points\n"
    own = _cli.format_warning("cache disabled", UserWarning,
                              str(_cli.PROJECT_ROOT / "featnet_jax" / "io.py"), 9)
    assert own == "warning: cache disabled\n"     # a plain UserWarning issued by the project
    other = _cli.format_warning("deprecated", DeprecationWarning, "/site-packages/lib.py", 12,
                                "x = 1")
    assert other == warnings.formatwarning("deprecated", DeprecationWarning,
                                           "/site-packages/lib.py", 12, "x = 1")
    assert "lib.py:12" in other


def test_register_prints_input_warnings_as_one_line(tmp_path):
    """A float32 .bin of 20,000 copies of one point at UTM coordinates, with 100 NaN rows:
    three lines on stderr (two warnings, the error), each naming the file, none with a source
    line or an internal name."""
    rows = np.tile([[500_010.0, 5_000_020.0, 100.0]], (20100, 1))
    rows[::201] = np.nan
    path = tmp_path / "scan.bin"
    write_bin(path, rows)
    r = run_cli("register", f"--src={path}", f"--tgt={path}")
    assert r.returncode == 2, r.stderr
    lines = [ln for ln in r.stderr.splitlines() if ln.strip()]
    assert lines == [
        f"warning: {path}: its coordinates are float32 values as large as 5e+06 m, where float32 "
        "steps are 0.5 m: its points were rounded to 0.5 m when stored, and registration "
        "errors of up to about 0.5 m follow; store such clouds in float64 (.npy, .ply, .las) "
        "or relative to a local origin",
        f"warning: {path}: removed 100 of 20100 points with NaN/Inf coordinates",
        f"error: {path}: its 20,000 points are copies of 1 distinct point; the model needs at "
        "least 64 distinct points"], r.stderr
    for leak in (".py:", "PointCloudWarning", "clean_points", "detect_and_describe"):
        assert leak not in r.stderr
