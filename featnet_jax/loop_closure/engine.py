"""Where the independent tasks of a loop-closure run execute: in this process (``"local"``, the
default) or on a Dask cluster (``"dask"``: the ``distributed`` extra, ``pip install
featnet-jax[distributed]``), for archives that outgrow one machine.

Both run the same task functions (:mod:`featnet_jax.loop_closure.tasks`) and return the results
in task order, so a run gives the same edges either way. With Dask and no scheduler address a
:class:`dask.distributed.LocalCluster` of worker processes is started on this machine (one
thread each: XLA uses the cores of its process); with ``address`` (``tcp://host:8786``) the tasks
go to an existing cluster, whose workers must see the scans and the run's cache folder (a shared
file system) and have this package installed.
"""
from __future__ import annotations

import contextlib
import os
from typing import Any, Callable, Iterator, Sequence

from tqdm import tqdm

from featnet_jax.errors import UserError

#: The engines :func:`run_tasks` knows.
ENGINES = ("local", "dask")
#: Worker processes of a local Dask cluster when not given: the machine's cores.
DEFAULT_WORKERS = os.cpu_count() or 1


def _import_distributed():
    try:
        import distributed
    except ImportError:
        raise UserError("--engine=dask needs Dask's distributed scheduler: pip install "
                        "'dask[distributed]' (or this package's [distributed] extra)") from None
    return distributed


@contextlib.contextmanager
def dask_client(address: str | None = None, workers: int | None = None) -> Iterator[Any]:
    """A :class:`distributed.Client` of the cluster at ``address``, or of a local cluster of
    ``workers`` processes (one thread each) that is closed on exit."""
    distributed = _import_distributed()
    if address:
        with distributed.Client(address) as client:
            yield client
        return
    with distributed.LocalCluster(n_workers=workers or DEFAULT_WORKERS, threads_per_worker=1,
                                  processes=True, dashboard_address=None) as cluster, \
            distributed.Client(cluster) as client:
        yield client


def run_tasks(fn: Callable[[Any], Any], tasks: Sequence[Any], engine: str = "local",
              client: Any = None, desc: str = "", unit: str = "task") -> list[Any]:
    """``[fn(t) for t in tasks]`` with a progress bar (and its time estimate), in this process
    (``engine="local"``) or on the Dask ``client`` (``engine="dask"``, see :func:`dask_client`);
    the results in task order either way."""
    if engine not in ENGINES:
        raise UserError(f"unknown engine {engine!r}; choose from {', '.join(ENGINES)}")
    bar = tqdm(total=len(tasks), desc=desc, unit=unit, disable=not tasks)
    try:
        if engine == "local":
            out = []
            for t in tasks:
                out.append(fn(t))
                bar.update()
            return out
        if client is None:
            raise ValueError("engine='dask' needs a client (dask_client())")
        distributed = _import_distributed()
        futures = client.map(fn, tasks, pure=False)
        for _ in distributed.as_completed(futures):
            bar.update()
        return client.gather(futures)
    finally:
        bar.close()
