"""How precisely a policy's image encoder can read positions off the image.

Cloth-Covering rests on reading the block's position from the first image: the
expert given it with 2 cm of noise still covers it in 0.97 of episodes, with 4 cm
in 0.85. This trains the policy preset's own encoder (`ImageEncoder`, at a given
pooling and width) with a linear head to regress the positions the image shows
(`diagnose.IMAGE_SHOWS`, from privileged state) from each episode's first image,
and reports the error on held-out episodes beside the error of always answering
the training mean. An encoder that cannot localise the block to about 2 cm here,
with the position as its only target, will not do better inside a policy.
"""

from __future__ import annotations

import dataclasses
from typing import Any

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import optax
from jaxtyping import Array, Float, UInt8

from infuser.core.config import EncoderConfig
from infuser.core.nn import ImageEncoder, pool_images
from infuser.lab.diagnose import IMAGE_SHOWS, shown_episodes


@dataclasses.dataclass(frozen=True)
class LocaliseConfig:
    steps: int = 3000
    batch_size: int = 64
    lr: float = 1e-3

    def __post_init__(self) -> None:
        if min(self.steps, self.batch_size) < 1 or not self.lr > 0:
            raise ValueError(
                f"LocaliseConfig needs steps and batch_size >= 1 and lr > 0, got "
                f"{self}."
            )


def first_images(
    path: str, env: str
) -> tuple[UInt8[np.ndarray, "E H W C"], dict[str, Float[np.ndarray, "E d"]]]:
    """Each complete episode's first image, and what it shows (privileged)."""
    images: list[np.ndarray] = []
    shown: dict[str, list[np.ndarray]] = {}
    # shown_episodes has checked the env before the first episode.
    for _, ep, priv in shown_episodes(path, env):
        images.append(np.asarray(ep.images.values[0]))
        for k in IMAGE_SHOWS[env]:
            at_reset = np.asarray(priv[k][0], np.float64).reshape(-1)
            shown.setdefault(k, []).append(at_reset)
    if len(images) < 2:
        raise ValueError(
            f"Dataset {path} has {len(images)} complete episodes; localisation "
            "needs at least 2 (some to train on, some held out)."
        )
    return np.stack(images), {k: np.stack(v) for k, v in shown.items()}


class _Probe(eqx.Module):
    encoder: ImageEncoder
    head: eqx.nn.Linear

    def __call__(self, images: Float[Array, "B H W C"]) -> Float[Array, "B d"]:
        return jax.vmap(self.head)(self.encoder.batch(images, pooled=True))


def localise(
    images: UInt8[np.ndarray, "E H W C"],
    shown: dict[str, Float[np.ndarray, "E d"]],
    encoder: EncoderConfig,
    cfg: LocaliseConfig,
    *,
    held_out: float = 0.2,
    seed: int = 0,
) -> dict[str, Any]:
    """Train `encoder` and a linear head on the first (1 - held_out) of the
    episodes; the root-mean-square error of each shown position on the rest (in
    the simulator's units, metres), and that of the training mean."""
    E = len(images)
    n_test = int(round(held_out * E))
    if not 0 < n_test < E:
        raise ValueError(
            f"held_out {held_out} of {E} episodes leaves none to train on or none "
            "held out."
        )
    keys = list(shown)
    y = np.concatenate([shown[k] for k in keys], axis=1)
    # Pooled once, as a policy's training arrays are, then standardised per
    # channel on the pooled training images.
    x = np.asarray(pool_images(images.astype(np.float32) / 255.0, encoder.pool))
    train, test = slice(0, E - n_test), slice(E - n_test, E)
    mean = x[train].mean((0, 1, 2))
    std = x[train].std((0, 1, 2)) + 1e-6
    x = (x - mean) / std
    y_mean, y_std = y[train].mean(0), y[train].std(0) + 1e-9
    target = ((y - y_mean) / y_std).astype(np.float32)

    k_enc, k_head = jax.random.split(jax.random.key(seed))
    probe = _Probe(
        ImageEncoder(images.shape[-1], encoder, key=k_enc),
        eqx.nn.Linear(encoder.embed, y.shape[1], key=k_head),
    )
    opt = optax.adam(optax.cosine_decay_schedule(cfg.lr, cfg.steps))
    state = opt.init(eqx.filter(probe, eqx.is_array))

    @eqx.filter_jit
    def step(probe, state, xb, yb):
        grads = eqx.filter_grad(lambda p: jnp.mean((p(xb) - yb) ** 2))(probe)
        updates, state = opt.update(grads, state, eqx.filter(probe, eqx.is_array))
        return eqx.apply_updates(probe, updates), state

    rng = np.random.default_rng(seed)
    n_train = E - n_test
    for _ in range(cfg.steps):
        idx = rng.integers(0, n_train, min(cfg.batch_size, n_train))
        probe, state = step(probe, state, jnp.asarray(x[idx]), target[idx])
    pred = np.asarray(probe(jnp.asarray(x[test]))) * y_std + y_mean

    def rmse(err: np.ndarray) -> float:
        return float(np.sqrt(np.mean(np.sum(err**2, axis=1))))

    out: dict[str, Any] = {"train_episodes": n_train, "held_out_episodes": n_test}
    at = np.cumsum([shown[k].shape[1] for k in keys])[:-1]
    for k, err, base in zip(
        keys,
        np.split(pred - y[test], at, axis=1),
        np.split(y_mean - y[test], at, axis=1),
        strict=True,
    ):
        out[k] = {"rmse": rmse(err), "rmse_of_mean": rmse(base)}
    return out
