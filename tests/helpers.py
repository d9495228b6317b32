"""Small builders shared by the tests."""

import jax
import jax.numpy as jnp
import numpy as np

from infuser.core.actions import ActionSpec
from infuser.core.config import EncoderConfig, PolicyConfig
from infuser.core.policies import make_policy

TINY_ENCODER = EncoderConfig(width=4, embed=8)


def tiny_config(model: str, **fields) -> PolicyConfig:
    base = dict(
        model=model,
        image_shape=(8, 8, 3),
        sensor_dim=3,
        samples_per_step=4,
        action=ActionSpec(continuous=2, binary=1),
        encoder=TINY_ENCODER,
        fusion_width=8,
        fusion_out=8,
        decoder_width=8,
        cde_bottleneck=6,
    )
    base.update(fields)
    return PolicyConfig(**base)


def tiny_policy(model: str, key, **fields):
    return make_policy(tiny_config(model, **fields), key=key)


def oscillator_policy(model: str, key, **fields):
    """A tiny policy shaped for the oscillator environment's observations."""
    base = dict(
        image_shape=(16, 16, 3),
        sensor_dim=4,
        samples_per_step=10,
        action=ActionSpec(2),
    )
    return tiny_policy(model, key, **{**base, **fields})


def window_inputs(cfg: PolicyConfig, T: int, key, jitter: float = 0.0):
    """A random image and (T-1) * N + 1 samples on a regular (or jittered) grid."""
    N = cfg.samples_per_step
    K = (T - 1) * N + 1
    k1, k2, k3 = jax.random.split(key, 3)
    image = jax.random.randint(k1, cfg.image_shape, 0, 256).astype(jnp.uint8)
    tau = np.linspace(0.0, T - 1, K)
    if jitter:
        noise = np.array(jax.random.uniform(k3, (K,), minval=-jitter, maxval=jitter))
        noise[::N] = 0.0
        tau = tau + noise / N
    x = jax.random.normal(k2, (K, cfg.sensor_dim))
    return image, jnp.asarray(tau, jnp.float32), x
