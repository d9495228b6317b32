"""Fusion F_o and decoder F_u, identical in every policy."""

from __future__ import annotations

import equinox as eqx
import jax.numpy as jnp
from jaxtyping import Array, Float, PRNGKeyArray

from ..config import PolicyConfig
from ..nn import mlp


class Fusion(eqx.Module):
    """F_o: (z_s, x) -> z_o = [MLP(z_s, x), x], so z_o carries x as a sub-vector."""

    net: eqx.nn.MLP

    def __init__(self, cfg: PolicyConfig, *, key: PRNGKeyArray):
        self.net = mlp(
            cfg.encoder.embed + cfg.sensor_dim,
            cfg.fusion_out,
            cfg.fusion_width,
            cfg.depth,
            key=key,
        )

    def __call__(
        self, z_s: Float[Array, " e"], x: Float[Array, " n"]
    ) -> Float[Array, " d"]:
        return jnp.concatenate([self.net(jnp.concatenate([z_s, x])), x])


def latent_dim(cfg: PolicyConfig) -> int:
    return cfg.fusion_out + cfg.sensor_dim


def decoder(cfg: PolicyConfig, dout: int, *, key: PRNGKeyArray) -> eqx.nn.MLP:
    """F_u: z_o -> output."""
    return mlp(latent_dim(cfg), dout, cfg.decoder_width, cfg.depth, key=key)
