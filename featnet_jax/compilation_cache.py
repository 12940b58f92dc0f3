"""JAX's persistent compilation cache for the library and the entry points, and what compiled.

XLA compiles every jitted program the first time a process calls it with new shapes (about 10 s
for :func:`~featnet_jax.inference.detect_and_describe` on the 16,384-point example cloud on a
2-core CPU). JAX can keep the compiled programs in a folder, so that a later process loads them
instead (seconds less on every run after the first). :func:`enable_compilation_cache` points
JAX at :func:`default_cache_dir`, the folder every entry point uses too
(``experiments/_cli.py``, ``--compilation_cache``), so the Python API and the command lines
share one cache.

``import featnet_jax`` calls :func:`enable_default_cache`: it turns the cache on in
:func:`default_cache_dir` unless the user has chosen already (``jax_compilation_cache_dir`` set,
e.g. by ``$JAX_COMPILATION_CACHE_DIR`` or ``jax.config.update`` before the import) or turned it
off with ``FEATNET_JAX_COMPILATION_CACHE=none`` (:data:`ENV`, which the entry points' default
honours too). Results never depend on the cache.

:func:`watch_compilation` records what XLA did in a block (programs compiled, programs read from
the cache, seconds), so that a command says "includes JIT compilation" only when it compiled.
"""
from __future__ import annotations

import contextlib
import hashlib
import os
import platform
import threading
import warnings
from collections.abc import Iterator
from dataclasses import dataclass

#: environment variable: ``none`` (or another of :data:`OFF_VALUES`) turns off the cache that
#: ``import featnet_jax`` and the entry points enable by default (the folder:
#: ``$JAX_COMPILATION_CACHE_DIR``, :func:`default_cache_dir`)
ENV = "FEATNET_JAX_COMPILATION_CACHE"
#: values of :data:`ENV` and of ``--compilation_cache`` that turn the cache off
OFF_VALUES = ("", "none", "off", "0", "false", "no")

#: JAX's monitoring events (jax/_src/dispatch.py, jax/_src/compiler.py, jax 0.10): one backend
#: compile (XLA compiling a program, or reading it from the persistent cache) and a cache hit
#: (recorded inside the backend compile it serves)
BACKEND_COMPILE_EVENT = "/jax/core/compile/backend_compile_duration"
CACHE_HIT_EVENT = "/jax/compilation_cache/cache_hits"
#: tracing a jitted function to a jaxpr and lowering it to MLIR: done again in every new process
#: (cache hit or not), as part of what a first call costs
TRACE_EVENTS = ("/jax/core/compile/jaxpr_trace_duration",
                "/jax/core/compile/jaxpr_to_mlir_module_duration")
#: compiling below this many seconds in a block is not reported as "compiled": small helper
#: programs (a pad, a reduction) compile in milliseconds in every process, since JAX does not
#: cache programs that compile faster than ``jax_persistent_cache_min_compile_time_secs`` (1 s)
REPORT_COMPILE_S = 0.5


def _cpu_fingerprint() -> str:
    """Short hash of this CPU's model and instruction-set flags: cached executables of XLA:CPU
    are compiled for the host's ISA, so machines sharing a home folder get separate caches."""
    text = platform.machine() + platform.processor()
    try:
        with open("/proc/cpuinfo") as fh:
            text += "".join(sorted({ln for ln in fh if ln.startswith(("model name", "flags"))}))
    except OSError:
        pass
    return hashlib.sha1(text.encode()).hexdigest()[:10]


def default_cache_dir() -> str:
    """The cache folder shared by the library and the entry points: ``$JAX_COMPILATION_CACHE_DIR``,
    else ``~/.cache/featnet_jax/xla-<jax version>-<CPU hash>`` (``$XDG_CACHE_HOME`` honoured):
    one folder per JAX version and per CPU."""
    env = os.environ.get("JAX_COMPILATION_CACHE_DIR")
    if env:
        return env
    import jax

    base = os.environ.get("XDG_CACHE_HOME") or os.path.join(os.path.expanduser("~"), ".cache")
    return os.path.join(base, "featnet_jax", f"xla-{jax.__version__}-{_cpu_fingerprint()}")


def is_off(value: str) -> bool:
    """Whether ``value`` (of :data:`ENV` or ``--compilation_cache``) turns the cache off."""
    return value.strip().lower() in OFF_VALUES


def env_turns_off() -> bool:
    """Whether :data:`ENV` is set to turn the default cache off."""
    value = os.environ.get(ENV)
    return value is not None and is_off(value)


