"""NDP: (s, x(0)) -> DMP goal g, RBF weights W, u(0) and du(0)/dtau, then an
open-loop second-order DMP with phase phi:

    u'' = alpha_u (beta (g - u) - u') + f(phi),  phi' = -alpha_phi phi,
    f(phi) = phi / sum_k psi_k(phi) * (W psi(phi)) o (g - u(0)).
"""

from __future__ import annotations

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, PRNGKeyArray

from infuser.core.config import PolicyConfig
from infuser.core.nn import ImageEncoder, mlp
from infuser.core.normalise import Normaliser
from infuser.core.policies._common import Fusion, decoder
from infuser.core.policies.base import IntervalPolicy


class NDP(IntervalPolicy):
    config: PolicyConfig = eqx.field(static=True)
    encoder: ImageEncoder
    norm: Normaliser
    fusion: Fusion
    decode: eqx.nn.MLP
    goal: eqx.nn.MLP
    weights: eqx.nn.MLP

    def __init__(self, cfg: PolicyConfig, norm: Normaliser, *, key: PRNGKeyArray):
        k1, k2, k3, k4, k5 = jax.random.split(key, 5)
        m = cfg.action.out_dim
        din = cfg.context_dim + cfg.sensor_dim
        self.config = cfg
        self.norm = norm
        self.encoder = ImageEncoder(cfg.image_shape[2], cfg.encoder, key=k1)
        self.fusion = Fusion(cfg, key=k2)
        self.decode = decoder(cfg, 2 * m, key=k3)
        self.goal = mlp(din, m, cfg.fusion_width, 2, key=k4)
        self.weights = mlp(din, m * cfg.ndp.basis, cfg.fusion_width, 2, key=k5)

    def basis(self, phi: Array) -> Array:
        """Gaussian RBFs with centres spread in phase over [0, horizon] steps."""
        c = self.config.ndp
        centres = np.exp(-c.alpha_phi * np.linspace(0.0, c.horizon, c.basis))
        gaps = np.abs(np.diff(centres))
        gaps = np.concatenate([gaps, gaps[-1:]]) if c.basis > 1 else np.ones(1)
        widths = 1.0 / gaps**2
        return jnp.exp(-widths * (phi - centres) ** 2)

    def initial_state(self, z_s, x0):
        m = self.config.action.out_dim
        u0, v0 = jnp.split(self.decode(self.fusion(z_s, x0)), 2)
        inp = jnp.concatenate([z_s, x0])
        g = self.goal(inp)
        W = self.weights(inp).reshape(m, self.config.ndp.basis)
        return {"u": u0, "v": v0, "phi": jnp.ones(()), "g": g, "W": W, "u0": u0}

    def forcing(self, state) -> Array:
        psi = self.basis(state["phi"])
        scale = state["phi"] / (jnp.sum(psi) + 1e-10)
        return scale * (state["W"] @ psi) * (state["g"] - state["u0"])

    def drift(self, z_s, state, X, dX):
        c = self.config.ndp
        rate = dX[-1]
        u, v = state["u"], state["v"]
        acc = c.alpha_u * (c.beta * (state["g"] - u) - v) + self.forcing(state)
        return {
            "u": v * rate,
            "v": acc * rate,
            "phi": -c.alpha_phi * state["phi"] * rate,
            "g": jnp.zeros_like(state["g"]),
            "W": jnp.zeros_like(state["W"]),
            "u0": jnp.zeros_like(state["u0"]),
        }

    def readout(self, z_s, state, X):
        return state["u"]

    def latent(self, z_s, state, X):
        return self.fusion(z_s, X[:-1])

    def penalty(self) -> Array:
        return jnp.zeros(())
