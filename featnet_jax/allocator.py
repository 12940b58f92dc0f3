"""Keep freed memory in the process: no page faults for XLA:CPU's large temporary buffers.

XLA:CPU takes the buffers of a compiled step (activations, gradients, the zero-filled
accumulators of a ``lax.scan``'s backward pass) from ``malloc``, on the calling thread and on its
worker threads. glibc gives each thread that allocates an arena of its own, made of 64 MB heaps
that are unmapped again once their blocks are freed, and serves blocks above its mmap threshold
with a fresh ``mmap``; either way, the next step touches those pages for the first time again
and the kernel zero-fills them one 4 KiB page fault at a time. The packed paper-configuration
train step took ~248,000 minor page faults (~1 GB of fresh pages) every step.

:func:`retain_freed_memory` tells glibc (``mallopt``) to use one arena, to serve every block from
its heap and never to trim it, so a step's buffers reuse pages that are already mapped: once
the heap has grown to the step's needs (the first few steps), 0 page faults a step and 0.87x
the train step's time (``python benchmarks/allocator.py``, each mode in processes of its own,
alternating). The process keeps the memory of its largest step
(which it needed anyway); results are bit-identical. The command-line entry points call it at
start-up (``--retain_freed_memory``, default on); library users may call it once, first thing.
On a C library other than glibc it does nothing and returns False.
"""
from __future__ import annotations

import ctypes
import ctypes.util
import functools

# mallopt parameters (glibc <malloc.h>) and the defaults restored by enabled=False
M_TRIM_THRESHOLD = -1
M_MMAP_MAX = -4
M_ARENA_MAX = -8
DEFAULT_TRIM_THRESHOLD = 128 * 1024
DEFAULT_MMAP_MAX = 65536
TRIM_NEVER = -1   # mallopt(3): a trim threshold of -1 disables trimming completely


@functools.lru_cache(maxsize=1)
def _libc():
    """glibc's handle, or None when the C library is another one (no ``mallopt``)."""
    name = ctypes.util.find_library("c")
    try:
        lib = ctypes.CDLL(name)
        lib.mallopt.argtypes = [ctypes.c_int, ctypes.c_int]
        lib.mallopt.restype = ctypes.c_int
        lib.malloc_trim.argtypes = [ctypes.c_size_t]
        lib.malloc_trim.restype = ctypes.c_int
        getattr(lib, "gnu_get_libc_version")
    except (OSError, AttributeError, TypeError):
        return None
    return lib


def retain_freed_memory(enabled: bool = True) -> bool:
    """One arena, every allocation from the heap, never trimmed (``enabled``); or glibc's
    default thresholds back and free heap memory given back to the system (``enabled=False``;
    the arena limit stays).

    Process-wide; affects allocations made after the call, and threads that have not allocated
    yet (call it before JAX runs anything). Returns True when the setting was applied, False on
    a C library without ``mallopt`` (nothing changed).
    """
    lib = _libc()
    if lib is None:
        return False
    if enabled:
        ok = (lib.mallopt(M_MMAP_MAX, 0) and lib.mallopt(M_TRIM_THRESHOLD, TRIM_NEVER)
              and lib.mallopt(M_ARENA_MAX, 1))
    else:
        ok = (lib.mallopt(M_MMAP_MAX, DEFAULT_MMAP_MAX)
              and lib.mallopt(M_TRIM_THRESHOLD, DEFAULT_TRIM_THRESHOLD))
        lib.malloc_trim(0)
    return bool(ok)
