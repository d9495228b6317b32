"""Input and action normalisation fitted on training data and stored in the model."""

from __future__ import annotations

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, Float

from infuser.core.actions import ActionSpec
from infuser.core.streams import Windows

_FLOOR = 1e-6


def _along_last(v: Array, like: Array) -> Array:
    return jnp.broadcast_to(v, like.shape)


def _safe_std(std: np.ndarray) -> np.ndarray:
    # A constant channel carries no information; leave it unscaled.
    return np.where(std < _FLOOR, 1.0, std).astype(np.float32)


def _pixel_moments(
    images: np.ndarray,
) -> tuple[Float[np.ndarray, " C"], Float[np.ndarray, " C"]]:
    """Per-channel mean and standard deviation of uint8 images on [0, 1], exactly,
    from each channel's histogram of the 256 levels. A float copy of a converged
    grid's training images would take about 4 GB."""
    C = images.shape[-1]
    flat = images.reshape(-1, C)
    counts = np.zeros((C, 256))
    # bincount widens to intp: a chunk at a time keeps that copy small.
    for start in range(0, flat.shape[0], 1 << 22):
        chunk = flat[start : start + (1 << 22)]
        for c in range(C):
            counts[c] += np.bincount(chunk[:, c], minlength=256)
    p = counts / counts.sum(axis=1, keepdims=True)
    levels = np.arange(256) / 255.0
    mean = p @ levels
    std = np.sqrt((p * (levels[None] - mean[:, None]) ** 2).sum(1))
    return mean.astype(np.float32), std


class Normaliser(eqx.Module):
    """Zero-mean unit-variance scaling of images (per channel, on [0, 1] pixels),
    high-rate samples and continuous action dimensions. Binary action dimensions are
    left as 0/1 labels. Gradients never reach these arrays."""

    image_mean: Float[Array, " C"]
    image_std: Float[Array, " C"]
    x_mean: Float[Array, " n"]
    x_std: Float[Array, " n"]
    u_mean: Float[Array, " mc"]
    u_std: Float[Array, " mc"]

    @staticmethod
    def identity(channels: int, n: int, action: ActionSpec) -> Normaliser:
        m = action.continuous
        return Normaliser(
            image_mean=jnp.zeros(channels),
            image_std=jnp.ones(channels),
            x_mean=jnp.zeros(n),
            x_std=jnp.ones(n),
            u_mean=jnp.zeros(m),
            u_std=jnp.ones(m),
        )

    @staticmethod
    def fit(windows: Windows, action: ActionSpec) -> Normaliser:
        x = windows.x.reshape(-1, windows.x.shape[-1])
        u = windows.u.reshape(-1, windows.u.shape[-1])
        if windows.image.dtype != np.uint8:
            img = windows.image.astype(np.float32) / 255.0
            return Normaliser.fit_arrays(
                x, u, action, pixels=img.reshape(-1, img.shape[-1])
            )
        norm = Normaliser.fit_arrays(x, u, action)
        mean, std = _pixel_moments(windows.image)
        return eqx.tree_at(
            lambda n: (n.image_mean, n.image_std),
            norm,
            (jnp.asarray(mean), jnp.asarray(_safe_std(std))),
        )

    @staticmethod
    def fit_arrays(
        x: np.ndarray,
        u: np.ndarray,
        action: ActionSpec,
        pixels: np.ndarray | None = None,
    ) -> Normaliser:
        """From flat samples: inputs x [M, n], stored actions u [M, m] and pixels
        [P, C] in [0, 1]; without pixels the image scaling is the identity."""
        u = u[:, : action.continuous]
        # Rows with no target (NaN: Delayed-BC's, before the image arrives).
        u = u[np.isfinite(u).all(axis=1)]
        if pixels is None:
            image_mean, image_std = jnp.zeros(1), jnp.ones(1)
        else:
            image_mean = jnp.asarray(pixels.mean(0), jnp.float32)
            image_std = jnp.asarray(_safe_std(pixels.std(0)))
        return Normaliser(
            image_mean=image_mean,
            image_std=image_std,
            x_mean=jnp.asarray(x.mean(0), jnp.float32),
            x_std=jnp.asarray(_safe_std(x.std(0))),
            u_mean=jnp.asarray(u.mean(0), jnp.float32),
            u_std=jnp.asarray(_safe_std(u.std(0))),
        )

    def image(self, pixels: Array) -> Float[Array, "*B H W C"]:
        mean, std = jax.lax.stop_gradient((self.image_mean, self.image_std))
        img = pixels.astype(jnp.float32) / 255.0
        return (img - _along_last(mean, img)) / _along_last(std, img)

    def x(self, x: Array) -> Array:
        mean, std = jax.lax.stop_gradient((self.x_mean, self.x_std))
        return (x - _along_last(mean, x)) / _along_last(std, x)

    def u(self, u: Array) -> Array:
        """Stored actions -> training targets (continuous dims standardised)."""
        mean, std = jax.lax.stop_gradient((self.u_mean, self.u_std))
        m = mean.shape[0]
        cont = u[..., :m]
        cont = (cont - _along_last(mean, cont)) / _along_last(std, cont)
        return jnp.concatenate([cont, u[..., m:]], axis=-1)

    def action(self, raw, spec: ActionSpec) -> np.ndarray:
        """Raw policy output (any leading shape) -> actions in the env's units,
        binary dimensions as 0/1. On the host: it runs once per control step,
        where a device dispatch would cost more than the arithmetic."""
        return host_action(raw, np.asarray(self.u_std), np.asarray(self.u_mean), spec)


def host_action(raw, u_std: np.ndarray, u_mean: np.ndarray, spec: ActionSpec):
    """`Normaliser.action` with its statistics already on the host (an online
    controller reads them once, not at every step)."""
    raw = np.asarray(raw)
    m = spec.continuous
    cont = raw[..., :m] * u_std + u_mean
    logits = raw[..., m:].reshape(*raw.shape[:-1], spec.binary, 2)
    binary = np.argmax(logits, axis=-1).astype(cont.dtype)
    return np.concatenate([cont, binary], axis=-1)
