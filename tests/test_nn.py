"""The batched NHWC encoder against Equinox's own per-image NCHW convolutions."""

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from infuser.core.config import EncoderConfig
from infuser.core.loss import batch_loss, window_loss
from infuser.core.nn import ImageEncoder, _conv, pool_images
from infuser.core.policies import embed, embed_batch

from .helpers import tiny_policy, window_inputs


def _pool_by_loops(images: np.ndarray, p: int) -> np.ndarray:
    B, H, W, C = images.shape
    out = np.zeros((B, H // p, W // p, C), np.float64)
    for i in range(H // p):
        for j in range(W // p):
            out[:, i, j] = images[:, i * p : (i + 1) * p, j * p : (j + 1) * p].mean(
                axis=(1, 2)
            )
    return out


def _reference(enc: ImageEncoder, image: jax.Array) -> jax.Array:
    """One image through eqx.nn.Conv2d's own (C, H, W) calls."""
    h = jax.nn.relu(enc.stem(jnp.transpose(image, (2, 0, 1))))
    for b in enc.blocks:
        out = b.conv2(jax.nn.relu(b.conv1(h)))
        short = h if b.skip is None else b.skip(h)
        h = jax.nn.relu(out + short)
    return enc.head(jnp.mean(h, axis=(1, 2)))


@pytest.mark.parametrize("size,pool", [(16, 1), (17, 2), (12, 3)])
def test_pool_images_matches_block_means(size, pool):
    rng = np.random.default_rng(0)
    images = rng.integers(0, 256, (3, size, size, 2)).astype(np.uint8)
    want = _pool_by_loops(images, pool)
    np.testing.assert_allclose(pool_images(images, pool), want, rtol=1e-6)
    np.testing.assert_allclose(
        np.asarray(pool_images(jnp.asarray(images), pool)), want, rtol=1e-6
    )


@pytest.mark.parametrize("stem_stride", [1, 2])
def test_batched_encoder_matches_per_image_convolutions(stem_stride, getkey):
    cfg = EncoderConfig(width=4, embed=5, stem_stride=stem_stride, pool=2)
    enc = ImageEncoder(3, cfg, key=getkey())
    images = jax.random.normal(getkey(), (4, 18, 18, 3))
    pooled = jnp.asarray(_pool_by_loops(np.asarray(images), 2), jnp.float32)
    want = jax.vmap(lambda im: _reference(enc, im))(pooled)
    np.testing.assert_allclose(enc.batch(images), want, rtol=1e-5, atol=1e-5)
    np.testing.assert_allclose(
        enc.batch(pooled, pooled=True), want, rtol=1e-5, atol=1e-5
    )
    np.testing.assert_allclose(enc(images[1]), want[1], rtol=1e-5, atol=1e-5)


@pytest.mark.slow
def test_batched_encoder_gradients_match(getkey):
    enc = ImageEncoder(3, EncoderConfig(width=4, embed=5), key=getkey())
    images = jax.random.normal(getkey(), (3, 8, 8, 3))

    def ours(e):
        return jnp.sum(e.batch(images) ** 2)

    def theirs(e):
        return jnp.sum(jax.vmap(lambda im: _reference(e, im))(images) ** 2)

    g1 = eqx.filter_grad(ours)(enc)
    g2 = eqx.filter_grad(theirs)(enc)
    for a, b in zip(jax.tree.leaves(g1), jax.tree.leaves(g2), strict=True):
        np.testing.assert_allclose(a, b, rtol=1e-4, atol=1e-5)


@pytest.mark.parametrize(
    "kernel,stride,padding,size",
    [(3, 2, 1, 9), (3, 2, 1, 8), (1, 2, 0, 7), (3, 3, 0, 11), (5, 2, 2, 10)],
)
def test_strided_convolution_matches_equinox(kernel, stride, padding, size, getkey):
    conv = eqx.nn.Conv2d(3, 5, kernel, stride=stride, padding=padding, key=getkey())
    h = jax.random.normal(getkey(), (4, size, size, 3))
    want = jax.vmap(lambda im: conv(jnp.transpose(im, (2, 0, 1))))(h)
    got = _conv(conv, h)
    np.testing.assert_allclose(got, jnp.transpose(want, (0, 2, 3, 1)), atol=1e-5)

    def ours(cx):
        c, x = cx
        return jnp.sum(jnp.sin(_conv(c, x)))

    def theirs(cx):
        c, x = cx
        return jnp.sum(jnp.sin(jax.vmap(lambda im: c(jnp.transpose(im, (2, 0, 1))))(x)))

    # The gradients of the weights, the bias and the input (what the layer below
    # receives).
    for a, b in zip(
        jax.tree.leaves(eqx.filter_grad(ours)((conv, h))),
        jax.tree.leaves(eqx.filter_grad(theirs)((conv, h))),
        strict=True,
    ):
        np.testing.assert_allclose(a, b, rtol=1e-4, atol=1e-4)


@pytest.mark.slow
def test_batch_loss_is_the_mean_of_window_losses(getkey):
    policy = tiny_policy("infuser", getkey())
    cfg = policy.config
    wins = [window_inputs(cfg, 3, getkey()) for _ in range(4)]
    image, tau, x = (jnp.stack(a) for a in zip(*wins, strict=True))
    u = jax.random.uniform(getkey(), (4, 3, cfg.action.dim))
    each = [window_loss(policy, *w, u[i]) for i, w in enumerate(wins)]
    got = batch_loss(policy, image, tau, x, u, penalty_weight=0.0)
    np.testing.assert_allclose(got, np.mean(each), rtol=1e-5)
    np.testing.assert_allclose(
        embed_batch(policy, image),
        jnp.stack([embed(policy, im) for im in image]),
        rtol=1e-5,
        atol=1e-6,
    )
