"""A policy's online steps, compiled once and shared by every controller of
that policy (a server's sessions)."""

from __future__ import annotations

import jax

from infuser.core.policies import (
    AbstractPolicy,
    embed,
    online_memory,
    online_restart,
    online_start,
    online_step,
)


class Programs:
    """A policy's compiled online steps. The weights are closed over, so they
    are compiled in as constants and a call passes only the latent and the new
    samples: a fraction of the dispatch cost of passing the whole module."""

    def __init__(self, policy: AbstractPolicy):
        self.policy = policy
        self.start = jax.jit(lambda image, x0: online_start(policy, image, x0))
        # A later interval begins with the memory the one before passes on (the
        # hybrid reset with memory; nothing without PolicyConfig.memory).
        self.next_image = jax.jit(
            lambda carry, image, x0: online_restart(
                policy, embed(policy, image), x0, online_memory(policy, carry)
            )
        )
        self.restart = jax.jit(
            lambda carry, x0: online_restart(
                policy, carry.z_s, x0, online_memory(policy, carry)
            )
        )
        self.step = jax.jit(lambda carry, tau, x: online_step(policy, carry, tau, x))
        self.embed = jax.jit(lambda image: embed(policy, image))
        self.start_embedded = jax.jit(lambda z_s, x0: online_restart(policy, z_s, x0))
        self.next_embedded = jax.jit(
            lambda carry, z_s, x0: online_restart(
                policy, z_s, x0, online_memory(policy, carry)
            )
        )
