"""The persistent compilation cache of the Python API (featnet_jax/compilation_cache.py): on at
``import featnet_jax`` in the entry points' folder, a user's own setting kept, off by an
environment variable; and the compile detector behind "includes JIT compilation"."""
import os
import subprocess
import sys
import time
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from featnet_jax import compilation_cache as cc

REPO = Path(__file__).resolve().parents[1]


@pytest.fixture
def restore_cache_dir():
    """The test session's cache folder afterwards (JAX's cache object reset with it, so that
    later compiles of this worker use the session's folder again)."""
    before = jax.config.jax_compilation_cache_dir
    yield
    cc._set_cache_dir(before)


def _import_and_report(env: dict, before: str = "") -> str:
    """``jax_compilation_cache_dir`` after ``import featnet_jax`` in a fresh process
    (``before``: Python run first)."""
    code = f"{before}\nimport jax, featnet_jax\nprint(jax.config.jax_compilation_cache_dir)"
    e = {k: v for k, v in os.environ.items()
         if k not in ("JAX_COMPILATION_CACHE_DIR", cc.ENV)}
    e.update(env, JAX_PLATFORMS="cpu", PYTHONPATH=str(REPO))
    r = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True,
                       timeout=300, env=e)
    assert r.returncode == 0, r.stderr
    return r.stdout.strip().splitlines()[-1]


@pytest.mark.parametrize("case", ["default", "jax_env", "user_config", "off"])
def test_import_enables_the_entry_points_cache_unless_told_otherwise(case, tmp_path):
    xdg = {"XDG_CACHE_HOME": str(tmp_path / "xdg")}
    if case == "default":        # the entry points' folder (experiments/_cli.py uses it too)
        got = _import_and_report(xdg)
        assert got.startswith(str(tmp_path / "xdg" / "featnet_jax" / f"xla-{jax.__version__}-"))
        assert Path(got).is_dir()
    elif case == "jax_env":      # JAX's own variable wins
        assert _import_and_report({**xdg, "JAX_COMPILATION_CACHE_DIR": str(tmp_path / "j")}) \
            == str(tmp_path / "j")
    elif case == "user_config":  # set by the user before the import: kept
        mine = str(tmp_path / "mine")
        assert _import_and_report(xdg, f"import jax; jax.config.update("
                                       f"'jax_compilation_cache_dir', {mine!r})") == mine
    else:                        # FEATNET_JAX_COMPILATION_CACHE=none: off
        assert _import_and_report({**xdg, cc.ENV: "none"}) == "None"
        assert not (tmp_path / "xdg").exists()


def test_enable_default_keeps_a_setting_and_honours_the_variable(tmp_path, monkeypatch,
                                                                 restore_cache_dir):
    jax.config.update("jax_compilation_cache_dir", str(tmp_path / "set"))
    assert cc.enable_default_cache() == str(tmp_path / "set")
    jax.config.update("jax_compilation_cache_dir", None)
    monkeypatch.setenv(cc.ENV, "off")
    assert cc.enable_default_cache() is None and jax.config.jax_compilation_cache_dir is None
    assert cc.enable_compilation_cache() is None                  # the entry points' default
    assert cc.enable_compilation_cache(str(tmp_path / "f")) == str(tmp_path / "f")   # explicit
    jax.config.update("jax_compilation_cache_dir", None)
    monkeypatch.delenv(cc.ENV)
    monkeypatch.setenv("JAX_COMPILATION_CACHE_DIR", str(tmp_path / "env"))
    assert cc.enable_default_cache() == str(tmp_path / "env")
    assert jax.config.jax_compilation_cache_dir == str(tmp_path / "env")


def test_off_clears_the_setting(tmp_path, restore_cache_dir):
    assert cc.enable_compilation_cache(str(tmp_path)) == str(tmp_path)
    assert cc.enable_compilation_cache("none") is None
    assert jax.config.jax_compilation_cache_dir is None


def _fresh_program():
    """A new jitted function (new to this process and, by its constant, to any cache)."""
    k = float(time.time_ns() % 1_000_003)

    def program(x):
        return jnp.sin(x) * k + jnp.cumsum(x)
    return jax.jit(program), k


def test_watch_reports_a_compile_once_per_shape():
    f, _ = _fresh_program()
    x = jnp.arange(37.0)
    with cc.watch_compilation() as first:
        f(x).block_until_ready()
    with cc.watch_compilation() as second:
        f(x).block_until_ready()
    with cc.watch_compilation() as other_shape:
        f(jnp.arange(41.0)).block_until_ready()
    assert first.compiled >= 1 and first.compile_s > 0
    assert second.compiled == second.loaded == 0 and second.status == "none"
    assert second.note() == ""
    assert other_shape.compiled >= 1


def test_watch_reports_a_persistent_cache_hit(tmp_path, restore_cache_dir):
    """The same program from a second jit object (as a new process sees it) is read from the
    cache: loaded, not compiled."""
    cc.enable_compilation_cache(str(tmp_path / "cache"))
    before = jax.config.jax_persistent_cache_min_compile_time_secs
    jax.config.update("jax_persistent_cache_min_compile_time_secs", 0.0)
    try:
        k = float(time.time_ns() % 1_000_003)

        def make():
            def program(x):
                return jnp.cos(x) * k
            return jax.jit(program)

        x = jnp.arange(29.0)
        with cc.watch_compilation() as first:
            make()(x).block_until_ready()
        with cc.watch_compilation() as again:
            make()(x).block_until_ready()
    finally:
        jax.config.update("jax_persistent_cache_min_compile_time_secs", before)
    assert first.compiled >= 1 and first.loaded == 0
    assert again.loaded >= 1 and again.compiled == 0
    assert again.status == "cache" and again.note() == "compiled from cache"


def test_status_and_note():
    assert cc.Compilation(compiled=3, compile_s=4.0).note() == "includes JIT compilation"
    # small helpers compile in every process (JAX does not cache sub-second compiles)
    assert cc.Compilation(compiled=7, loaded=1, compile_s=0.15).status == "cache"
    assert cc.Compilation(compiled=2, compile_s=0.05).status == "none"
    assert cc.Compilation().to_dict()["status"] == "none"


def test_register_records_what_compiled():
    """pipeline.register's ``compilation``: the first registration at a configuration new to
    the process compiles (or reads the cache); the same again compiles nothing."""
    from _cli import random_variables
    from featnet_jax.pipeline import register
    from featnet_jax.preparation import Preparation

    variables, cfg = random_variables()
    cfg = cfg.replace(max_keypoints=40)          # a static config no other test compiles
    rng = np.random.default_rng(0)
    src = rng.uniform(-8.0, 8.0, (300, 3)).astype(np.float32)
    tgt = src + np.float32([0.5, 0.0, 0.0])
    as_given = Preparation(voxel_size=0, num_points=0, level="off")
    first = register(src, tgt, variables, cfg, preparation=as_given)
    again = register(src, tgt, variables, cfg, preparation=as_given)
    assert set(first.compilation) == {"features_src", "features_tgt"}
    c = first.compilation["features_src"]
    assert c.compiled + c.loaded >= 1
    assert all(v.compiled == v.loaded == 0 and v.status == "none"
               for v in again.compilation.values())
    assert first.compilation["features_tgt"].compiled == 0      # the source's shape
