"""A seed ensemble of one policy: built, indexed, and loaded from a training
checkpoint without any training code.

An ensemble is one policy module whose array leaves carry a leading seed axis (it
was built with `eqx.filter_vmap`); `member(ensemble, i)` is seed i's policy. A
training checkpoint's payload holds the ensemble's leaves first, then the
optimiser's, so the policy can be read on its own.
"""

from __future__ import annotations

import functools
import io
from pathlib import Path
from typing import Any, TypeVar

import equinox as eqx
import jax
import numpy as np

from infuser.core.config import PolicyConfig
from infuser.core.normalise import Normaliser
from infuser.core.policies import AbstractPolicy, make_policy
from infuser.learn import checkpoint as ckpt

_SCHEDULE_PER_MEMBER = ("max_lr", "best", "since_best", "stopped", "epoch_sum")

_Tree = TypeVar("_Tree")


def make_ensemble(
    config: PolicyConfig, norm: Normaliser, seeds: int, seed: int
) -> AbstractPolicy:
    keys = jax.random.split(jax.random.key(seed), seeds)
    leaves, treedef = jax.tree_util.tree_flatten(norm)
    shapes = tuple((leaf.shape, str(leaf.dtype)) for leaf in leaves)
    init, static = _initialiser(config, seeds, treedef, shapes)
    return eqx.combine(init(keys, norm), static)


@functools.lru_cache(maxsize=8)
def _initialiser(config: PolicyConfig, seeds: int, norm_treedef, norm_shapes):
    """The compiled initialisation of `seeds` members of `config`, and the
    ensemble's non-array part.

    One program for the whole initialisation, lightly optimised, as it runs once.
    Run op by op, each weight shape's random draw was a compilation of its own
    (16-20 s for the `cpu` InFuser); one program at XLA's default level took 22 s,
    most of it LLVM on the unrolled random-bit generator; at level 1 it takes
    6.5 s. Level 1 gives the op-by-op weights bit for bit (level 0 does not: it
    rounds the scaling of the draws differently), so earlier runs' initialisations
    are unchanged."""
    static = None

    def arrays(keys, norm):
        nonlocal static
        values, static = eqx.partition(_members(config, norm, keys), eqx.is_array)
        return values

    keys = jax.ShapeDtypeStruct((seeds,), jax.random.key(0).dtype)
    norm = jax.tree_util.tree_unflatten(
        norm_treedef, [jax.ShapeDtypeStruct(s, d) for s, d in norm_shapes]
    )
    compiled = jax.jit(arrays).lower(keys, norm).compile(_LIGHTLY_OPTIMISED)
    return compiled, static


_LIGHTLY_OPTIMISED: dict[str, str | bool] = {"xla_backend_optimization_level": "1"}


def _members(config: PolicyConfig, norm: Normaliser, keys) -> AbstractPolicy:
    return eqx.filter_vmap(lambda k: make_policy(config, norm, key=k))(keys)


def member(ensemble: _Tree, i: int) -> _Tree:
    """One seed's policy (or optimiser state) out of a vmapped ensemble."""
    return jax.tree_util.tree_map(lambda a: a[i] if eqx.is_array(a) else a, ensemble)


def untrained(config: PolicyConfig, seeds: int) -> AbstractPolicy:
    """A fresh ensemble of `config` with identity normalisation: the structure a
    checkpoint is read into (trace it with `eqx.filter_eval_shape`)."""
    norm = Normaliser.identity(config.image_shape[2], config.sensor_dim, config.action)
    return _members(config, norm, jax.random.split(jax.random.key(0), seeds))


def checked_header(path: str | Path, header: dict[str, Any]) -> PolicyConfig:
    """Check every field a training checkpoint's header is read for; the policy
    config it describes. A header can be valid JSON and still be wrong (edited by
    hand, written by another version): each fault names its field."""
    field = functools.partial(ckpt.header_field, path, header)
    if field("kind", str) != "train_state":
        raise ckpt.CheckpointError(
            f"{path} is not a training checkpoint (kind {header['kind']!r})."
        )
    try:
        config = PolicyConfig.from_json(field("policy", dict))
    except (KeyError, TypeError, ValueError, AttributeError) as e:
        raise ckpt.CheckpointError(
            f"{path}: header field 'policy' is not a valid policy config: "
            f"{type(e).__name__}: {e}"
        ) from None
    seeds = field("ensemble", int)
    if seeds < 1 or field("step", int) < 0:
        raise ckpt.CheckpointError(
            f"{path}: header fields 'ensemble' (>= 1) and 'step' (>= 0) are out of "
            f"range: {seeds}, {header['step']}."
        )
    field("stop", str, type(None))
    field("train", dict)
    schedule = field("schedule", dict)
    try:
        lengths = {
            np.shape(np.asarray(schedule[k], float)) for k in _SCHEDULE_PER_MEMBER
        }
        int(schedule["epoch_steps"]), float(schedule.get("seconds", 0.0))
    except (KeyError, TypeError, ValueError) as e:
        raise ckpt.CheckpointError(
            f"{path}: header field 'schedule' is malformed: {type(e).__name__}: {e}"
        ) from None
    if lengths != {(seeds,)}:
        raise ckpt.CheckpointError(
            f"{path}: header field 'schedule' should hold one value per member "
            f"({seeds}) in each of {', '.join(_SCHEDULE_PER_MEMBER)}."
        )
    return config


def load_policy(path: str | Path) -> tuple[AbstractPolicy, dict[str, Any]]:
    """The trained ensemble (index it with `member`) and the checkpoint's header."""
    header, payload = ckpt.read(path)
    config = checked_header(path, header)
    like = eqx.filter_eval_shape(untrained, config, header["ensemble"])
    try:
        ensemble = eqx.tree_deserialise_leaves(io.BytesIO(payload), like)
    except Exception as e:  # numpy raises several types on mismatched data
        raise ckpt.CheckpointError(
            f"{path}: the payload does not match the model its header describes: {e}"
        ) from None
    return ensemble, header
