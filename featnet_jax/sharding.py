"""Data parallelism: a 1-D device mesh on a ``'data'`` axis, batch sharded, parameters replicated.

Under ``jax.jit`` with inputs placed this way, XLA's SPMD partitioner runs the same train step on
every device's slice of the batch and inserts the collectives itself: the gradient (a mean over the
batch) and the BatchNorm statistics (means over batch and points) are computed over the *global*
batch, so a step on 8 devices equals a step on 1 device up to float rounding
(``tests/test_sharding.py``).

Multi-host: after ``jax.distributed.initialize`` every process sees all devices in
``jax.devices()``; each process holds the rows of the global batch that belong to its local
devices (:func:`process_batch_slice`) and :func:`shard_batch` assembles the global array.
"""
from __future__ import annotations

from typing import Any

import jax
import numpy as np
from jax.sharding import Mesh, NamedSharding, PartitionSpec as P

from featnet_jax.errors import UserError

DATA_AXIS = "data"


def make_mesh(devices: list | None = None) -> Mesh:
    """A 1-D mesh over ``devices`` (default: all of ``jax.devices()``) with axis ``'data'``."""
    devices = jax.devices() if devices is None else list(devices)
    return Mesh(np.asarray(devices), (DATA_AXIS,))


def batch_sharding(mesh: Mesh) -> NamedSharding:
    """Leading (batch) axis split over ``'data'``, other axes whole."""
    return NamedSharding(mesh, P(DATA_AXIS))


def replicated_sharding(mesh: Mesh) -> NamedSharding:
    """A full copy on every device (parameters, optimiser state, BN statistics, keys)."""
    return NamedSharding(mesh, P())


def check_batch_size(batch_size: int, mesh: Mesh) -> None:
    """Raise a :class:`UserError` unless the global batch splits evenly over the devices."""
    n = mesh.devices.size
    if batch_size % n:
        raise UserError(
            f"batch_size {batch_size} is not divisible by the {n} devices of the mesh; pass "
            f"--set batch_size=N with N a multiple of {n}")


def process_batch_slice(batch_size: int) -> slice:
    """Rows of the global batch held by this process (all rows with a single process)."""
    n = jax.process_count()
    if batch_size % n:
        raise UserError(f"batch_size {batch_size} is not divisible by {n} processes")
    per = batch_size // n
    i = jax.process_index()
    return slice(i * per, (i + 1) * per)


def shard_batch(batch: dict[str, Any], mesh: Mesh) -> dict[str, jax.Array]:
    """Place a batch (dict of NumPy arrays with a leading batch axis) on the mesh.

    Single process: ``batch`` is the global batch. Several processes: ``batch`` holds this
    process's rows (:func:`process_batch_slice`) and the global array is assembled from all.
    """
    sharding = batch_sharding(mesh)
    if jax.process_count() == 1:
        return {k: jax.device_put(np.asarray(v), sharding) for k, v in batch.items()}
    return {k: jax.make_array_from_process_local_data(sharding, np.asarray(v))
            for k, v in batch.items()}


def replicate(tree: Any, mesh: Mesh) -> Any:
    """Put every leaf of ``tree`` on all devices of ``mesh`` (a full copy each).

    Several processes: every process holds the same values (same seed, or the same checkpoint),
    and each places them on its own devices from host memory (no cross-host transfer).
    """
    sharding = replicated_sharding(mesh)
    if jax.process_count() > 1:
        return jax.tree_util.tree_map(lambda x: jax.device_put(np.asarray(x), sharding), tree)
    return jax.tree_util.tree_map(lambda x: jax.device_put(x, sharding), tree)
