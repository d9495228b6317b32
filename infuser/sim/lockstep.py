"""One batched policy call per control step for many environments in lockstep,
each policy seeing only what a real loop would (`Lockstep`)."""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from typing import Any

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np

from infuser.core.config import DROP_MODES
from infuser.core.policies import (
    AbstractPolicy,
    embed,
    online_memory,
    online_restart,
    online_start,
    online_step,
)


def _restart_or_step(policy, carry, z_s, restart, first, tau, x):
    """One policy call for a batch of environments: restart the ones that begin an
    interval (with the memory the interval before passes on, none at an episode's
    `first` step), step the rest."""
    memory = jax.vmap(lambda c: online_memory(policy, c))(carry)
    memory = jnp.where(first[:, None], jnp.zeros_like(memory), memory)
    fresh, u0 = jax.vmap(lambda z, x0, m: online_restart(policy, z, x0, m))(
        z_s, x[:, -1], memory
    )
    moved, u = jax.vmap(lambda c, t, xs: online_step(policy, c, t, xs))(carry, tau, x)

    # Restarted envs take the fresh branch; their stepped branch (samples stamped
    # before the new interval) is discarded, never read.
    def pick(a, b):
        return jnp.where(restart.reshape(-1, *([1] * (a.ndim - 1))), a, b)

    return jax.tree_util.tree_map(pick, fresh, moved), pick(u0, u)


# The policy is an argument, not a closure: every checkpoint of the same
# architecture shares one compiled function, so evaluating during training, or
# one environment at a time, never recompiles.
@eqx.filter_jit
def _with_images(policy, carry, images, new, restart, first, tau, x):
    z_new = jax.vmap(lambda im: embed(policy, im))(images)
    z_s = jnp.where(new[:, None], z_new, carry.z_s)
    return _restart_or_step(policy, carry, z_s, restart, first, tau, x)


@eqx.filter_jit
def _without_images(policy, carry, restart, first, tau, x):
    return _restart_or_step(policy, carry, carry.z_s, restart, first, tau, x)


@eqx.filter_jit
def _start(policy, images, x0):
    return jax.vmap(lambda im, x: online_start(policy, im, x))(images, x0)


class Lockstep:
    """A policy driving a batch of environments in lockstep: one batched policy
    call per control step, each policy seeing only what a real loop would. An
    interval restarts on a delivered image, or (drop_mode "stale") when an image
    was due (every `T` control steps of the environment's config) and dropped.
    With `forget_memory`, every interval starts from an empty memory, as an
    episode's first does."""

    def __init__(
        self,
        policy: AbstractPolicy,
        env: Any,
        obs: Sequence[Mapping[str, Any]],
        *,
        drop_mode: str = "stale",
        forget_memory: bool = False,
    ):
        if drop_mode not in DROP_MODES:
            raise ValueError(
                f"drop_mode must be 'stale' or 'continue', got {drop_mode!r}."
            )
        got = env.observation_space["x"].shape[0]
        if got != policy.config.samples_per_step:
            raise ValueError(
                f"The policy was trained on {policy.config.samples_per_step} "
                f"high-rate samples per control step; this environment sends {got}. "
                "Build the environment with the config its training data was "
                "collected with."
            )
        self.policy = policy
        self.drop_mode, self.forget_memory = drop_mode, forget_memory
        self._for_env = env.action_spec.for_env
        self._dt = env.config.control_dt
        self._image_period = env.config.T
        self._t0 = np.zeros(len(obs))
        self._k = 0
        # A carry of the right structure to start from; every env restarts at
        # step 0.
        img0 = jnp.asarray(np.stack([o["image"] for o in obs]))
        x0 = jnp.asarray(np.stack([o["x"][-1] for o in obs]))
        self.carry, _ = _start(policy, img0, x0)

    def act(self, obs: Sequence[Mapping[str, Any]]) -> np.ndarray:
        """The environments' actions for this control step, from their latest
        observations (one per environment, in the batch's order)."""
        B, dt, k = len(obs), self._dt, self._k
        t = k * dt
        new = np.array([bool(o["image_new"]) for o in obs])
        due = (t - self._t0) >= self._image_period * dt - 1e-6 * dt
        restart = new | (due & (self.drop_mode == "stale"))
        self._t0 = np.where(restart, t, self._t0)
        x = np.stack([o["x"] for o in obs]).reshape(
            B, -1, self.policy.config.sensor_dim
        )
        tau = (np.stack([o["x_t"] for o in obs]) - self._t0[:, None]) / dt
        args = (
            jnp.asarray(restart),
            jnp.full(B, k == 0 or self.forget_memory),
            jnp.asarray(tau, jnp.float32),
            jnp.asarray(x),
        )
        if new.any():
            images = jnp.asarray(np.stack([o["image"] for o in obs]))
            self.carry, raw = _with_images(
                self.policy, self.carry, images, jnp.asarray(new), *args
            )
        else:
            self.carry, raw = _without_images(self.policy, self.carry, *args)
        self._k += 1
        return self._for_env(self.policy.norm.action(raw, self.policy.config.action))
