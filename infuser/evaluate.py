"""Closed-loop rollouts of a policy through the online controller.

An environment here follows the multi-rate observation contract: `obs["x"]` and
`obs["x_t"]` hold the high-rate samples since the previous step with their
timestamps, and `obs["image"]` is delivered when `obs["image_new"]` is set, stamped
`obs["image_t"]`. The controller sees exactly what a real loop would.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Callable
from typing import Any

import numpy as np

from .controller import Controller


@dataclasses.dataclass(frozen=True)
class Rollout:
    seed: int
    reward_sum: float
    reward_max: float
    steps: int

    def to_json(self) -> dict[str, Any]:
        return dataclasses.asdict(self)


def _feed(ctrl: Controller, obs: dict[str, Any]) -> None:
    for t, x in zip(obs["x_t"], obs["x"], strict=True):
        ctrl.sensor(float(t), x)
    if obs["image_new"]:
        ctrl.image(float(obs["image_t"][0]), obs["image"])


def rollout(
    env: Any,
    act: Callable[[dict[str, Any], dict[str, Any]], np.ndarray],
    *,
    seed: int,
    on_reset: Callable[[], None] | None = None,
    observe: Callable[[dict[str, Any]], None] | None = None,
) -> Rollout:
    """Run one episode; `act(obs, info)` gives the action."""
    obs, info = env.reset(seed=seed)
    if on_reset is not None:
        on_reset()
    if observe is not None:
        observe(obs)
    rewards = []
    while True:
        obs, r, terminated, truncated, info = env.step(act(obs, info))
        rewards.append(r)
        if observe is not None and not (terminated or truncated):
            observe(obs)
        if terminated or truncated:
            break
    return Rollout(seed, float(np.sum(rewards)), float(np.max(rewards)), len(rewards))


def policy_rollouts(env: Any, ctrl: Controller, seeds: list[int]) -> list[Rollout]:
    def act(obs, info):
        return ctrl.action(env.time)

    return [
        rollout(env, act, seed=s, on_reset=ctrl.reset, observe=lambda o: _feed(ctrl, o))
        for s in seeds
    ]


def expert_rollouts(env: Any, seeds: list[int]) -> list[Rollout]:
    return [rollout(env, lambda obs, info: env.expert(info), seed=s) for s in seeds]


def summarise(rollouts: list[Rollout]) -> dict[str, float]:
    rs = np.asarray([r.reward_sum for r in rollouts])
    rm = np.asarray([r.reward_max for r in rollouts])
    return {
        "rollouts": len(rollouts),
        "r_sum_mean": float(rs.mean()),
        "r_sum_std": float(rs.std()),
        "r_max_mean": float(rm.mean()),
        "r_max_std": float(rm.std()),
    }
