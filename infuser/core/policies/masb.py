"""MA-SB: SB fed an exponential moving average of the samples,
d xbreve / dtau = (xhat - xbreve) / sigma, sigma = the sample spacing (1/N steps)."""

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


class MASB(IntervalPolicy):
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

    @property
    def sigma(self) -> float:
        return 1.0 / self.config.samples_per_step

    def initial_state(self, z_s, x0):
        return x0

    def drift(self, z_s, state, X, dX):
        return (X[:-1] - state) / self.sigma * dX[-1]

    def readout(self, z_s, state, X):
        return self.decode(self.fusion(z_s, state))

    def latent(self, z_s, state, X):
        return self.fusion(z_s, state)

    def penalty(self) -> Array:
        return jnp.zeros(())
