"""InFuser: z_o(0) = F_o(z_s, x(0)), dz_o = f_o(z_s, z_o) d[xhat, tau], u = F_u(z_o).

f_o is a bottleneck 2-layer MLP (ReLU hidden, tanh out) giving the top rows of the
matrix; the bottom n rows are [I_n 0], so the x sub-vector of z_o follows xhat.
"""

from __future__ import annotations

import equinox as eqx
import jax
import jax.numpy as jnp
from jaxtyping import Array, PRNGKeyArray

from infuser.core.config import PolicyConfig
from infuser.core.nn import ImageEncoder, mlp
from infuser.core.normalise import Normaliser
from infuser.core.policies._common import Fusion, decoder, latent_dim
from infuser.core.policies.base import IntervalPolicy


class InFuser(IntervalPolicy):
    config: PolicyConfig = eqx.field(static=True)
    encoder: ImageEncoder
    norm: Normaliser
    fusion: Fusion
    field: eqx.nn.MLP
    decode: eqx.nn.MLP

    def __init__(self, cfg: PolicyConfig, norm: Normaliser, *, key: PRNGKeyArray):
        k1, k2, k3, k4 = jax.random.split(key, 4)
        self.config = cfg
        self.norm = norm
        self.encoder = ImageEncoder(cfg.image_shape[2], cfg.encoder, key=k1)
        self.fusion = Fusion(cfg, key=k2)
        self.field = mlp(
            cfg.context_dim + latent_dim(cfg),
            cfg.fusion_out * (cfg.sensor_dim + 1),
            cfg.cde_bottleneck,
            2,
            key=k3,
            final_activation=jnp.tanh,
        )
        self.decode = decoder(cfg, cfg.action.out_dim, key=k4)

    def initial_state(self, z_s, x0):
        return self.fusion(z_s, x0)

    def drift(self, z_s, state, X, dX):
        # f_o(z_s, z) @ dX with the [I_n 0] block applied as a copy of dxhat
        # rather than a product: every solver stage pays for it.
        cfg = self.config
        top = self.field(jnp.concatenate([z_s, state]))
        top = top.reshape(cfg.fusion_out, cfg.sensor_dim + 1)
        return jnp.concatenate([top @ dX, dX[: cfg.sensor_dim]])

    def readout(self, z_s, state, X):
        return self.decode(state)

    def latent(self, z_s, state, X):
        return state

    def penalty(self) -> Array:
        leaves = jax.tree_util.tree_leaves(eqx.filter(self.field, eqx.is_array))
        return sum((jnp.sum(w**2) for w in leaves), jnp.zeros(()))
