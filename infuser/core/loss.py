"""The behaviour-cloning loss (1/T) * integral_0^{T-1} l(u_theta(tau), uhat(tau)) dtau.

uhat is the piecewise-linear interpolant of the expert's actions at tau = 0..T-1. The
integral is what the policy's own solver gives an extra state integrated alongside its
latent (an augmented cost ODE), so it is exact for the solver's order, not a sum over
samples (`policies.base.advance` makes its readouts after the solver's scan).
"""

from __future__ import annotations

import equinox as eqx
import jax
import jax.numpy as jnp
from jaxtyping import Array, Float, Scalar

from infuser.core.actions import ActionSpec
from infuser.core.policies import (
    AbstractPolicy,
    StepPolicy,
    embed,
    embed_batch,
    flow_passing_memory,
)


def pointwise_loss(
    raw: Float[Array, " out"], target: Float[Array, " m"], spec: ActionSpec
) -> Scalar:
    """Squared error on continuous dimensions plus cross-entropy of each binary
    dimension's two logits against its (possibly fractional) label."""
    mc = spec.continuous
    loss = jnp.sum((raw[:mc] - target[:mc]) ** 2)
    if spec.binary:
        logits = raw[mc:].reshape(spec.binary, 2)
        logp = jax.nn.log_softmax(logits, axis=-1)
        p1 = target[mc:]
        loss = loss - jnp.sum((1.0 - p1) * logp[:, 0] + p1 * logp[:, 1])
    return loss


def linear_interpolant(u: Float[Array, "T m"], tau: Array) -> Float[Array, " m"]:
    """uhat(tau) through u[k] at tau = k, clamped to [0, T-1]."""
    T = u.shape[0]
    k = jnp.clip(jnp.floor(tau), 0, max(T - 2, 0)).astype(jnp.int32)
    frac = jnp.clip(tau - k, 0.0, 1.0)
    nxt = jnp.minimum(k + 1, T - 1)
    return u[k] + frac * (u[nxt] - u[k])


def window_loss(
    policy: AbstractPolicy,
    image: Array,
    tau: Float[Array, " K"],
    x: Float[Array, "K n"],
    u: Float[Array, "T m"],
) -> Scalar:
    """The integral BC loss of one window (stored actions in, normalised inside)."""
    return window_loss_embedded(policy, embed(policy, image), tau, x, u)


def window_loss_embedded(
    policy: AbstractPolicy,
    z_s: Float[Array, " e"],
    tau: Float[Array, " K"],
    x: Float[Array, "K n"],
    u: Float[Array, "T m"],
    memory: Float[Array, " mem"] | None = None,
    key: Array | None = None,
) -> Scalar:
    """`window_loss` from the window image's embedding (and, for a policy with
    memory, what the interval before passed on). `key`: the randomness of a
    policy whose loss samples (ACT's CVAE); the others take none."""
    return window_loss_and_memory(policy, z_s, tau, x, u, memory, key)[0]


def window_loss_and_memory(
    policy: AbstractPolicy,
    z_s: Float[Array, " e"],
    tau: Float[Array, " K"],
    x: Float[Array, "K n"],
    u: Float[Array, "T m"],
    memory: Float[Array, " mem"] | None = None,
    key: Array | None = None,
) -> tuple[Scalar, Float[Array, " mem"]]:
    """`window_loss_embedded` and the memory the window passes on, from one solve.
    A `StepPolicy` brings its own loss and passes nothing on in training."""
    if isinstance(policy, StepPolicy):
        loss = policy.window_loss(z_s, tau, x, u, key)
        return loss, jnp.zeros((0,), z_s.dtype)
    spec = policy.config.action
    # NaN rows have no target (Delayed-BC's, before the image arrives; a
    # continue-mode window's, after its interval): a control interval counts
    # where both its ends are real. The integral is then averaged over the
    # real rows, as over all T without NaN.
    real = jnp.all(jnp.isfinite(u), axis=1)
    target = policy.norm.u(jnp.where(real[:, None], u, 0.0))
    T = u.shape[0]

    def integrand(raw, t, k):
        counts = real[k] & real[jnp.minimum(k + 1, T - 1)]
        loss = pointwise_loss(raw, linear_interpolant(target, t), spec)
        return jnp.where(counts, loss, 0.0)

    outs, integral, passed = flow_passing_memory(
        policy, z_s, tau, x, integrand=integrand, memory=memory
    )
    if T == 1:
        # The integral over [0, 0] is empty; its limit as an average is l at tau=0.
        return pointwise_loss(outs[0], target[0], spec), passed
    return integral / jnp.sum(real), passed


def batch_loss(
    policy: AbstractPolicy,
    image: Array,
    tau: Float[Array, "B K"],
    x: Float[Array, "B K n"],
    u: Float[Array, "B T m"],
    *,
    penalty_weight: float,
    pooled: bool = False,
) -> Scalar:
    """Mean window loss of a batch plus the weight penalty. The images are embedded
    in one batched encoder call; `pooled` as in `embed_batch`."""
    z_s = embed_batch(policy, image, pooled=pooled)
    return batch_loss_embedded(policy, z_s, tau, x, u, penalty_weight=penalty_weight)


def batch_loss_embedded(
    policy: AbstractPolicy,
    z_s: Float[Array, "B e"],
    tau: Float[Array, "B K"],
    x: Float[Array, "B K n"],
    u: Float[Array, "B T m"],
    *,
    penalty_weight: float | Array,
    memory: Float[Array, "B mem"] | None = None,
    key: Array | None = None,
) -> Scalar:
    """`batch_loss` from the images' embeddings; `key` split over the windows."""
    B = u.shape[0]
    if memory is None:
        memory = jnp.zeros((B, policy.config.memory), z_s.dtype)
    keys = None if key is None else jax.random.split(key, B)
    losses = eqx.filter_vmap(window_loss_embedded, in_axes=(None, 0, 0, 0, 0, 0, 0))(
        policy, z_s, tau, x, u, memory, keys
    )
    return jnp.mean(losses) + penalty_weight * policy.penalty()
