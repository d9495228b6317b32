"""The chained-memory loss: chains of consecutive windows, the gradient through
all of them, and the held-out chains that pass each episode's memory on as
deployed."""

from __future__ import annotations

from typing import Any

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, Float

from infuser.core.loss import (
    window_loss_and_memory,
    window_loss_embedded,
)
from infuser.core.policies import AbstractPolicy, embed_batch
from infuser.learn.arrays import _Arrays
from infuser.learn.ensemble import member
from infuser.learn.sharding import (
    put_replicated,
    to_host,
)
from infuser.learn.step import _embedded, _passed_on


def chain_loss(
    models: AbstractPolicy,
    image: Array,
    tau: Float[Array, "E S L K"],
    x: Float[Array, "E S L K n"],
    u: Float[Array, "E S L T m"],
    real: Array,
    received: Float[Array, "E S mem"],
    hidden: Float[Array, "E S L p"] | None = None,
    *,
    penalty_weight: float | Array,
    pooled: bool = False,
    hidden_weight: float = 0.0,
) -> tuple[Array, Float[Array, " E"], Float[Array, "E S L+1 mem"]]:
    """`ensemble_loss` on chains of windows (`_Arrays.chains`): each chain's first
    window starts from the memory it `received` (a constant of the step: stored
    state), and each window passes its memory to the next. A member's loss is the
    mean over its chains' real windows (`real` [E, S, L]) plus the penalty. Also
    returns what each window received and what each chain's last passes on.

    With `hidden` (each window's standardised hidden parameters), the total adds
    `hidden_weight` times the mean over real windows of the squared error of the
    policy's head (`Fusion.read_hidden`) on the memory each window passes on;
    the losses returned stay the BC losses, comparable with the held-out ones."""
    E, S, L = real.shape
    flat = image.reshape(E, S * L, *image.shape[3:])
    z = _embedded(models, flat, pooled).reshape(E, S, L, -1)

    def one(model, z, t, xx, uu, ok, m0, target):
        def link(m, w):
            zj, tj, xj, uj = w
            loss, passed = jax.vmap(
                lambda a, b, c, d, g: window_loss_and_memory(model, a, b, c, d, g)
            )(zj, tj, xj, uj, m)
            return passed, (loss, m)

        by_place = tuple(jnp.swapaxes(a, 0, 1) for a in (z, t, xx, uu))
        last, (losses, got) = jax.lax.scan(link, m0, by_place)
        count = jnp.maximum(jnp.sum(ok), 1)
        mean = jnp.sum(jnp.where(ok.T, losses, 0.0)) / count
        got = jnp.concatenate([jnp.swapaxes(got, 0, 1), last[:, None]], axis=1)
        bc = mean + penalty_weight * model.penalty()
        if target is None:
            return bc, bc, got
        read = jax.vmap(jax.vmap(model.fusion.read_hidden))(got[:, 1:])
        error = jnp.sum(jnp.where(ok[..., None], (read - target) ** 2, 0.0))
        return bc + hidden_weight * error / count, bc, got

    totals, losses, m = eqx.filter_vmap(one)(
        models, z, tau, x, u, real, jax.lax.stop_gradient(received), hidden
    )
    return jnp.sum(totals), losses, m


@eqx.filter_jit
def _chain_link(models, image, tau, x, u, p_image, p_tau, p_x, has, received):
    """Every member's loss on each of the same windows [members, B], its
    predecessors starting from `received` ([members, B, mem]), and the memory each
    window received."""
    members = jax.tree_util.tree_leaves(models)[0].shape[0]

    def one(i):
        model = member(models, i)
        z = embed_batch(model, image, pooled=True)
        zp = embed_batch(model, p_image, pooled=True)
        m = _passed_on(model, zp, p_tau, p_x, has, received[i])
        losses = jax.vmap(
            lambda a, b, c, d, g: window_loss_embedded(model, a, b, c, d, g)
        )(z, tau, x, u, m)
        return losses, m

    losses, m = zip(*(one(i) for i in range(members)), strict=True)
    return jnp.stack(losses), jnp.stack(m)


def _chained(
    models: AbstractPolicy, arrays: _Arrays, chunk: int, mesh: Any = None
) -> tuple[np.ndarray, Float[np.ndarray, "E n mem"]]:
    """Each member's loss with each episode's memory chained from its first
    window, and the memory each window received so: the windows at each place in
    the chain run together, after those before them, so each window is run once
    as itself and once as a predecessor."""
    members = jax.tree_util.tree_leaves(models)[0].shape[0]
    n, levels = len(arrays.u), arrays.levels
    received = np.zeros((members, n, models.config.memory), np.float32)
    # One chunk size for every call, so the loss compiles once.
    size = min(chunk, max(len(lv) for lv in levels))
    total = np.zeros(members)
    for level in levels:
        for lo in range(0, len(level), size):
            real = level[lo : lo + size]
            # Padded with copies of a real window, whose results are dropped.
            idx = np.concatenate([real, np.full(size - len(real), real[0])])
            batch = arrays.gather(idx, received)
            if mesh is not None and jax.process_count() > 1:
                batch = put_replicated(batch, mesh)
            losses, m = _chain_link(models, *batch)
            total += to_host(losses)[:, : len(real)].sum(axis=1)
            received[:, real] = to_host(m)[:, : len(real)]
    return total / n, received
