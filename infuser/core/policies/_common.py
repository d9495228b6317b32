"""Fusion F_o and decoder F_u, identical in every policy."""

from __future__ import annotations

import equinox as eqx
import jax
import jax.numpy as jnp
from jaxtyping import Array, Float, PRNGKeyArray

from infuser.core.config import PolicyConfig
from infuser.core.nn import mlp


class Fusion(eqx.Module):
    """F_o: (z_s, x) -> z_o = [MLP(z_s, x), x], so z_o carries x as a sub-vector.

    With `PolicyConfig.memory`, z_s is the context [image embedding, memory] and
    `remember` maps an interval's final latent z_o (and, as a GRU cell, the memory
    the interval started with) to the next interval's memory. With
    `PolicyConfig.hidden`, `reader` is a linear head on that memory, trained to
    predict the episode's hidden parameters."""

    net: eqx.nn.MLP
    remember: eqx.nn.Linear | eqx.nn.GRUCell | None
    reader: eqx.nn.Linear | None

    def __init__(self, cfg: PolicyConfig, *, key: PRNGKeyArray):
        self.net = mlp(
            cfg.context_dim + cfg.sensor_dim,
            cfg.fusion_out,
            cfg.fusion_width,
            cfg.layers,
            key=key,
        )
        # Its own key folded from F_o's, so a policy without memory initialises
        # exactly as before the option existed.
        cell = eqx.nn.GRUCell if cfg.memory_cell == "gru" else eqx.nn.Linear
        self.remember = (
            cell(latent_dim(cfg), cfg.memory, key=jax.random.fold_in(key, 1))
            if cfg.memory
            else None
        )
        self.reader = (
            eqx.nn.Linear(cfg.memory, cfg.hidden, key=jax.random.fold_in(key, 2))
            if cfg.hidden
            else None
        )

    def __call__(
        self, z_s: Float[Array, " c"], x: Float[Array, " n"]
    ) -> Float[Array, " d"]:
        return jnp.concatenate([self.net(jnp.concatenate([z_s, x])), x])

    def memory(
        self, latent: Float[Array, " d"], previous: Float[Array, " mem"]
    ) -> Float[Array, " mem"]:
        """The memory an interval passes on, from its final latent and the memory
        it started with (either way in (-1, 1): bounded along a long chain)."""
        if self.remember is None:
            return jnp.zeros((0,), latent.dtype)
        if isinstance(self.remember, eqx.nn.GRUCell):
            return self.remember(latent, previous)
        return jnp.tanh(self.remember(latent))

    def read_hidden(self, memory: Float[Array, " mem"]) -> Float[Array, " p"]:
        """The episode's hidden parameters (standardised) as the head reads them
        from a memory; only training calls it."""
        if self.reader is None:
            raise ValueError("This policy has no head for hidden parameters.")
        return self.reader(memory)


def latent_dim(cfg: PolicyConfig) -> int:
    return cfg.fusion_out + cfg.sensor_dim


def decoder(cfg: PolicyConfig, dout: int, *, key: PRNGKeyArray) -> eqx.nn.MLP:
    """F_u: z_o -> output."""
    return mlp(latent_dim(cfg), dout, cfg.decoder_width, cfg.layers, key=key)
