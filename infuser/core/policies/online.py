"""The online form: a policy stepped one control step at a time, as the evaluator
and the controller run it. An HCT policy's step is `advance` over the samples
that arrived; a `StepPolicy` steps itself."""

from __future__ import annotations

import jax.numpy as jnp
from jaxtyping import Array, Float

from infuser.core.interpolation import interval_path
from infuser.core.policies.base import (
    AbstractPolicy,
    OnlineState,
    StepPolicy,
    advance,
    context,
    embed,
    interval_policy,
    start_interval,
)


def online_start(
    policy: AbstractPolicy, image: Array, x0: Float[Array, " n"]
) -> tuple[OnlineState, Float[Array, " out"]]:
    """Begin an episode's first interval on an image: the state at tau = 0, u(0)."""
    return online_restart(policy, embed(policy, image), x0)


def online_restart(
    policy: AbstractPolicy,
    z_s: Float[Array, " e"],
    x0: Float[Array, " n"],
    memory: Float[Array, " mem"] | None = None,
) -> tuple[OnlineState, Float[Array, " out"]]:
    """Begin an interval on an already embedded image (a stale one, after a drop),
    with the memory the previous interval passed on (`online_memory`; none at an
    episode's start)."""
    if isinstance(policy, StepPolicy):
        return policy.restart(z_s, x0, memory)
    policy = interval_policy(policy)
    if memory is None:
        memory = jnp.zeros((policy.config.memory,), z_s.dtype)
    xn = policy.norm.x(x0)
    state, u0 = start_interval(policy, context(policy, z_s, memory), xn)
    return OnlineState(z_s, memory, state, jnp.zeros(()), xn), u0


def online_memory(policy: AbstractPolicy, carry: OnlineState) -> Float[Array, " mem"]:
    """The memory the interval in `carry` passes on, from its latent at the last
    action it stepped to (as `passed_memory` of the same samples)."""
    if isinstance(policy, StepPolicy):
        return policy.passes_on(carry)
    policy = interval_policy(policy)
    c = context(policy, carry.z_s, carry.memory)
    X = jnp.concatenate([carry.last_x, carry.last_tau[None]])
    return policy.fusion.memory(policy.latent(c, carry.state, X), carry.memory)


def online_step(
    policy: AbstractPolicy,
    carry: OnlineState,
    tau: Float[Array, " M"],
    x: Float[Array, "M n"],
) -> tuple[OnlineState, Float[Array, " out"]]:
    """Advance over one control interval given the samples that arrived in it
    (`tau` relative to the last image, strictly after the previous action's time;
    the last one at the new action's time). Returns the new carry and the output."""
    if isinstance(policy, StepPolicy):
        return policy.step(carry, tau, x)
    policy = interval_policy(policy)
    xn = policy.norm.x(x)
    taus = jnp.concatenate([carry.last_tau[None], tau])
    xs = jnp.concatenate([carry.last_x[None], xn])
    path = interval_path(policy.config.interpolation, taus, xs)
    c = context(policy, carry.z_s, carry.memory)
    state, _, u = advance(policy, c, carry.state, path)
    return OnlineState(carry.z_s, carry.memory, state, tau[-1], xn[-1]), u
