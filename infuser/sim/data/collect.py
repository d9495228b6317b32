"""Run an expert in a multi-rate environment and record every stream.

Episode i of a collection is seeded from (seed, i) alone, so a collection is
deterministic, and an interrupted one resumes by collecting the indices missing from
the store. Workers are separate processes (spawned, so each owns its MuJoCo and GL
state) that each write their own episodes atomically.
"""

from __future__ import annotations

import dataclasses
import multiprocessing as mp
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np
from rich.progress import Progress

from infuser.core.streams import Episode, Stream
from infuser.sim import envs
from infuser.sim.data import dataset
from infuser.sim.experts import check_expert_for, make_expert


def episode_seed(seed: int, index: int) -> int:
    return int(np.random.SeedSequence([seed, index]).generate_state(1)[0])


def _flatten_privileged(rows: list[dict[str, Any]]) -> dict[str, np.ndarray]:
    keys = rows[0].keys()
    return {k: np.stack([np.asarray(r[k], np.float64) for r in rows]) for k in keys}


class EpisodeRecorder:
    """One episode's streams as the environment delivers them, in the store's
    layout: each image, every high-rate sample, the label of each control step,
    and the reward and privileged state after each step."""

    def __init__(self, obs: dict[str, Any], info: dict[str, Any]):
        self.img_t, self.imgs = [float(obs["image_t"][0])], [obs["image"]]
        self.x_t, self.xs = [obs["x_t"][-1:]], [obs["x"][-1:]]
        self.u_t: list[float] = []
        self.us: list[np.ndarray] = []
        self.rewards: list[float] = []
        self.priv = [info["privileged"]]

    def label(self, t: float, action: np.ndarray) -> None:
        """The action recorded for the control step that starts at `t` (the
        expert's, whatever the environment then executes)."""
        self.u_t.append(t)
        self.us.append(action)

    def observe(
        self, obs: dict[str, Any], reward: float, info: dict[str, Any], last: bool
    ) -> None:
        """What a step returned; `last`: it ended the episode (an image it
        delivers then begins no interval, so it is not kept)."""
        self.rewards.append(reward)
        self.priv.append(info["privileged"])
        self.x_t.append(obs["x_t"])
        self.xs.append(obs["x"])
        if not last and obs["image_new"]:
            self.img_t.append(float(obs["image_t"][0]))
            self.imgs.append(obs["image"])

    def episode(
        self, control_dt: float
    ) -> tuple[Episode, np.ndarray, dict[str, np.ndarray]]:
        privileged = _flatten_privileged(self.priv)
        episode = Episode(
            images=Stream(np.asarray(self.img_t), np.stack(self.imgs), "image"),
            sensors={
                "x": Stream(np.concatenate(self.x_t), np.concatenate(self.xs), "x")
            },
            actions=Stream(np.asarray(self.u_t), np.stack(self.us), "action"),
            control_dt=control_dt,
            privileged=privileged,
        )
        return episode, np.asarray(self.rewards, np.float32), privileged


def expert_episode(
    env: Any,
    expert: Callable[[dict[str, Any]], np.ndarray],
    seed: int,
    *,
    dart: float = 0.0,
) -> tuple[Episode, np.ndarray, dict[str, np.ndarray]]:
    """One expert episode as streams, with rewards and privileged state per step
    (K + 1 rows: at reset and after each step).

    `dart` > 0 is DART (Laskey et al., 2017): the environment executes the expert's
    continuous action plus Gaussian noise of that standard deviation, while the
    stream records the expert's clean action, so the data holds states just off
    the expert's path, each labelled with the way back."""
    obs, info = env.reset(seed=seed)
    noise = np.random.default_rng([seed, 7])
    cont = env.action_spec.continuous
    rec = EpisodeRecorder(obs, info)
    while True:
        a = np.asarray(expert(info), np.float32)
        rec.label(env.time, env.action_spec.stored(a))
        if dart:
            a = a.copy()
            a[:cont] = np.clip(a[:cont] + noise.normal(0, dart, cont), -1.0, 1.0)
        obs, r, terminated, truncated, info = env.step(a)
        rec.observe(obs, r, info, last=terminated or truncated)
        if terminated or truncated:
            break
    return rec.episode(env.config.control_dt)


def collect_episodes(
    name: str, config: Any, count: int, *, seed: int = 0
) -> list[Episode]:
    """In-memory collection (small sets, tests and the synthetic task)."""
    env = envs.make(name, **dataclasses.asdict(config))
    expert = make_expert(name, env)
    return [expert_episode(env, expert, episode_seed(seed, i))[0] for i in range(count)]


_worker: dict[str, Any] = {}


def _init_worker(name: str, config: dict[str, Any], dart: float, expert: str) -> None:
    env = envs.make(name, **config)
    _worker.update(env=env, expert=make_expert(expert, env), name=name, dart=dart)


def _collect_one(args: tuple[str, int, int]) -> dict[str, Any]:
    out, index, seed = args
    env, expert = _worker["env"], _worker["expert"]
    s = episode_seed(seed, index)
    ep, rewards, priv = expert_episode(env, expert, s, dart=_worker["dart"])
    dataset.write_episode(
        out, index, ep, rewards=rewards, privileged=priv, attrs={"seed": s}
    )
    return {
        "index": index,
        "steps": ep.num_steps,
        "return": float(rewards.sum()),
        "success": bool(rewards.max() > envs.success_threshold(_worker["name"])),
    }


def collect_to_store(
    name: str,
    config: Any,
    count: int,
    out: str | Path,
    *,
    seed: int = 0,
    workers: int = 2,
    progress: bool = True,
    dart: float = 0.0,
    expert: str | None = None,
) -> dict[str, Any]:
    """Collect episodes 0..count-1 into the dataset at `out`, skipping those already
    complete; returns counts and throughput. `dart`: see `expert_episode`;
    `expert`: a named expert for the env (`vbic-blind`) instead of its own."""
    cfg = dataclasses.asdict(config)
    spec = dataclasses.asdict(envs.action_spec(name))
    meta = {"env": name, "env_config": cfg, "seed": seed, "action": spec}
    # Each only when used, so stores collected before the option still open.
    if dart:
        meta["dart"] = dart
    if expert is not None and expert != name:
        check_expert_for(expert, name)
        meta["expert"] = expert
    dataset.create_or_open(
        out, meta, config_defaults=dataclasses.asdict(type(config)())
    )
    dagger = dataset.dagger_record(out)
    if dagger and count > dagger[0]["first"]:
        raise dataset.DatasetError(
            f"{out} holds DAgger episodes from index {dagger[0]['first']}, where its "
            f"expert episodes end; it cannot take {count} expert episodes."
        )
    have = set(dataset.complete_indices(out))
    todo = [(str(out), i, seed) for i in range(count) if i not in have]
    results: list[dict[str, Any]] = []
    t0 = time.perf_counter()
    with Progress(disable=not progress) as bar:
        task = bar.add_task(f"collect {name}", total=count, completed=len(have))
        if todo:
            ctx = mp.get_context("spawn")
            init = (name, cfg, dart, meta.get("expert", name))
            with ctx.Pool(workers, _init_worker, init) as pool:
                for r in pool.imap_unordered(_collect_one, todo):
                    results.append(r)
                    bar.advance(task)
    seconds = time.perf_counter() - t0
    steps = sum(r["steps"] for r in results)
    return {
        "new_episodes": len(results),
        "skipped": len(have),
        "seconds": seconds,
        "steps_per_s": steps / seconds if seconds > 0 else 0.0,
        "success": float(np.mean([r["success"] for r in results])) if results else None,
    }
