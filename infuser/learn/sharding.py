"""Training over several devices with JAX's own sharding: the seed ensemble and the
batch are split over a 2-D device mesh, and XLA partitions the one jitted step.

The mesh has a "seed" axis (ensemble members) and a "batch" axis (each member's
batch). Members are independent, so splitting them costs no communication; the
batch axis is data parallel, its gradient summed across the devices that share a
member. On a CPU, `XLA_FLAGS=--xla_force_host_platform_device_count=4` gives four
devices; on a GPU node every GPU is one.

Several processes (one per host, or several on one machine) join one run through
`initialize` (`jax.distributed`). Every process then runs the same program on the
same data and seeds: JAX's devices are those of every process, the mesh spans
them, and each process fills only the shards its own devices hold. Values that
span processes come back to the host through `to_host`, a collective that every
process calls at the same point; only process 0 writes files.
"""

from __future__ import annotations

import math
from typing import Any

import equinox as eqx
import jax
import numpy as np
from jax.experimental import multihost_utils
from jax.sharding import Mesh, NamedSharding, PartitionSpec


def initialize(coordinator: str, processes: int, process_id: int) -> None:
    """Join a run of `processes` processes whose process 0 listens at
    `coordinator` (host:port). Call before any other JAX work."""
    if not 0 <= process_id < processes:
        raise ValueError(
            f"process_id must be in [0, {processes}) for {processes} processes, "
            f"got {process_id}."
        )
    # CPU devices in different processes talk over Gloo (TCP); GPUs use NCCL
    # whatever this says.
    jax.config.update("jax_cpu_collectives_implementation", "gloo")
    jax.distributed.initialize(
        coordinator, num_processes=processes, process_id=process_id
    )


def is_writer() -> bool:
    """Whether this process writes the run's files (process 0 of a multi-process
    run; always, in one process)."""
    return jax.process_index() == 0


def to_host(tree: Any) -> Any:
    """Every array leaf as a NumPy array. An array that spans processes is gathered
    first: a collective, so every process must call this at the same point."""

    def get(a: Any) -> Any:
        if isinstance(a, jax.Array) and not a.is_fully_addressable:
            return np.asarray(multihost_utils.process_allgather(a, tiled=True))
        return np.asarray(a) if eqx.is_array(a) else a

    return jax.tree_util.tree_map(get, tree)


def agree(value: float) -> float:
    """Process 0's `value`, in every process: decisions made from a process's own
    clock (a time budget) must be the same everywhere, or the processes part."""
    if jax.process_count() == 1:
        return value
    return float(multihost_utils.broadcast_one_to_all(np.float64(value)))


def make_mesh(devices: int, members: int, batch: int) -> Mesh:
    """`devices` devices as (seed, batch): as many on the seed axis as divide the
    ensemble, the rest on the batch axis, which must divide the batch."""
    have = jax.devices()
    if not 1 <= devices <= len(have):
        raise ValueError(
            f"devices must be in [1, {len(have)}] (what JAX sees here: "
            f"{', '.join(str(d) for d in have)}), got {devices}."
        )
    seed_axis = math.gcd(devices, members)
    batch_axis = devices // seed_axis
    if batch % batch_axis:
        raise ValueError(
            f"{devices} devices over {members} members leave {batch_axis} for each "
            f"member's batch, which must divide the batch size {batch}."
        )
    grid = np.asarray(have[:devices], dtype=object).reshape(seed_axis, batch_axis)
    return Mesh(grid, ("seed", "batch"))


def _put(a: Any, sharding: NamedSharding) -> Any:
    if not eqx.is_array(a) and not isinstance(a, np.ndarray):
        return a
    # From the full host copy every process holds: each fills only the shards it
    # addresses, so this also builds arrays that span several hosts.
    host = np.asarray(a)
    return jax.make_array_from_callback(host.shape, sharding, lambda i: host[i])


def put_members(tree: Any, mesh: Mesh) -> Any:
    """Every array leaf, leading axis the ensemble, split over the seed axis."""
    sharding = NamedSharding(mesh, PartitionSpec("seed"))
    return jax.tree_util.tree_map(lambda a: _put(a, sharding), tree)


def put_batch(arrays: tuple[Any, ...], mesh: Mesh) -> tuple[Any, ...]:
    """[members, batch, ...] arrays split over both axes."""
    sharding = NamedSharding(mesh, PartitionSpec("seed", "batch"))
    return tuple(_put(a, sharding) for a in arrays)


def put_replicated(arrays: tuple[Any, ...], mesh: Mesh) -> tuple[Any, ...]:
    """Arrays every member reads whole (the held-out windows), on every device."""
    sharding = NamedSharding(mesh, PartitionSpec())
    return tuple(_put(a, sharding) for a in arrays)
