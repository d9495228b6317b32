"""Delayed-BC, a protocol beyond the paper: each image reaches the policy `delay`
seconds after it was taken, as a real camera's do (exposure, transport,
encoding).

The policy runs in the online `Controller`, the one a server runs, fed as a
robot would feed it: every high-rate sample at its stamp, each image when it
arrives, an action at every control tick. Two settings:

- stamped: the image keeps its capture stamp. The controller starts the new
  interval at that stamp and catches up over the samples it already holds (an
  HCT policy integrates over them; ACT takes each of those steps' queries, each
  with the image's age then). Until the image arrives, actions come from the
  interval in progress (the `continue` mode);
- naive: the image is stamped when it arrives, as if it had just been taken.

Until the episode's first image arrives the robot holds still (zero action): no
policy can act before it has seen anything.
"""

from __future__ import annotations

import collections
import functools
from collections.abc import Callable, Mapping
from pathlib import Path
from typing import Any

import numpy as np

from infuser.core.config import DELAY_SETTINGS as SETTINGS
from infuser.core.policies import AbstractPolicy
from infuser.deploy.controller import Controller
from infuser.deploy.programs import Programs
from infuser.learn.ensemble import load_policy, member
from infuser.sim.env_pool import EnvPool
from infuser.sim.envs import make
from infuser.sim.evaluate import Rollout


def delayed_rollouts(
    make_env: Callable[[], Any],
    policy: AbstractPolicy,
    seeds: list[int],
    delay: float,
    *,
    setting: str = "stamped",
    workers: int | None = 0,
    pool: EnvPool | None = None,
) -> list[Rollout]:
    """One rollout per seed, each image delivered `delay` seconds late. The
    episodes run side by side, each with its own controller, their environments
    stepped in `workers` processes (0: here; see `EnvPool`) or in `pool`, which
    holds len(seeds) environments and is kept by the caller."""
    if setting not in SETTINGS:
        raise ValueError(f"setting must be one of {SETTINGS}, got {setting!r}.")
    if not (np.isfinite(delay) and delay >= 0):
        raise ValueError(f"delay must be a finite number of seconds >= 0, got {delay}.")
    if pool is None:
        with EnvPool(make_env, len(seeds), workers) as own:
            return delayed_rollouts(
                make_env, policy, seeds, delay, setting=setting, pool=own
            )
    programs = Programs(policy)  # compiled once for every episode
    spec = make_env()  # never reset or stepped: the config and action spec
    episodes = [
        _Episode(spec, policy, programs, seed, delay, setting, obs)
        for seed, obs in zip(seeds, pool.reset(seeds), strict=True)
    ]
    k = 0
    while live := [b for b, ep in enumerate(episodes) if ep.failed is None and ep.on]:
        actions = {b: episodes[b].action(k) for b in live}
        for b, (out, failed) in pool.step(actions, k).items():
            episodes[b].absorb(out, failed)
        k += 1
    return [ep.rollout() for ep in episodes]


class _Episode:
    """One episode's controller, fed as a robot would feed it."""

    def __init__(
        self,
        env: Any,
        policy: AbstractPolicy,
        programs: Programs,
        seed: int,
        delay: float,
        setting: str,
        obs: Mapping[str, Any],
    ):
        self.seed, self.delay, self.setting, self.obs = seed, delay, setting, obs
        self.dt = env.config.control_dt
        self.ctrl = Controller(
            policy,
            control_dt=self.dt,
            image_period=env.config.T,
            drop_mode="continue",
            programs=programs,
        )
        self.for_env = env.action_spec.for_env
        self.hold = np.zeros(env.action_spec.dim, np.float32)
        self.in_flight: collections.deque[tuple[float, float, np.ndarray]] = (
            collections.deque()
        )
        self.rewards: list[float] = []
        self.failed: str | None = None
        self.on = True  # neither terminated nor truncated
        self.seen = False  # whether any image has arrived

    def action(self, k: int) -> np.ndarray:
        obs, ctrl, t = self.obs, self.ctrl, k * self.dt
        for ts, x in zip(obs["x_t"], obs["x"], strict=True):
            ctrl.sensor(float(ts), x)
        if obs["image_new"]:
            taken = float(obs["image_t"][0])
            self.in_flight.append((taken + self.delay, taken, obs["image"]))
        while self.in_flight and self.in_flight[0][0] <= t + ctrl.eps:
            arrived, taken, pixels = self.in_flight.popleft()
            ctrl.image(taken if self.setting == "stamped" else arrived, pixels)
            self.seen = True
        return self.for_env(ctrl.action(t) if self.seen else self.hold)

    def absorb(self, out: Any, failed: str | None) -> None:
        self.failed = failed
        if out is not None:
            self.obs, r, term, trunc, _ = out
            self.rewards.append(r)
            self.on = not (term or trunc)

    def rollout(self) -> Rollout:
        r = self.rewards
        return Rollout(
            self.seed,
            float(np.sum(r)),
            float(np.max(r)) if r else 0.0,
            len(r),
            failed=self.failed,
        )


def evaluate_delayed(
    path: str | Path,
    env: str,
    env_config: Mapping[str, Any],
    seeds: list[int],
    delay: float,
    setting: str,
    workers: int | None = None,
) -> list[list[Rollout]]:
    """Each member of the ensemble at `path` rolled out on `seeds` in `env`, every
    image `delay` seconds late (`delayed_rollouts`), the environments stepped in
    `workers` processes (None: `env_pool.default_workers`)."""
    ensemble, header = load_policy(path)
    make_env = functools.partial(make, env, **env_config)
    with EnvPool(make_env, len(seeds), workers) as pool:
        return [
            delayed_rollouts(
                make_env, member(ensemble, i), seeds, delay, setting=setting, pool=pool
            )
            for i in range(header["ensemble"])
        ]
