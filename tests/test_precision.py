"""The encoder's mixed precision: bf16 products summed in float32 against the
float32 encoder, and the hardware rule that picks one."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from infuser.core.config import EncoderConfig
from infuser.core.nn import ImageEncoder
from infuser.learn.precision import native_bf16, resolve


def _encoder(precision):
    cfg = EncoderConfig(width=8, embed=16, precision=precision)
    return ImageEncoder(3, cfg, key=jax.random.key(0))


def test_bf16_encoder_keeps_float32_parameters_and_agrees_to_bf16_rounding():
    fp32, bf16 = _encoder("fp32"), _encoder("bf16")
    leaves = jax.tree_util.tree_leaves(bf16)
    assert all(leaf.dtype == jnp.float32 for leaf in leaves)
    images = jax.random.normal(jax.random.key(1), (4, 16, 16, 3))
    a, b = fp32.batch(images), bf16.batch(images)
    assert b.dtype == jnp.float32
    # bfloat16 keeps 8 bits of mantissa: ~0.4% a rounding, a few % after ten
    # layers, far from the embeddings' own scale.
    rel = float(jnp.linalg.norm(a - b) / jnp.linalg.norm(a))
    assert 0 < rel < 0.05


def test_bf16_gradients_follow_the_float32_ones():
    fp32, bf16 = _encoder("fp32"), _encoder("bf16")
    images = jax.random.normal(jax.random.key(1), (4, 16, 16, 3))

    def grad(enc):
        g = jax.grad(lambda e: jnp.sum(e.batch(images) ** 2))(enc)
        return np.concatenate([np.ravel(x) for x in jax.tree_util.tree_leaves(g)])

    a, b = grad(fp32), grad(bf16)
    assert np.isfinite(b).all()
    assert np.dot(a, b) / (np.linalg.norm(a) * np.linalg.norm(b)) > 0.99


@pytest.mark.parametrize(
    "probe, want",
    [
        ({"platform": "cpu", "cpu_flags": "fpu sse avx2 fma"}, "fp32"),
        ({"platform": "cpu", "cpu_flags": "avx512f avx512_bf16 amx_tile"}, "bf16"),
        ({"platform": "cpu", "cpu_flags": "amx_bf16 amx_tile"}, "bf16"),
        ({"platform": "gpu", "capability": "7.0"}, "fp32"),
        ({"platform": "gpu", "capability": "9.0"}, "bf16"),
        ({"platform": "tpu"}, "bf16"),
    ],
)
def test_auto_takes_bf16_only_where_the_device_computes_it_natively(probe, want):
    assert resolve("auto", **probe)[0] == want
    assert resolve("fp32", **probe) == ("fp32", "asked for")


def test_a_flag_must_be_a_whole_word_of_cpuinfo():
    assert not native_bf16("cpu", cpu_flags="flags: xamx_bf16y")[0]
    with pytest.raises(ValueError, match="precision must be one of"):
        resolve("fp16")