def _set_cache_dir(path: str | None) -> None:
    """``jax_compilation_cache_dir = path``; JAX's cache object is reset when the folder changes,
    so that the new one also holds after this process has compiled (JAX decides once, at its
    first compile, whether and where it caches)."""
    import jax
    from jax.experimental.compilation_cache import compilation_cache as jax_cache

    if jax.config.jax_compilation_cache_dir != path:
        jax.config.update("jax_compilation_cache_dir", path)
        jax_cache.reset_cache()


def enable_compilation_cache(path: str | None = None) -> str | None:
    """Point JAX's persistent compilation cache at ``path``, created when missing.

    Args:
      path: the folder; None: :func:`default_cache_dir`, or off when :data:`ENV` says so;
        ``'none'`` (or another of :data:`OFF_VALUES`, ``''``): turn the cache off.

    Returns:
      the folder used, or None: off, or the folder cannot be created (a warning, no error; the
      setting is then left as it was).
    """
    if path is None:
        path = "none" if env_turns_off() else default_cache_dir()
    if is_off(path):
        _set_cache_dir(None)
        return None
    try:
        os.makedirs(path, exist_ok=True)
    except OSError as e:
        warnings.warn(f"compilation cache disabled: cannot create {path}: {e}")
        return None
    _set_cache_dir(path)
    return path


def enable_default_cache() -> str | None:
    """What ``import featnet_jax`` does: :func:`enable_compilation_cache` in
    :func:`default_cache_dir`, unless ``jax_compilation_cache_dir`` is set already (the user's
    choice is kept) or :data:`ENV` turns it off. Quiet: a folder that cannot be created leaves
    the cache off. Returns the folder in use, or None."""
    import jax

    current = jax.config.jax_compilation_cache_dir
    if current:
        return current
    if env_turns_off():
        return None
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        return enable_compilation_cache()


@dataclass
class Compilation:
    """What XLA did during a :func:`watch_compilation` block (the calling thread's programs).

    Attributes:
      compiled: programs XLA compiled (not in the persistent cache, or no cache).
      loaded: programs read from the persistent cache instead.
      compile_s: seconds XLA spent compiling them.
      load_s: seconds spent reading (and loading) the cached ones.
      trace_s: seconds tracing and lowering jitted functions (done in every new process, cached
        or not).
    """

    compiled: int = 0
    loaded: int = 0
    compile_s: float = 0.0
    load_s: float = 0.0
    trace_s: float = 0.0

    @property
    def status(self) -> str:
        """``"compiled"`` (XLA compiled for at least :data:`REPORT_COMPILE_S` seconds),
        ``"cache"`` (else programs came from the persistent cache) or ``"none"`` (all were
        compiled already in this process, or only small helpers were compiled)."""
        if self.compile_s >= REPORT_COMPILE_S:
            return "compiled"
        return "cache" if self.loaded else "none"

    def note(self) -> str:
        """What a summary line says about it: ``"includes JIT compilation"``, ``"compiled
        from cache"`` or ``""``."""
        return {"compiled": "includes JIT compilation", "cache": "compiled from cache",
                "none": ""}[self.status]

    def to_dict(self) -> dict[str, float | int | str]:
        """JSON-able: ``status`` and the fields."""
        return {"status": self.status, "compiled": self.compiled, "loaded": self.loaded,
                "compile_s": self.compile_s, "load_s": self.load_s, "trace_s": self.trace_s}


@contextlib.contextmanager
def watch_compilation() -> Iterator[Compilation]:
    """``with watch_compilation() as c: ...``: ``c`` (a :class:`Compilation`) counts the programs
    compiled and read from the persistent cache by this thread inside the block (JAX's
    monitoring events; other threads' compiles are not counted). Filled in as the block runs."""
    record = Compilation()
    me = threading.get_ident()
    hit = [False]       # a cache hit is recorded inside the backend compile it serves

    def on_event(event: str, **kwargs) -> None:
        if event == CACHE_HIT_EVENT and threading.get_ident() == me:
            hit[0] = True

    def on_duration(event: str, duration: float, **kwargs) -> None:
        if threading.get_ident() != me:
            return
        if event == BACKEND_COMPILE_EVENT:
            if hit[0]:
                record.loaded += 1
                record.load_s += duration
            else:
                record.compiled += 1
                record.compile_s += duration
            hit[0] = False
        elif event in TRACE_EVENTS:
            record.trace_s += duration

    from jax import monitoring

    monitoring.register_event_listener(on_event)
    monitoring.register_event_duration_secs_listener(on_duration)
    try:
        yield record
    finally:
        monitoring.unregister_event_listener(on_event)
        monitoring.unregister_event_duration_listener(on_duration)
