"""One jitted training step of the whole ensemble, and the loss it takes
without chains: each window after its predecessor (one interval of memory)."""

from __future__ import annotations

import equinox as eqx
import jax
import jax.numpy as jnp
import optax
from jaxtyping import Array, Float

from infuser.core.loss import (
    batch_loss_embedded,
)
from infuser.core.policies import AbstractPolicy, embed_batch, passed_memory
from infuser.learn.ensemble import member

_optimiser = optax.scale_by_adam()


# Compiled as one program: op by op, each leaf's zeros were a compilation.
_init_optimiser = eqx.filter_jit(eqx.filter_vmap(_optimiser.init))


def ensemble_loss(
    models: AbstractPolicy,
    image: Array,
    tau: Float[Array, "E B K"],
    x: Float[Array, "E B K n"],
    u: Float[Array, "E B T m"],
    *previous: Array,
    penalty_weight: float | Array,
    pooled: bool = False,
    key: Array | None = None,
) -> tuple[Array, Float[Array, " E"], Float[Array, "E B mem"] | None]:
    """The sum of every member's `batch_loss` on its own batch, the losses, and
    with memory the memory each window received ([E, B, mem]; else None).
    Members are independent, so the gradient of the sum is each member's own.

    `previous`, for a policy with memory: each window's predecessor (image, tau, x)
    and whether it exists (`_Arrays.gather`), and with stored memory what the
    predecessor received. The predecessor runs from that memory (else zero) and
    passes its memory on, so the gradient reaches the memory through one
    interval: truncated backpropagation through time, one interval deep.

    `key`: randomness for a policy whose loss samples (ACT), one per member."""
    # The encoder is unrolled over members: vmapping a convolution over weight sets
    # makes XLA:CPU run it as a grouped convolution, about 3x slower than one
    # batched NHWC convolution per member. The rest (small matmuls) is vmapped.
    z_s = _embedded(models, image, pooled)
    if not previous:
        keys = None if key is None else jax.random.split(key, tau.shape[0])

        def one(model, z, t, xx, uu, k):
            return batch_loss_embedded(
                model, z, t, xx, uu, penalty_weight=penalty_weight, key=k
            )

        losses = eqx.filter_vmap(one)(models, z_s, tau, x, u, keys)
        return jnp.sum(losses), losses, None
    prev_image, prev_tau, prev_x, has_prev, *stored = previous
    z_prev = _embedded(models, prev_image, pooled)
    # What each predecessor received: a constant of this step (stored state).
    received = (
        jax.lax.stop_gradient(stored[0])
        if stored
        else jnp.zeros((*has_prev.shape, models.config.memory), tau.dtype)
    )

    def with_memory(model, z, t, xx, uu, zp, tp, xp, has, got):
        m = _passed_on(model, zp, tp, xp, has, got)
        loss = batch_loss_embedded(
            model, z, t, xx, uu, penalty_weight=penalty_weight, memory=m
        )
        return loss, m

    losses, m = eqx.filter_vmap(with_memory)(
        models, z_s, tau, x, u, z_prev, prev_tau, prev_x, has_prev, received
    )
    return jnp.sum(losses), losses, m


def _embedded(models: AbstractPolicy, images: Array, pooled: bool) -> Array:
    """Each member's images [E, B, ...] through its own encoder, [E, B, e]."""
    return jnp.stack(
        [
            embed_batch(member(models, i), images[i], pooled=pooled)
            for i in range(images.shape[0])
        ]
    )


def _passed_on(model, zp, tp, xp, has, got) -> Float[Array, "B mem"]:
    """What each window's predecessor (embedded `zp`, `tp`, `xp`, starting from
    `got`) passes on; zero for a window with none."""
    m = jax.vmap(lambda a, b, c, g: passed_memory(model, a, b, c, memory=g))(
        zp, tp, xp, got
    )
    return jnp.where(has[:, None], m, 0.0)


@eqx.filter_jit
def _train_step(
    models, opt_state, lr, penalty_weight, *batch, loss=ensemble_loss, key=None
):
    """One step of every member on `batch` for `loss` (`ensemble_loss` or
    `chain_loss`); images already pooled by the encoder's factor. Also returns
    the memory each window received (None without memory). `key`: the step's
    randomness, for a loss that samples (ACT's, through `ensemble_loss`)."""
    extra = {} if key is None else {"key": key}

    def total(models):
        t, losses, m = loss(
            models, *batch, penalty_weight=penalty_weight, pooled=True, **extra
        )
        return t, (losses, m)

    (_, (loss, m)), grads = eqx.filter_value_and_grad(total, has_aux=True)(models)

    models, opt_state = eqx.filter_vmap(_update)(models, opt_state, lr, grads)
    return models, opt_state, loss, m


def _update(model, state, lr, grads):
    """One member's Adam step at rate `lr`."""
    updates, state = _optimiser.update(grads, state)
    updates = jax.tree_util.tree_map(lambda d: -lr * d, updates)
    return eqx.apply_updates(model, updates), state
