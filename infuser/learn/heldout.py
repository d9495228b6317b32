"""The held-out BC loss of every member."""

from __future__ import annotations

from typing import Any

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np

from infuser.core.policies import AbstractPolicy
from infuser.core.streams import Windows
from infuser.learn.arrays import _Arrays
from infuser.learn.chain import _chained
from infuser.learn.sharding import (
    put_replicated,
    to_host,
)
from infuser.learn.step import ensemble_loss


@eqx.filter_jit
def _eval_loss(models, *arrays):
    members = jax.tree_util.tree_leaves(models)[0].shape[0]
    each = [jnp.broadcast_to(a, (members, *a.shape)) for a in arrays]
    return ensemble_loss(models, *each, penalty_weight=0.0, pooled=True)[1]


def evaluate_loss(
    models: AbstractPolicy, windows: Windows, chunk: int = 256, *, chained: bool = False
) -> np.ndarray:
    """Mean held-out BC loss of every ensemble member; `chained`: a policy with
    memory receives what its episode's chain of intervals passes on, as deployed
    (else each predecessor starts from zero memory)."""
    return _held_out_loss(models, _held_out(models, windows), chunk, chained=chained)


def _held_out(models: AbstractPolicy, windows: Windows) -> _Arrays:
    # Every member sees the same windows: their images are pooled once.
    return _Arrays.of(windows, models.encoder.pool, memory=models.config.memory > 0)


def _held_out_loss(
    models: AbstractPolicy,
    arrays: _Arrays,
    chunk: int,
    mesh: Any = None,
    *,
    chained: bool = False,
) -> np.ndarray:
    if chained and arrays.prev is not None:
        return _chained(models, arrays, chunk, mesh)[0]
    n = len(arrays.u)
    total = None
    for lo in range(0, n, chunk):
        idx = np.arange(lo, min(lo + chunk, n))
        batch = arrays.gather(idx)
        if mesh is not None and jax.process_count() > 1:
            # Host arrays cannot meet arrays that span processes in one call.
            batch = put_replicated(batch, mesh)
        part = to_host(_eval_loss(models, *batch)) * len(idx)
        total = part if total is None else total + part
    assert total is not None
    return total / n
