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

import collections
import dataclasses
import functools
from collections.abc import Callable, Mapping, Sequence
from pathlib import Path
from typing import Any

import numpy as np

from infuser.core.policies import AbstractPolicy
from infuser.learn.ensemble import load_policy, member
from infuser.sim.env_pool import EnvPool, default_workers
from infuser.sim.envs import make
from infuser.sim.lockstep import Lockstep


@dataclasses.dataclass(frozen=True)
class Rollout:
    seed: int
    reward_sum: float
    reward_max: float
    steps: int
    failed: str | None = None  # why the environment ended the rollout early

    def to_json(self) -> dict[str, Any]:
        return dataclasses.asdict(self)


Frames = list[list[dict[str, Any]]]


def policy_rollouts(
    make_env: Callable[[], Any],
    policy: AbstractPolicy,
    seeds: list[int],
    *,
    drop_mode: str = "stale",
    record: int = 0,
    forget_memory: bool = False,
    workers: int | None = 0,
) -> tuple[list[Rollout], Frames]:
    """Roll out `policy` in len(seeds) environments in lockstep (see `Lockstep`
    for `drop_mode` and `forget_memory`), stepped in `workers` processes (0:
    here; see `EnvPool`). Returns the rollouts and, for the first `record` of
    them, per-step frames (with the memory the step's interval started from)."""
    with EnvPool(make_env, len(seeds), workers) as pool:
        [out] = _run_lanes(
            make_env(), pool, [policy], seeds, drop_mode, record, forget_memory
        )
    return out


class _Lane:
    """One policy's rollouts on its own B environments of a pool (indices from
    `first`), one control step in flight at a time."""

    def __init__(self, index: int, policy: AbstractPolicy, first: int, record: int):
        self.index, self.policy, self.first, self.record = index, policy, first, record
        self.ctl: Lockstep | None = None

    def start(self, spec: Any, obs: dict[int, Any], opts: dict[str, Any]) -> None:
        B = len(obs)
        self.obs = [obs[self.first + b] for b in range(B)]
        self.ctl = Lockstep(self.policy, spec, self.obs, **opts)
        self.alive = np.ones(B, bool)
        self.failed: list[str | None] = [None] * B
        self.rewards: list[list[float]] = [[] for _ in range(B)]
        self.frames: Frames = [[] for _ in range(min(self.record, B))]
        self.k = 0

    def actions(self) -> dict[int, np.ndarray]:
        assert self.ctl is not None
        new = [bool(o["image_new"]) for o in self.obs]
        act = self.ctl.act(self.obs)
        live = [int(b) for b in np.flatnonzero(self.alive)]
        for b in live:
            if b >= len(self.frames):
                break
            o = self.obs[b]
            self.frames[b].append(
                {
                    **{key: o[key] for key in ("image", "x", "x_t")},
                    "image_new": new[b],
                    "action": act[b],
                    "memory": np.asarray(self.ctl.carry.memory[b]),
                }
            )
        return {self.first + b: act[b] for b in live}

    def absorb(self, results: dict[int, Any]) -> None:
        for i, (out, why) in results.items():
            b = i - self.first
            self.failed[b] = why
            if out is not None:
                self.obs[b], r, term, trunc, _ = out
                self.rewards[b].append(r)
                self.alive[b] = not (term or trunc)
            else:
                self.alive[b] = False
            if not self.alive[b]:
                # Its last observation stays in the batch, its outputs never read
                # again; an image it brought would have every later step embed
                # the batch's images.
                self.obs[b] = {**self.obs[b], "image_new": False}
        self.k += 1

    def result(self, seeds: list[int]) -> tuple[list[Rollout], Frames]:
        rolls = [
            Rollout(s, float(np.sum(r)), float(np.max(r)) if r else 0.0, len(r), f)
            for s, r, f in zip(seeds, self.rewards, self.failed, strict=True)
        ]
        return rolls, self.frames


def _run_lanes(
    spec: Any,
    pool: EnvPool,
    policies: Sequence[AbstractPolicy],
    seeds: list[int],
    drop_mode: str,
    record: int,
    forget_memory: bool = False,
) -> list[tuple[list[Rollout], Frames]]:
    """Each policy's rollouts on `seeds`, pool.n // len(seeds) of them at a time
    (lanes), each lane's control step in flight while another lane's policy
    computes its actions. Every policy meets the same episodes and makes the
    same calls it would alone. `spec`, never reset or stepped, gives Lockstep
    the environments' specs; the first policy records `record` rollouts."""
    B, opts = len(seeds), {"drop_mode": drop_mode, "forget_memory": forget_memory}
    if not B:
        return [([], []) for _ in policies]
    todo = collections.deque(enumerate(policies))
    out: list[Any] = [None] * len(policies)
    pending: collections.deque[_Lane] = collections.deque()

    def begin(first: int) -> None:
        i, policy = todo.popleft()
        pending.append(_Lane(i, policy, first, record if i == 0 else 0))
        pool.submit_reset({first + b: s for b, s in enumerate(seeds)})

    for slot in range(min(pool.n // B, len(policies))):
        begin(slot * B)
    while pending:
        lane = pending.popleft()
        got = pool.collect()
        if lane.ctl is None:
            lane.start(spec, got, opts)
        else:
            lane.absorb(got)
        if lane.alive.any():
            pool.submit_step(lane.actions(), lane.k)
            pending.append(lane)
        else:
            out[lane.index] = lane.result(seeds)
            if todo:
                begin(lane.first)
    return out


def evaluate_checkpoint(
    path: str | Path,
    env: str,
    env_config: Mapping[str, Any],
    seeds: list[int],
    *,
    drop_mode: str = "stale",
    members: Sequence[int] | None = None,
    record: int = 0,
    workers: int | None = None,
) -> list[tuple[list[Rollout], Frames]]:
    """The one way a checkpoint is evaluated: each member (all by default) of the
    ensemble at `path` rolled out on `seeds` in `env` built from `env_config` (its
    `T` is the image period, its `p_drop` the drops), stepped in `workers`
    processes (0: here; None: `env_pool.default_workers`). Every member meets
    the same episodes. The first member evaluated records `record` rollouts'
    frames. With workers, two members run at once, one's environments stepping
    while the other's policy acts."""
    ensemble, header = load_policy(path)
    make_env = functools.partial(make, env, **env_config)
    # Never reset or stepped: the environments' specs for Lockstep, and the
    # stream's width, refused here by name rather than as a broadcasting error.
    spec = make(env, **{**env_config, "render": False})
    width = spec.observation_space["x"].shape
    if width[-1] != header["policy"]["sensor_dim"]:
        raise ValueError(
            f"{env} as configured ({dict(env_config)}) streams {width[-1]} channels "
            f"a sample, but {path}'s policy reads {header['policy']['sensor_dim']}: "
            "run it in the environment its data came from."
        )
    chosen = range(header["ensemble"]) if members is None else members
    policies = [member(ensemble, i) for i in chosen]
    if workers is None:
        workers = default_workers(len(seeds))
    lanes = min(2, len(policies)) if workers else 1
    with EnvPool(make_env, lanes * len(seeds), workers) as pool:
        return _run_lanes(spec, pool, policies, seeds, drop_mode, record)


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
