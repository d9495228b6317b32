"""Where the wall time of a real `train()` run goes, step by step.

`python -m benchmarks.train_loop [--env bic] [--preset cpu-long] [--model infuser]
[--steps 300]`

`preset_step` times each part of one training step on its own. This runs the whole
loop instead, with the grid's own configuration for (env, preset) at T0, as
`benchmarks.time_to_loss` trains it, and times each thing the loop does per step
by wrapping it where `train` looks it up:

- train step call: dispatching and (on XLA:CPU, which runs it in the calling
  thread) executing the jitted step;
- wait for the loss: the loss's transfer to the host, which waits for the step
  where execution is asynchronous;
- host batching: gathering the next batch (meant to overlap the step);
- held-out loss, checkpoints: the periodic pauses, spread over every step;
- the rest: schedule, logging and Python around them.

A short run first compiles everything, so the figures are the steady state.
"""

from __future__ import annotations

import argparse
import dataclasses
import importlib
import os
import shutil
import tempfile
import time
from collections import defaultdict
from collections.abc import Callable
from pathlib import Path
from typing import Any

os.environ.setdefault("JAX_PLATFORMS", "cpu")
os.environ.setdefault("MUJOCO_GL", "egl")

from infuser.experiment.configs import get_preset
from infuser.experiment.grid import Grid
from infuser.learn.config import TrainConfig

# The training loop's module, whose globals the timed parts replace.
train_module = importlib.import_module("infuser.learn.loop")

_PARTS = {
    "_train_step": "train step call",
    "to_host": "wait for the loss",
    "_held_out_loss": "held-out loss",
    "_save": "checkpoints",
}


def _timed(
    fn: Callable[..., Any], into: list[float], inside: list[int]
) -> Callable[..., Any]:
    """`fn`, adding its time to `into` unless another timed part called it (the
    held-out loss and the checkpoint fetch their values with `to_host` too)."""

    def wrapper(*args: Any, **kwargs: Any) -> Any:
        outer = not inside
        inside.append(1)
        t = time.perf_counter()
        try:
            return fn(*args, **kwargs)
        finally:
            inside.pop()
            if outer:
                into.append(time.perf_counter() - t)

    return wrapper


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--env", default="bic")
    ap.add_argument("--preset", default="cpu-long")
    ap.add_argument("--model", default="infuser")
    ap.add_argument("--seeds", type=int, default=3)
    ap.add_argument("--steps", type=int, default=300)
    ap.add_argument("--eval-every", type=int, default=100)
    ap.add_argument("--root", default="runs/bench/time_to_loss")
    a = ap.parse_args()

    grid = Grid(a.root, a.env, get_preset(a.preset), seeds=a.seeds)
    pc = grid.policy_config(a.model)
    tc = TrainConfig(
        T=grid.proto.Ts[0],
        batch_size=grid.proto.batch_size,
        min_lr=grid.proto.lr_t0,
        constant_lr=grid.proto.constant_lr_t0,
        max_steps=a.steps,
        eval_every=a.eval_every,
        checkpoint_every=a.steps,
        seeds=a.seeds,
    )
    episodes = grid.episodes
    with tempfile.TemporaryDirectory() as tmp:
        warm = dataclasses.replace(tc, max_steps=3, eval_every=3)
        train_module.train(Path(tmp) / "warm", pc, warm, episodes, progress=False)
        shutil.rmtree(Path(tmp) / "warm")

        times: dict[str, list[float]] = defaultdict(list)
        originals = {name: getattr(train_module, name) for name in _PARTS}
        original_batch = train_module._Feed.batch
        inside: list[int] = []
        for name in _PARTS:
            setattr(train_module, name, _timed(originals[name], times[name], inside))
        train_module._Feed.batch = _timed(original_batch, times["batch"], inside)
        try:
            t0 = time.perf_counter()
            train_module.train(Path(tmp) / "run", pc, tc, episodes, progress=False)
            wall = time.perf_counter() - t0
        finally:
            for name, fn in originals.items():
                setattr(train_module, name, fn)
            train_module._Feed.batch = original_batch

    n = a.steps
    per_step = {label: sum(times[name]) / n * 1e3 for name, label in _PARTS.items()}
    per_step["host batching"] = sum(times["batch"]) / n * 1e3
    total = wall / n * 1e3
    print(
        f"{a.env}, preset {a.preset}: {a.model} T0 = {tc.T}, {a.seeds} seeds, batch "
        f"{tc.batch_size}, {len(episodes)} episodes; {n} steps in {wall:.1f} s "
        f"({n / wall:.2f} steps/s, {total:.1f} ms/step, set-up and the final "
        "checkpoint included)"
    )
    for label in ("train step call", "wait for the loss", "host batching"):
        print(f"  {label:18s} {per_step[label]:7.1f} ms/step")
    print(
        f"  {'held-out loss':18s} {per_step['held-out loss']:7.1f} ms/step "
        f"(one per {a.eval_every} steps)"
    )
    print(f"  {'checkpoints':18s} {per_step['checkpoints']:7.1f} ms/step")
    print(f"  {'the rest':18s} {total - sum(per_step.values()):7.1f} ms/step")


if __name__ == "__main__":
    main()
