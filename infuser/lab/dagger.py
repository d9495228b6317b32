"""DAgger (Ross, Gordon and Bagnell, 2011): the states a trained policy visits,
labelled by the expert.

Behaviour cloning learns the expert's actions on the expert's own states. A
policy's small errors take it where no demonstration went, and there it has
learnt nothing (DART's noise only reaches states near the expert's path). Here
the trained policy drives the environment, exactly as in evaluation, and at each
control step the privileged expert's action at the state reached is recorded as
the label: the data show the way back from the policy's own mistakes. With
`beta` > 0 the expert's action is executed instead at that share of steps.

The episodes go into the policy's own dataset, after its expert episodes, so
training on the store trains on the aggregate, as DAgger does.
"""

from __future__ import annotations

import time
from pathlib import Path
from typing import Any

import numpy as np

from infuser.core.policies import AbstractPolicy
from infuser.core.streams import Episode
from infuser.learn.ensemble import load_policy, member
from infuser.sim import envs
from infuser.sim.data import dataset
from infuser.sim.data.collect import EpisodeRecorder, episode_seed
from infuser.sim.env_pool import guarded_step
from infuser.sim.experts import make_expert
from infuser.sim.lockstep import Lockstep

Recorded = tuple[Episode, np.ndarray, dict[str, np.ndarray]]


def dagger_episodes(
    env_name: str,
    env_config: dict[str, Any],
    policy: AbstractPolicy,
    seeds: list[int],
    *,
    beta: float = 0.0,
    expert: str | None = None,
) -> list[Recorded | str]:
    """`policy` rolled out in len(seeds) environments in lockstep, each step
    labelled with the expert's action; per seed, the recorded episode, or why the
    environment ended it early (an unstable simulation: nothing is kept of it)."""
    if not 0.0 <= beta <= 1.0:
        raise ValueError(f"beta must be in [0, 1], got {beta}.")
    envs_ = [envs.make(env_name, **env_config) for _ in seeds]
    experts = [make_expert(expert or env_name, e) for e in envs_]
    started = [e.reset(seed=s) for e, s in zip(envs_, seeds, strict=True)]
    obs = [o for o, _ in started]
    infos = [i for _, i in started]
    recs = [EpisodeRecorder(o, i) for o, i in started]
    ctl = Lockstep(policy, envs_[0], obs)
    spec = envs_[0].action_spec
    coin = np.random.default_rng([seeds[0], len(seeds), 11])
    alive = np.ones(len(seeds), bool)
    failed: list[str | None] = [None] * len(seeds)
    k = 0
    while alive.any():
        act = ctl.act(obs)
        take_expert = coin.random(len(seeds)) < beta
        for b in np.flatnonzero(alive):
            env = envs_[b]
            label = np.asarray(experts[b](infos[b]), np.float32)
            recs[b].label(env.time, spec.stored(label))
            a = label if take_expert[b] else act[b]
            out, failed[b] = guarded_step(env, a, k)
            if out is not None:
                o, r, term, trunc, info = out
                obs[b], infos[b] = o, info
                recs[b].observe(o, r, info, last=term or trunc)
                alive[b] = not (term or trunc)
            else:
                alive[b] = False
        k += 1
    dt = envs_[0].config.control_dt
    return [
        f if f is not None else rec.episode(dt)
        for rec, f in zip(recs, failed, strict=True)
    ]


def collect_dagger(
    data: str | Path,
    checkpoint: str | Path,
    count: int,
    *,
    source: str,
    beta: float = 0.0,
    batch: int = 50,
) -> dict[str, Any]:
    """Add a round of `count` DAgger episodes to the expert dataset at `data`,
    driven by the checkpoint's ensemble (member i % size rolls out episode i):
    after its expert episodes, or after its last round (DAgger's next iteration,
    driven by a policy trained on the store so far). Resumable: a re-run from the
    same `source` collects only that round's indices still missing, and a larger
    `count` extends the last round. `source` names the checkpoint in the
    dataset's record (no path: the store must read the same on any machine); a
    round from that source at another beta is refused.

    The environment is built from the dataset's own config, so the new episodes
    are shaped like the old; an unstable simulation's episode is not kept and its
    index is recorded as failed, so a re-run does not retry it."""
    if count < 1 or batch < 1:
        raise ValueError(f"count and batch must be at least 1, got {count}, {batch}.")
    meta = dataset.metadata(data)
    have = dataset.complete_indices(data)
    rounds = dataset.dagger_record(data)
    at = next((k for k, r in enumerate(rounds) if r["source"] == source), None)
    if at is None:
        if rounds:
            first = int(rounds[-1]["first"]) + int(rounds[-1]["count"])
        elif have:
            first = max(have) + 1
        else:
            raise dataset.DatasetError(
                f"{data} has no expert episodes: DAgger adds to an expert dataset."
            )
        at = len(rounds)
        rounds.append(
            {"source": source, "beta": beta, "first": first, "count": 0, "failed": []}
        )
    rnd = rounds[at]
    if rnd["beta"] != beta:
        raise dataset.DatasetError(
            f"{data} already holds DAgger episodes from source {source!r} at beta "
            f"{rnd['beta']}; asked for beta {beta}. Use another source name or "
            "dataset."
        )
    if count > rnd["count"]:
        if at < len(rounds) - 1:
            raise dataset.DatasetError(
                f"{data}: the DAgger round from {source!r} holds {rnd['count']} "
                f"episodes and the round from {rounds[at + 1]['source']!r} follows "
                f"it; it cannot take {count}."
            )
        rnd["count"] = count
        # Before any episode: one written first would pass for an expert
        # episode on a re-run, and the DAgger ones would begin after it.
        dataset.write_dagger_record(data, rounds)
    first = int(rnd["first"])
    skip = set(have) | set(rnd["failed"])
    todo = [i for i in range(first, first + count) if i not in skip]
    size = 0
    if todo:  # a grid re-checks every round on each start: a finished one loads none
        ensemble, header = load_policy(checkpoint)
        size = int(header["ensemble"])
    env_name, env_config = meta["env"], meta["env_config"]
    expert = meta.get("expert")
    t0 = time.perf_counter()
    steps, new, failed = 0, 0, rnd["failed"]
    for m in range(size):
        mine = [i for i in todo if i % size == m]
        policy = member(ensemble, m)
        for start in range(0, len(mine), batch):
            part = mine[start : start + batch]
            seeds = [episode_seed(int(meta["seed"]), i) for i in part]
            got = dagger_episodes(
                env_name, env_config, policy, seeds, beta=beta, expert=expert
            )
            before = len(failed)
            for i, s, out in zip(part, seeds, got, strict=True):
                if isinstance(out, str):
                    failed.append(i)
                    continue
                ep, rewards, priv = out
                dataset.write_episode(
                    data,
                    i,
                    ep,
                    rewards=rewards,
                    privileged=priv,
                    attrs={"seed": s, "dagger": {"member": m, "beta": beta}},
                )
                steps += ep.num_steps
                new += 1
            # The record changes only when a rollout fails.
            if len(failed) > before:
                dataset.write_dagger_record(data, rounds)
    seconds = time.perf_counter() - t0
    return {
        "new_episodes": new,
        "failed": len(failed),
        "first": first,
        "round": at,
        "seconds": seconds,
        "steps_per_s": steps / seconds if seconds > 0 else 0.0,
    }
