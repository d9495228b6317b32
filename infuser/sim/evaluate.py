"""Closed-loop evaluation: many environments in lockstep, one batched policy call
per control step, each policy seeing only what a real loop would.

An environment follows the multi-rate observation contract: `obs["x"]` and
`obs["x_t"]` hold the N high-rate samples since the previous step with their
timestamps, and `obs["image"]` is delivered when `obs["image_new"]` is set.

An environment that goes unstable (`PhysicsError`) or returns a non-finite
observation or reward ends its rollout there, marked failed with the reason; the
other rollouts of the batch go on. A failed rollout keeps the rewards it earned
before the fault and never counts as a success.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Callable, Mapping, Sequence
from pathlib import Path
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
from infuser.learn.ensemble import load_policy, member
from infuser.sim.envs import make
from infuser.sim.envs.multirate import PhysicsError


@dataclasses.dataclass(frozen=True)
class Rollout:
    seed: int
    reward_sum: float
    reward_max: float
    steps: int
    failed: str | None = None  # why the environment ended the rollout early

    def to_json(self) -> dict[str, Any]:
        return dataclasses.asdict(self)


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


def guarded_step(
    env: Any, action: np.ndarray, k: int
) -> tuple[tuple[Any, float, bool, bool, dict[str, Any]] | None, str | None]:
    """`env.step(action)`'s five results, or None and why the environment failed
    at step `k`: an unstable simulation, or a non-finite observation or reward."""
    try:
        o, r, term, trunc, info = env.step(action)
    except PhysicsError as e:
        return None, f"step {k}: {e}"
    if not (np.isfinite(r) and np.all(np.isfinite(o["x"]))):
        return None, f"step {k}: non-finite observation or reward"
    return (o, r, term, trunc, info), None


def policy_rollouts(
    make_env: Callable[[], Any],
    policy: AbstractPolicy,
    seeds: list[int],
    *,
    drop_mode: str = "stale",
    record: int = 0,
    forget_memory: bool = False,
) -> tuple[list[Rollout], list[list[dict[str, Any]]]]:
    """Roll out `policy` in len(seeds) environments in lockstep (see `Lockstep`
    for `drop_mode` and `forget_memory`). Returns the rollouts and, for the first
    `record` of them, per-step frames (with the memory the step's interval
    started from)."""
    envs_ = [make_env() for _ in seeds]
    obs = [env.reset(seed=s)[0] for env, s in zip(envs_, seeds, strict=True)]
    ctl = Lockstep(
        policy, envs_[0], obs, drop_mode=drop_mode, forget_memory=forget_memory
    )
    B = len(envs_)
    alive = np.ones(B, bool)
    failed: list[str | None] = [None] * B
    rewards: list[list[float]] = [[] for _ in range(B)]
    frames: list[list[dict[str, Any]]] = [[] for _ in range(min(record, B))]
    k = 0
    while alive.any():
        new = [bool(o["image_new"]) for o in obs]
        act = ctl.act(obs)
        for b in np.flatnonzero(alive):
            if b < len(frames):
                frames[b].append(
                    {
                        "image": obs[b]["image"],
                        "image_new": new[b],
                        "x": obs[b]["x"],
                        "x_t": obs[b]["x_t"],
                        "action": act[b],
                        "memory": np.asarray(ctl.carry.memory[b]),
                    }
                )
            out, failed[b] = guarded_step(envs_[b], act[b], k)
            if out is not None:
                obs[b], r, term, trunc, _ = out
                rewards[b].append(r)
                alive[b] = not (term or trunc)
            else:
                # Its last good observation stays in the batch; its outputs are
                # never read again.
                alive[b] = False
        k += 1
    rolls = [
        Rollout(
            s,
            float(np.sum(r)),
            float(np.max(r)) if r else 0.0,
            len(r),
            failed=f,
        )
        for s, r, f in zip(seeds, rewards, failed, strict=True)
    ]
    return rolls, frames


def evaluate_checkpoint(
    path: str | Path,
    env: str,
    env_config: Mapping[str, Any],
    seeds: list[int],
    *,
    drop_mode: str = "stale",
    members: Sequence[int] | None = None,
    record: int = 0,
) -> list[tuple[list[Rollout], list[list[dict[str, Any]]]]]:
    """The one way a checkpoint is evaluated: each member (all by default) of the
    ensemble at `path` rolled out on `seeds` in `env` built from `env_config` (its
    `T` is the image period, its `p_drop` the drops). Every member meets the same
    episodes. The first member evaluated records `record` rollouts' frames."""
    ensemble, header = load_policy(path)

    def make_env() -> Any:
        return make(env, **env_config)

    # Refused here, by name, rather than as a broadcasting error in the rollout.
    width = make(env, **{**env_config, "render": False}).observation_space["x"].shape
    if width[-1] != header["policy"]["sensor_dim"]:
        raise ValueError(
            f"{env} as configured ({dict(env_config)}) streams {width[-1]} channels "
            f"a sample, but {path}'s policy reads {header['policy']['sensor_dim']}: "
            "run it in the environment its data came from."
        )
    out = []
    for k, i in enumerate(range(header["ensemble"]) if members is None else members):
        out.append(
            policy_rollouts(
                make_env,
                member(ensemble, i),
                seeds,
                drop_mode=drop_mode,
                record=record if k == 0 else 0,
            )
        )
    return out


def expert_rollouts(
    make_env: Callable[[], Any], expert, seeds: list[int]
) -> list[Rollout]:
    env = make_env()
    out = []
    for s in seeds:
        obs, info = env.reset(seed=s)
        rs: list[float] = []
        while True:
            obs, r, term, trunc, info = env.step(expert(info))
            rs.append(r)
            if term or trunc:
                break
        out.append(Rollout(s, float(np.sum(rs)), float(np.max(rs)), len(rs)))
    return out


def successes(rollouts: list[Rollout], success_above: float = 0.0) -> np.ndarray:
    """Which rollouts succeeded: r_max above `success_above`, and no environment
    fault ended them."""
    return np.asarray(
        [r.reward_max > success_above and r.failed is None for r in rollouts], bool
    )


def summarise(rollouts: list[Rollout], success_above: float = 0.0) -> dict[str, float]:
    """Means of r_max and r_sum, and the share of rollouts whose r_max exceeds
    `success_above` (a catch in Ball-in-Cup: r_max = 1); a failed rollout is never
    a success. `failed` counts the rollouts an environment fault ended."""
    rs = np.asarray([r.reward_sum for r in rollouts])
    rm = np.asarray([r.reward_max for r in rollouts])
    ok = np.asarray([r.failed is None for r in rollouts])
    return {
        "rollouts": len(rollouts),
        "failed": int((~ok).sum()),
        "success": float(np.mean(successes(rollouts, success_above))),
        "r_sum_mean": float(rs.mean()),
        "r_sum_std": float(rs.std()),
        "r_max_mean": float(rm.mean()),
        "r_max_std": float(rm.std()),
    }
