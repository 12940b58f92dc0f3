"""Multi-host training: two local processes (``--coordinator_address/--num_processes/--process_id``,
one CPU device each, CPU collectives over gloo) give the same run as one process with two devices,
also when stopped and resumed: same losses and validation in ``metrics.jsonl``, same final
parameters in the shared checkpoints."""
import json
import os
import socket
import subprocess
import sys
from pathlib import Path

import jax
import numpy as np
import pytest

from featnet_jax.checkpointing import restore_variables

sys.path.insert(0, str(Path(__file__).parent))
import _layouts  # noqa: E402
from _cli import CACHE, REPO, xla_flags  # noqa: E402

# the full phase only (a multi-host run of both phases differs in nothing but one more compile;
# the phase hand-over is tested in one process, tests/test_train_loop.py): global steps 3..6
STEPS = ["--phase=full", "--set=pretrain_steps=2", "--set=full_steps=4",
         "--set=checkpoint_every_steps=2", "--set=eval_every_steps=2"]


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("localhost", 0))
        return s.getsockname()[1]


def _cmd(data_dir, workdir, *extra):
    return [sys.executable, "-m", "experiments.train", "--dataset=tiny", f"--data_dir={data_dir}",
            f"--workdir={workdir}", "--noprogress", *STEPS, *extra]


def _env(devices: int):
    # CACHE: the test session's compilation cache (the restarted run reuses the first's compiles)
    return dict(os.environ, XLA_FLAGS=xla_flags(devices),
                JAX_PLATFORMS="cpu", **CACHE)


def _losses(workdir):
    rows = [json.loads(x) for x in (Path(workdir) / "metrics.jsonl").read_text().splitlines()]
    return [(r["global_step"], r["loss"], r.get("fpr95")) for r in rows]


_PROBE = """
import sys, jax, numpy as np, jax.numpy as jnp
from jax.sharding import Mesh, NamedSharding, PartitionSpec as P
jax.distributed.initialize(coordinator_address=sys.argv[1], num_processes=2,
                           process_id=int(sys.argv[2]))
mesh = Mesh(np.asarray(jax.devices()), ("data",))
x = jax.make_array_from_process_local_data(NamedSharding(mesh, P("data")),
                                           np.ones((1,), np.float32))
assert float(jax.jit(jnp.sum, out_shardings=NamedSharding(mesh, P()))(x)) == 2.0
"""


def _collectives_available() -> str | None:
    """None when two local JAX processes can run a collective here, else why not."""
    addr = f"localhost:{_free_port()}"
    procs = [subprocess.Popen([sys.executable, "-c", _PROBE, addr, str(i)], env=_env(1),
                              stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
             for i in range(2)]
    try:
        outs = [p.communicate(timeout=120)[0] for p in procs]
    except subprocess.TimeoutExpired:
        for p in procs:
            p.kill()
        return "two local JAX processes did not connect within 120 s"
    if any(p.returncode for p in procs):
        return "multi-process CPU collectives are unavailable here: " + outs[0].strip()[-300:]
    return None


@pytest.mark.slow
def test_two_processes_equal_one_process_with_two_devices(tmp_path):
    why = _collectives_available()
    if why:
        pytest.skip(why)
    data = tmp_path / "data"
    _layouts.write_train_layout(data, num_places=6, clouds_per_place=2, points_per_place=300)
    _layouts.write_clusters_layout(data, num_pairs=8, points=60)

    single = subprocess.run(_cmd(data, tmp_path / "one"), env=_env(2), cwd=REPO,
                            capture_output=True, text=True, timeout=600)
    assert single.returncode == 0, single.stderr[-3000:]

    def two_processes(*extra):
        port = _free_port()
        procs = [subprocess.Popen(
            _cmd(data, tmp_path / "two", f"--coordinator_address=localhost:{port}",
                 "--num_processes=2", f"--process_id={i}", *extra),
            env=_env(1), cwd=REPO, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
            for i in range(2)]
        outs = []
        for p in procs:
            try:
                outs.append(p.communicate(timeout=600)[0])
            except subprocess.TimeoutExpired:
                for q in procs:
                    q.kill()
                pytest.fail("multi-process training did not finish in 600 s")
        for p, out in zip(procs, outs):
            assert p.returncode == 0, out[-3000:]
        return outs

    outs = two_processes("--stop_at_step=4")      # global step 4 = full step 2, then "killed"
    assert "devices: 2 x cpu" in outs[0]          # each process sees the global mesh
    outs = two_processes()                        # restarted: resumes full at step 2
    assert "resuming from step 2" in outs[0]

    one, two = _losses(tmp_path / "one"), _losses(tmp_path / "two")
    assert [r[0] for r in two] == [r[0] for r in one] == [3, 4, 5, 6]
    np.testing.assert_allclose([r[1] for r in two], [r[1] for r in one], rtol=1e-5)
    assert [r[2] for r in two] == [r[2] for r in one]
    v1, _ = restore_variables(tmp_path / "one", which="latest")
    v2, _ = restore_variables(tmp_path / "two", which="latest")
    for a, b in zip(jax.tree_util.tree_leaves(v1), jax.tree_util.tree_leaves(v2)):
        np.testing.assert_allclose(np.asarray(b), np.asarray(a), rtol=1e-5, atol=1e-6)
