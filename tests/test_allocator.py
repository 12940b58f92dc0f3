"""featnet_jax.allocator: freed memory stays mapped in the process (so that a buffer allocated
again reuses resident pages), and glibc's behaviour, handing large freed blocks back to the
system, is what ``enabled=False`` gives. Each case runs in a fresh process: the setting is
process-wide."""
import subprocess
import sys
import textwrap

import pytest

from featnet_jax import allocator

pytestmark = pytest.mark.skipif(allocator._libc() is None,
                                reason="not glibc: retain_freed_memory does nothing here")

# resident MiB kept after a 256 MiB buffer is allocated, filled and freed
_CODE = textwrap.dedent("""
    import os, sys
    import numpy as np
    from featnet_jax import allocator
    assert allocator.retain_freed_memory(sys.argv[1] == "retained")
    def resident_mib():
        with open("/proc/self/statm") as f:
            return int(f.read().split()[1]) * os.sysconf("SC_PAGE_SIZE") / 2**20
    r0 = resident_mib()
    a = np.ones(64 * 2**20, np.float32)
    a += 1.0
    del a
    print(resident_mib() - r0)
""")


def _kept_mib(mode: str) -> float:
    out = subprocess.run([sys.executable, "-c", _CODE, mode], capture_output=True, text=True,
                         timeout=120)
    assert out.returncode == 0, out.stderr[-2000:]
    return float(out.stdout.strip().splitlines()[-1])


def test_freed_memory_stays_mapped_only_when_retained():
    assert _kept_mib("retained") > 200
    assert _kept_mib("default") < 50
