"""XLA:CPU code generation: the loop emitters, for faster compiles and a faster train step.

XLA:CPU turns each fusion of element-wise and reduction ops into machine code with one of two
emitters: the newer MLIR *fusion emitters* (its default) or the older *loop emitters*
(``--xla_cpu_use_fusion_emitters=false``). On this project's programs the loop emitters compile
faster and the code runs faster (``python benchmarks/emitters.py``: each in child processes of
their own, alternating, on a 2-core Xeon without AVX512-BF16; BUILD_NOTES.md, ninth session):

- the packed paper-configuration train step: 0.78-0.83x the time a step (4.74 -> 3.70 s),
  0.74x the set-up and compile (59 -> 44 s);
- ``detect_and_describe`` on the 16,384-point example cloud: 0.86x the time (1.90 -> 1.62 s),
  0.71x the compile (13.6 -> 9.7 s);
- the test suite: 16:55 -> 12:13 (compiling is most of its time).

XLA reads ``XLA_FLAGS`` once, when the first backend starts, so :func:`use_loop_emitters` must run
before any JAX computation. The command-line entry points call it at start-up
(``--xla_loop_emitters``, default on); library users may call it first thing, or set the flag in
their environment. Other backends (GPU) ignore the flag. XLA aborts on a flag it does not know,
so it is only added with jaxlib >= 0.10 (measured with 0.10.2; older versions are left alone).
"""
from __future__ import annotations

import os
import warnings

#: the XLA flag and its value for the loop emitters
FLAG = "--xla_cpu_use_fusion_emitters"
LOOP_EMITTERS = f"{FLAG}=false"
#: the oldest jaxlib the flag is added for
MIN_JAXLIB = (0, 10)


def _jaxlib_version() -> tuple[int, ...]:
    import jaxlib.version
    return tuple(int(x) for x in jaxlib.version.__version__.split(".")[:2] if x.isdigit())


def _backend_started() -> bool:
    from jax._src import xla_bridge
    return xla_bridge.backends_are_initialized()


def use_loop_emitters(enabled: bool = True) -> bool:
    """Add ``--xla_cpu_use_fusion_emitters=false`` to ``XLA_FLAGS`` for the backend this
    process is about to start (``enabled=False``: leave ``XLA_FLAGS`` as it is).

    A value of the flag that is already in ``XLA_FLAGS`` is kept (the user's choice). Returns
    True when the loop emitters will be used; warns and changes nothing once a backend has
    started (too late: XLA has read its flags), and changes nothing with a jaxlib older than
    :data:`MIN_JAXLIB`.
    """
    flags = os.environ.get("XLA_FLAGS", "").split()
    mine = [f for f in flags if f == FLAG or f.startswith(FLAG + "=")]
    if mine:
        return mine[-1] in (LOOP_EMITTERS, f"{FLAG}=0")
    if not enabled or _jaxlib_version() < MIN_JAXLIB:
        return False
    if _backend_started():
        warnings.warn(f"{LOOP_EMITTERS} not set: a JAX backend has already started")
        return False
    os.environ["XLA_FLAGS"] = " ".join(flags + [LOOP_EMITTERS])
    return True
