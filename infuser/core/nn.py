"""Network building blocks shared by every policy."""

from __future__ import annotations

from typing import Any

import equinox as eqx
import jax
import jax.numpy as jnp
from jaxtyping import Array, Float, PRNGKeyArray

from infuser.core.config import EncoderConfig

# What each EncoderConfig.precision rounds a layer's inputs and weights to; the
# products are summed in float32 either way.
_DTYPES = {"fp32": jnp.float32, "bf16": jnp.bfloat16}


def _conv(
    conv: eqx.nn.Conv2d, h: Float[Array, "B H W c"], precision: str = "fp32"
) -> Float[Array, "B H2 W2 c2"]:
    # NHWC activations against Equinox's OIHW weights: XLA:CPU runs batched NHWC
    # convolutions several times faster than per-image (vmapped) NCHW ones, and
    # the weights keep Equinox's layout, so checkpoints are unchanged.
    assert conv.bias is not None
    dtype = _DTYPES[precision]
    weight = conv.weight.astype(dtype)
    if conv.stride != (1, 1):
        y = _strided_conv(conv, weight, h.astype(dtype))
    else:
        y = jax.lax.conv_general_dilated(
            h.astype(dtype),
            weight,
            conv.stride,
            conv.padding,
            dimension_numbers=("NHWC", "OIHW", "NHWC"),
            preferred_element_type=jnp.float32,
        )
    return y + conv.bias.reshape(1, 1, 1, -1)


def _strided_conv(
    conv: eqx.nn.Conv2d, weight: Array, h: Float[Array, "B H W c"]
) -> Float[Array, "B H2 W2 c2"]:
    # A strided convolution as its taps gathered by strided slices, then one
    # matmul (im2col). XLA:CPU's strided convolutions, and their gradients, run
    # far below its matmuls at these channel counts: each strided layer of the
    # `cpu` encoder took 8-77% less time this way, forward and backward. Stride-1
    # ones stay convolutions: as im2col they took 1.5-2x as long.
    assert conv.dilation == (1, 1) and conv.groups == 1
    assert not isinstance(conv.padding, str), "the encoder pads explicitly"
    cout, cin, kh, kw = weight.shape
    sh, sw = conv.stride
    (pt, pb), (pl, pr) = ((int(a), int(b)) for a, b in conv.padding)
    h = jnp.pad(h, ((0, 0), (pt, pb), (pl, pr), (0, 0)))
    B, H, W, _ = h.shape
    Ho, Wo = (H - kh) // sh + 1, (W - kw) // sw + 1
    taps = [
        h[:, i : i + sh * (Ho - 1) + 1 : sh, j : j + sw * (Wo - 1) + 1 : sw, :]
        for i in range(kh)
        for j in range(kw)
    ]
    cols = jnp.concatenate(taps, axis=-1)
    w = jnp.transpose(weight, (2, 3, 1, 0)).reshape(kh * kw * cin, cout)
    y = jnp.dot(cols.reshape(-1, kh * kw * cin), w, preferred_element_type=jnp.float32)
    return y.reshape(B, Ho, Wo, cout)


def pool_images(images: Any, factor: int) -> Any:
    """Average-pool (..., H, W, C) images, NumPy or JAX, by `factor` into float32
    (edges that do not fill a block are cropped). Pooling commutes with the
    per-channel normaliser, so raw pixels may be pooled once, ahead of training."""
    if factor == 1:
        return images
    *lead, H, W, C = images.shape
    p = factor
    images = images[..., : H - H % p, : W - W % p, :]
    blocks = images.reshape(*lead, H // p, p, W // p, p, C)
    return blocks.mean(axis=(-4, -2), dtype=jnp.float32)


class _Block(eqx.Module):
    conv1: eqx.nn.Conv2d
    conv2: eqx.nn.Conv2d
    skip: eqx.nn.Conv2d | None
    precision: str = eqx.field(static=True)

    def __init__(
        self, cin: int, cout: int, stride: int, precision: str, *, key: PRNGKeyArray
    ):
        self.precision = precision
        k1, k2, k3 = jax.random.split(key, 3)
        self.conv1 = eqx.nn.Conv2d(cin, cout, 3, stride=stride, padding=1, key=k1)
        self.conv2 = eqx.nn.Conv2d(cout, cout, 3, padding=1, key=k2)
        self.skip = (
            eqx.nn.Conv2d(cin, cout, 1, stride=stride, key=k3)
            if stride != 1 or cin != cout
            else None
        )

    def __call__(self, h: Float[Array, "B H W c"]) -> Float[Array, "B H2 W2 c2"]:
        p = self.precision
        out = _conv(self.conv2, jax.nn.relu(_conv(self.conv1, h, p)), p)
        short = h if self.skip is None else _conv(self.skip, h, p)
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
    precision: str = eqx.field(static=True)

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
            blocks.append(_Block(cin, cout, s, cfg.precision, key=keys[1 + i]))
            cin = cout
        self.blocks = tuple(blocks)
        self.head = eqx.nn.Linear(cin, cfg.embed, key=keys[5])
        self.pool = cfg.pool
        self.precision = cfg.precision

    def __call__(self, image: Float[Array, "H W C"]) -> Float[Array, " e"]:
        return self.batch(image[None])[0]

    def batch(
        self, images: Float[Array, "B H W C"], *, pooled: bool = False
    ) -> Float[Array, "B e"]:
        """Embeddings of a batch of normalised images; `pooled` says they were
        already average-pooled by `pool` (see `pool_images`)."""
        if not pooled:
            images = pool_images(images, self.pool)
        h = jax.nn.relu(_conv(self.stem, images, self.precision))
        for block in self.blocks:
            h = block(h)
        return jax.vmap(self.head)(jnp.mean(h, axis=(1, 2)))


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
