"""The entry points' persistent compilation cache (experiments/_cli.py): where it goes, how it is
turned off, and that an unusable folder only warns."""
import os
import subprocess
import sys
from pathlib import Path

import jax
import pytest

from experiments import _cli

REPO = Path(__file__).resolve().parents[1]


@pytest.fixture
def restore_cache_dir():
    before = jax.config.jax_compilation_cache_dir
    yield
    jax.config.update("jax_compilation_cache_dir", before)


def test_off_with_none_or_empty(restore_cache_dir):
    assert _cli.enable_compilation_cache("none") is None
    assert _cli.enable_compilation_cache("") is None


def test_explicit_folder_is_created_and_used(tmp_path, restore_cache_dir):
    path = tmp_path / "a" / "b"
    assert _cli.enable_compilation_cache(str(path)) == str(path)
    assert path.is_dir() and jax.config.jax_compilation_cache_dir == str(path)


def test_default_honours_env_then_xdg(tmp_path, monkeypatch):
    monkeypatch.setenv("JAX_COMPILATION_CACHE_DIR", str(tmp_path / "env"))
    assert _cli.default_compilation_cache() == str(tmp_path / "env")
    monkeypatch.delenv("JAX_COMPILATION_CACHE_DIR")
    monkeypatch.setenv("XDG_CACHE_HOME", str(tmp_path / "xdg"))
    d = _cli.default_compilation_cache()
    assert d.startswith(str(tmp_path / "xdg" / "featnet_jax" / f"xla-{jax.__version__}-"))
    assert d == _cli.default_compilation_cache()          # stable on one machine


def test_unwritable_folder_warns_and_runs_without(tmp_path, restore_cache_dir):
    blocker = tmp_path / "file"
    blocker.write_text("x")
    before = jax.config.jax_compilation_cache_dir
    with pytest.warns(UserWarning, match="compilation cache disabled: cannot create"):
        assert _cli.enable_compilation_cache(os.path.join(blocker, "cache")) is None
    assert jax.config.jax_compilation_cache_dir == before


@pytest.mark.parametrize("module,expected", [
    ("register", ("--checkpoint", "--matmul_dtype", "--compilation_cache", "Examples:")),
    ("evaluate", ("--checkpoint", "--compilation_cache")),
    ("train", ("--compilation_cache",)),
])
def test_help_lists_the_shared_flags(module, expected):
    """--help shows the flags defined in experiments/_cli.py beside the module's own."""
    r = subprocess.run([sys.executable, "-m", f"experiments.{module}", "--help"], cwd=REPO,
                       capture_output=True, text=True, timeout=120)
    assert "Traceback" not in r.stderr, r.stderr        # (absl exits with status 1 on --help)
    for text in expected:
        assert text in r.stdout, (module, text)
