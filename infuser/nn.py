"""Network building blocks shared by every policy."""

from __future__ import annotations

import equinox as eqx
import jax
import jax.numpy as jnp
from jaxtyping import Array, Float, PRNGKeyArray

from .config import EncoderConfig


class _Block(eqx.Module):
    conv1: eqx.nn.Conv2d
    conv2: eqx.nn.Conv2d
    skip: eqx.nn.Conv2d | None

    def __init__(self, cin: int, cout: int, stride: int, *, key: PRNGKeyArray):
        k1, k2, k3 = jax.random.split(key, 3)
        self.conv1 = eqx.nn.Conv2d(cin, cout, 3, stride=stride, padding=1, key=k1)
        self.conv2 = eqx.nn.Conv2d(cout, cout, 3, padding=1, key=k2)
        self.skip = (
            eqx.nn.Conv2d(cin, cout, 1, stride=stride, key=k3)
            if stride != 1 or cin != cout
            else None
        )

    def __call__(self, h: Float[Array, "c H W"]) -> Float[Array, "c2 H2 W2"]:
        out = self.conv2(jax.nn.relu(self.conv1(h)))
        short = h if self.skip is None else self.skip(h)
        return jax.nn.relu(out + short)


class ImageEncoder(eqx.Module):
    """F_s: image (H, W, C) already normalised -> embedding z_s.

    10 weight layers: stem conv, 4 residual blocks of two 3x3 convs (the last three
    halve the resolution), global average pool, one dense layer.
    """

    stem: eqx.nn.Conv2d
    blocks: tuple[_Block, ...]
    head: eqx.nn.Linear
    pool: int = eqx.field(static=True)

    def __init__(self, channels: int, cfg: EncoderConfig, *, key: PRNGKeyArray):
        keys = jax.random.split(key, 6)
        w = cfg.width
        self.stem = eqx.nn.Conv2d(
            channels, w, 3, stride=cfg.stem_stride, padding=1, key=keys[0]
        )
        widths = (w, w, 2 * w, 2 * w)
        strides = (1, 2, 2, 2)
        blocks = []
        cin = w
        for i, (cout, s) in enumerate(zip(widths, strides, strict=True)):
            blocks.append(_Block(cin, cout, s, key=keys[1 + i]))
            cin = cout
        self.blocks = tuple(blocks)
        self.head = eqx.nn.Linear(cin, cfg.embed, key=keys[5])
        self.pool = cfg.pool

    def __call__(self, image: Float[Array, "H W C"]) -> Float[Array, " e"]:
        if self.pool > 1:
            H, W, C = image.shape
            p = self.pool
            image = image[: H - H % p, : W - W % p]
            image = image.reshape(H // p, p, W // p, p, C).mean(axis=(1, 3))
        h = jax.nn.relu(self.stem(jnp.transpose(image, (2, 0, 1))))
        for block in self.blocks:
            h = block(h)
        return self.head(jnp.mean(h, axis=(1, 2)))


def mlp(
    din: int,
    dout: int,
    width: int,
    layers: int,
    *,
    key: PRNGKeyArray,
    final_activation=lambda x: x,
) -> eqx.nn.MLP:
    """A ReLU MLP with `layers` weight layers."""
    return eqx.nn.MLP(
        din,
        dout,
        width,
        layers - 1,
        activation=jax.nn.relu,
        final_activation=final_activation,
        key=key,
    )
