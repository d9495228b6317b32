"""A policy's online steps, compiled once and shared by every controller of
that policy (a server's sessions)."""

from __future__ import annotations

from typing import Any

import jax
import jax.numpy as jnp
import numpy as np

from infuser.core.normalise import host_action
from infuser.core.policies import (
    AbstractPolicy,
    OnlineState,
    embed,
    online_memory,
    online_restart,
    online_start,
    online_step,
)

# The carry between control steps as the compiled steps take and give it: the
# leaves of an `OnlineState`. A tuple crosses the jit boundary on JAX's C++ path,
# where a Module is flattened in Python at every call, on the action's path.
Carry = tuple[jax.Array, ...]


class Programs:
    """A policy's compiled online steps. The weights are closed over, so they
    are compiled in as constants and a call passes only the latent and the new
    samples: a fraction of the dispatch cost of passing the whole module."""

    def __init__(self, policy: AbstractPolicy):
        self.policy = policy
        c = policy.config
        shape = jax.eval_shape(
            lambda image, x0: online_start(policy, image, x0)[0],
            jax.ShapeDtypeStruct(tuple(c.image_shape), jnp.uint8),
            jax.ShapeDtypeStruct((c.sensor_dim,), jnp.float32),
        )
        treedef = jax.tree_util.tree_structure(shape)

        def state(carry: Carry) -> OnlineState:
            return jax.tree_util.tree_unflatten(treedef, carry)

        def flat(out: tuple[OnlineState, Any]) -> tuple[Carry, Any]:
            return tuple(jax.tree_util.tree_leaves(out[0])), out[1]

        self.start = jax.jit(lambda image, x0: flat(online_start(policy, image, x0)))
        # A later interval begins with the memory the one before passes on (the
        # hybrid reset with memory; nothing without PolicyConfig.memory).
        self.next_image = jax.jit(
            lambda carry, image, x0: flat(
                online_restart(
                    policy,
                    embed(policy, image),
                    x0,
                    online_memory(policy, state(carry)),
                )
            )
        )
        self.restart = jax.jit(
            lambda carry, x0: flat(
                online_restart(
                    policy,
                    state(carry).z_s,
                    x0,
                    online_memory(policy, state(carry)),
                )
            )
        )
        self.step = jax.jit(
            lambda carry, tau, x: flat(online_step(policy, state(carry), tau, x))
        )
        self.embed = jax.jit(lambda image: embed(policy, image))
        self.start_embedded = jax.jit(
            lambda z_s, x0: flat(online_restart(policy, z_s, x0))
        )
        self.next_embedded = jax.jit(
            lambda carry, z_s, x0: flat(
                online_restart(policy, z_s, x0, online_memory(policy, state(carry)))
            )
        )
        # The action's statistics on the host, read once: `Normaliser.action`
        # would read them off the device at every step.
        self._spec = c.action
        self._std = np.asarray(policy.norm.u_std)
        self._mean = np.asarray(policy.norm.u_mean)

    def action(self, raw: np.ndarray) -> np.ndarray:
        """Raw policy output -> the action in the environment's units."""
        return host_action(raw, self._std, self._mean, self._spec)
