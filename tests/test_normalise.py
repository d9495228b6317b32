"""The normaliser's fitted moments against NumPy's in float64."""

import numpy as np
from hypothesis import given, settings
from hypothesis import strategies as st
from hypothesis.extra import numpy as hnp

from infuser.core.actions import ActionSpec
from infuser.core.normalise import Normaliser
from infuser.core.streams import Windows


def _windows(image: np.ndarray) -> Windows:
    B = image.shape[0]
    rng = np.random.default_rng(0)
    return Windows(
        image=image,
        image_age=np.zeros(B, np.int64),
        tau=np.tile(np.arange(3.0), (B, 1)),
        x=rng.normal(size=(B, 3, 2)),
        u=rng.normal(size=(B, 2, 2)),
    )


@settings(max_examples=40, deadline=None)
@given(
    hnp.arrays(
        np.uint8,
        st.tuples(
            st.integers(1, 4), st.integers(1, 5), st.integers(1, 5), st.integers(1, 3)
        ),
    )
)
def test_uint8_images_get_float64_moments(image):
    norm = Normaliser.fit(_windows(image), ActionSpec(2, 0))
    ref = image.reshape(-1, image.shape[-1]).astype(np.float64) / 255.0
    std = ref.std(0)
    np.testing.assert_allclose(norm.image_mean, ref.mean(0), rtol=1e-6, atol=1e-7)
    # A constant channel is left unscaled.
    want = np.where(std < 1e-6, 1.0, std)
    np.testing.assert_allclose(norm.image_std, want, rtol=1e-5, atol=1e-7)


def test_uint8_and_float_images_fit_the_same_scaling():
    rng = np.random.default_rng(1)
    image = rng.integers(0, 256, size=(6, 8, 8, 3), dtype=np.uint8)
    a = Normaliser.fit(_windows(image), ActionSpec(2, 0))
    b = Normaliser.fit(_windows(image.astype(np.float32)), ActionSpec(2, 0))
    for field in ("image_mean", "image_std", "x_mean", "x_std", "u_mean", "u_std"):
        np.testing.assert_allclose(
            getattr(a, field), getattr(b, field), rtol=1e-5, err_msg=field
        )
