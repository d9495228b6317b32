"""SB: the stateless baseline, z_o(tau) = F_o(z_s, xhat(tau)), u = F_u(z_o)."""

from __future__ import annotations

import equinox as eqx
import jax
import jax.numpy as jnp
from jaxtyping import Array, PRNGKeyArray

from infuser.core.config import PolicyConfig
from infuser.core.nn import ImageEncoder
from infuser.core.normalise import Normaliser
from infuser.core.policies._common import Fusion, decoder
from infuser.core.policies.base import IntervalPolicy


class SB(IntervalPolicy):
    config: PolicyConfig = eqx.field(static=True)
    encoder: ImageEncoder
    norm: Normaliser
    fusion: Fusion
    decode: eqx.nn.MLP

    def __init__(self, cfg: PolicyConfig, norm: Normaliser, *, key: PRNGKeyArray):
        k1, k2, k3 = jax.random.split(key, 3)
        self.config = cfg
        self.norm = norm
        self.encoder = ImageEncoder(cfg.image_shape[2], cfg.encoder, key=k1)
        self.fusion = Fusion(cfg, key=k2)
        self.decode = decoder(cfg, cfg.action.out_dim, key=k3)

    def initial_state(self, z_s, x0):
        return jnp.zeros((0,), x0.dtype)

    def drift(self, z_s, state, X, dX):
        return state

    def readout(self, z_s, state, X):
        return self.decode(self.fusion(z_s, X[:-1]))

    def latent(self, z_s, state, X):
        return self.fusion(z_s, X[:-1])

    def penalty(self) -> Array:
        return jnp.zeros(())
