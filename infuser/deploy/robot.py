"""`infuser robot`: a simulated robot driven through `infuser serve`, in its own
process, the way a real control loop would drive it.

Each control step the loop sends the high-rate samples, the image when one was
taken (stamped when it was taken), and asks for the action at the step's time,
through the client alone. In lock-step mode it waits for each action, images
included (`sync`): the actions are then the evaluator's. In real time it sends
each sample at its own time on the wall clock, never waits for an image, and
counts an action that comes after the next control tick as a deadline miss.
It records each episode as `infuser eval` does (rewards, success, frames for a
GIF), with every action's round trip and the image it used.
"""

from __future__ import annotations

import dataclasses
import time
from collections.abc import Callable
from typing import Any

import numpy as np

from infuser.client import PolicyClient
from infuser.sim.env_pool import guarded_step
from infuser.sim.evaluate import Rollout


@dataclasses.dataclass
class Episode:
    rollout: Rollout
    actions: list[np.ndarray]
    latency_s: list[float]
    image_t: list[float | None]
    misses: int
    safe: int
    frames: list[dict[str, Any]]


def run_episode(
    client: PolicyClient,
    make_env: Callable[[], Any],
    seed: int,
    *,
    realtime: bool = False,
    record: bool = False,
) -> Episode:
    env = make_env()
    obs, _ = env.reset(seed=seed)
    client.reset()
    dt = env.config.control_dt
    spec = env.action_spec
    rewards: list[float] = []
    actions: list[np.ndarray] = []
    latency: list[float] = []
    used: list[float | None] = []
    frames: list[dict[str, Any]] = []
    misses = safe = 0
    failed = None
    start = time.perf_counter()
    k = 0
    while True:
        t = k * dt
        if realtime:
            for ts, x in zip(obs["x_t"], obs["x"], strict=True):
                _sleep_until(start + float(ts))
                client.sensor(float(ts), x)
            _sleep_until(start + t)
        else:
            client.sensor(np.asarray(obs["x_t"]), obs["x"])
        if obs["image_new"]:
            client.image(float(obs["image_t"][0]), obs["image"])
        a = client.action(t, sync=not realtime)
        if realtime and time.perf_counter() > start + t + dt:
            misses += 1
        safe += a.safe
        actions.append(a.u)
        latency.append(a.latency_s)
        used.append(a.image_t)
        if record:
            frames.append(
                {
                    "image": obs["image"],
                    "image_new": bool(obs["image_new"]),
                    "x": obs["x"],
                    "x_t": obs["x_t"],
                    "action": a.u,
                }
            )
        out, failed = guarded_step(env, spec.for_env(a.u), k)
        if out is None:
            break
        obs, r, term, trunc, _ = out
        rewards.append(r)
        k += 1
        if term or trunc:
            break
    roll = Rollout(
        seed,
        float(np.sum(rewards)),
        float(np.max(rewards)) if rewards else 0.0,
        len(rewards),
        failed=failed,
    )
    return Episode(roll, actions, latency, used, misses, safe, frames)


def _sleep_until(deadline: float) -> None:
    left = deadline - time.perf_counter()
    if left > 0:
        time.sleep(left)
