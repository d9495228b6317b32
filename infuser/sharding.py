"""Training over several devices with JAX's own sharding: the seed ensemble and the
batch are split over a 2-D device mesh, and XLA partitions the one jitted step.

The mesh has a "seed" axis (ensemble members) and a "batch" axis (each member's
batch). Members are independent, so splitting them costs no communication; the
batch axis is data parallel, its gradient summed across the devices that share a
member. On a CPU, `XLA_FLAGS=--xla_force_host_platform_device_count=4` gives four
devices; on a GPU node every GPU is one.
"""

from __future__ import annotations

import math
from typing import Any

import equinox as eqx
import jax
import numpy as np
from jax.sharding import Mesh, NamedSharding, PartitionSpec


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
