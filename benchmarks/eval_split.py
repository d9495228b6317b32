"""Where the time of a grid's final evaluation goes: physics, rendering, the
policy and the host.

`python -m benchmarks.eval_split [--rollouts 100] [--checkpoint C]`

Runs the evaluation a BiC grid cell ends with (each seed of the ensemble over
`--rollouts` held-out episodes, in lockstep batches, `infuser eval --grid-seeds`)
on the committed `bic-best` InFuser T0 checkpoint, and times each environment's
physics (`_advance`) and rendering (`_draw`) where they run. The rest of each
environment step and reset (observation assembly, reward) is "env host"; what is left of
the wall time is the batched policy call and the loop around it ("policy and
host"). Prints seconds and shares, and control steps per second.
"""

from __future__ import annotations

import argparse
import collections
import dataclasses
import os
import time
from pathlib import Path
from typing import Any

os.environ.setdefault("MUJOCO_GL", "egl")

from infuser.experiment.provenance import checkpoint_env  # noqa: E402
from infuser.learn.ensemble import load_policy, member  # noqa: E402
from infuser.sim import envs  # noqa: E402
from infuser.sim import seeds as seed_ranges  # noqa: E402
from infuser.sim.env_pool import EnvPool  # noqa: E402
from infuser.sim.evaluate import evaluate_checkpoint, policy_rollouts  # noqa: E402
from infuser.sim.lockstep import Lockstep  # noqa: E402

ROOT = Path(__file__).resolve().parent.parent
CKPT = (
    ROOT
    / "results/experiments/checkpoints/bic-cpu-converged-b64/throttled/infuser/T2"
    / "checkpoint.ckpt"
)


def _timed_method(owner: Any, name: str, part: str, spent: dict[str, float]) -> None:
    """`owner.name` (an object's or a class's) timed into `spent[part]`."""
    inner = getattr(owner, name)

    def timed(*a: Any, **kw: Any) -> Any:
        start = time.perf_counter()
        try:
            return inner(*a, **kw)
        finally:
            spent[part] += time.perf_counter() - start

    setattr(owner, name, timed)


def _timed(env: Any, spent: dict[str, float]) -> Any:
    """`env` with its physics, rendering and whole step timed into `spent`."""
    parts = (
        ("_advance", "physics"),
        ("_draw", "render"),
        ("step", "env"),
        ("reset", "env"),
    )
    for name, part in parts:
        _timed_method(env, name, part, spent)
    return env


def _in_workers(a: Any, env_name: str, cfg: Any, header: dict) -> None:
    spent: dict[str, float] = collections.defaultdict(float)
    seeds = seed_ranges.seeds(seed_ranges.GRID_EVAL, a.rollouts)
    config = dataclasses.asdict(cfg)
    evaluate_checkpoint(a.checkpoint, env_name, config, seeds, members=[0], workers=0)
    _timed_method(Lockstep, "act", "policy (Lockstep.act)", spent)
    _timed_method(EnvPool, "collect", f"envs ({a.workers} workers)", spent)
    start = time.perf_counter()
    per_member = evaluate_checkpoint(
        a.checkpoint, env_name, config, seeds, workers=a.workers
    )
    wall = time.perf_counter() - start
    steps = sum(r.steps for rolls, _ in per_member for r in rolls)
    print(
        f"{env_name}, T = {cfg.T}, {header['ensemble']} seeds x {a.rollouts} "
        f"rollouts, {a.workers} workers: {wall:.1f} s, {steps} control steps "
        f"({steps / wall:.0f}/s)"
    )
    spent["the rest"] = wall - sum(spent.values())
    for name, s in spent.items():
        print(f"  {name:24s} {s:7.1f} s  {100 * s / wall:5.1f}%")


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--rollouts", type=int, default=100, help="per seed")
    ap.add_argument("--checkpoint", default=str(CKPT))
    ap.add_argument("--workers", type=int, default=0)
    a = ap.parse_args()
    ensemble, header = load_policy(a.checkpoint)
    env_name, cfg = checkpoint_env(a.checkpoint, header)
    cfg = dataclasses.replace(cfg, image_size=header["policy"]["image_shape"][0])
    if a.workers:
        return _in_workers(a, env_name, cfg, header)
    spent: dict[str, float] = collections.defaultdict(float)

    def make_env() -> Any:
        return _timed(envs.make(env_name, **dataclasses.asdict(cfg)), spent)

    seeds = seed_ranges.seeds(seed_ranges.GRID_EVAL, a.rollouts)
    # Compiled before the clock starts (for the batch it runs), as a grid's
    # evaluation finds it.
    policy_rollouts(make_env, member(ensemble, 0), seeds)
    spent.clear()
    start = time.perf_counter()
    steps = 0
    for i in range(header["ensemble"]):
        rolls, _ = policy_rollouts(make_env, member(ensemble, i), seeds)
        steps += sum(r.steps for r in rolls)
    wall = time.perf_counter() - start
    parts = {
        "physics": spent["physics"],
        "render": spent["render"],
        "env host": spent["env"] - spent["physics"] - spent["render"],
        "policy and host": wall - spent["env"],
    }
    print(
        f"{env_name}, T = {cfg.T}, {header['ensemble']} seeds x {a.rollouts} "
        f"rollouts: {wall:.1f} s, {steps} control steps ({steps / wall:.0f}/s)"
    )
    for name, s in parts.items():
        print(f"  {name:16s} {s:7.1f} s  {100 * s / wall:5.1f}%")


if __name__ == "__main__":
    main()
