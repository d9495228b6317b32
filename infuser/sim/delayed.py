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
from collections.abc import Callable, Mapping
from pathlib import Path
from typing import Any

import numpy as np

from infuser.core.config import DELAY_SETTINGS as SETTINGS
from infuser.core.policies import AbstractPolicy
from infuser.deploy.controller import Controller
from infuser.deploy.programs import Programs
from infuser.learn.ensemble import load_policy, member
from infuser.sim.env_pool import guarded_step
from infuser.sim.envs import make
from infuser.sim.evaluate import Rollout


def delayed_rollouts(
    make_env: Callable[[], Any],
    policy: AbstractPolicy,
    seeds: list[int],
    delay: float,
    *,
    setting: str = "stamped",
) -> list[Rollout]:
    """One rollout per seed, each image delivered `delay` seconds late."""
    if setting not in SETTINGS:
        raise ValueError(f"setting must be one of {SETTINGS}, got {setting!r}.")
    if not (np.isfinite(delay) and delay >= 0):
        raise ValueError(f"delay must be a finite number of seconds >= 0, got {delay}.")
    programs = Programs(policy)  # compiled once for every seed
    return [
        _episode(make_env(), policy, programs, seed, delay, setting) for seed in seeds
    ]


def _episode(
    env: Any,
    policy: AbstractPolicy,
    programs: Programs,
    seed: int,
    delay: float,
    setting: str,
) -> Rollout:
    obs, _ = env.reset(seed=seed)
    dt = env.config.control_dt
    ctrl = Controller(
        policy,
        control_dt=dt,
        image_period=env.config.T,
        drop_mode="continue",
        programs=programs,
    )
    spec = env.action_spec
    hold = np.zeros(spec.dim, np.float32)
    in_flight: collections.deque[tuple[float, float, np.ndarray]] = collections.deque()
    rewards: list[float] = []
    failed = None
    seen = False  # whether any image has arrived
    k = 0
    while True:
        t = k * dt
        for ts, x in zip(obs["x_t"], obs["x"], strict=True):
            ctrl.sensor(float(ts), x)
        if obs["image_new"]:
            taken = float(obs["image_t"][0])
            in_flight.append((taken + delay, taken, obs["image"]))
        while in_flight and in_flight[0][0] <= t + ctrl.eps:
            arrived, taken, pixels = in_flight.popleft()
            ctrl.image(taken if setting == "stamped" else arrived, pixels)
            seen = True
        a = ctrl.action(t) if seen else hold
        out, failed = guarded_step(env, spec.for_env(a), k)
        if out is None:
            break
        obs, r, term, trunc, _ = out
        rewards.append(r)
        k += 1
        if term or trunc:
            break
    return Rollout(
        seed,
        float(np.sum(rewards)),
        float(np.max(rewards)) if rewards else 0.0,
        len(rewards),
        failed=failed,
    )


def evaluate_delayed(
    path: str | Path,
    env: str,
    env_config: Mapping[str, Any],
    seeds: list[int],
    delay: float,
    setting: str,
) -> list[list[Rollout]]:
    """Each member of the ensemble at `path` rolled out on `seeds` in `env`, every
    image `delay` seconds late (`delayed_rollouts`)."""
    ensemble, header = load_policy(path)

    def make_env() -> Any:
        return make(env, **env_config)

    return [
        delayed_rollouts(make_env, member(ensemble, i), seeds, delay, setting=setting)
        for i in range(header["ensemble"])
    ]
