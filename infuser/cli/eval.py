"""`infuser eval`: closed-loop rollouts of a checkpoint."""

from __future__ import annotations

import dataclasses
import time
from pathlib import Path
from typing import Any

from infuser.cli.common import add_checkpoint, checkpoint_env, console, eval_seeds
from infuser.core.config import DROP_MODES
from infuser.learn.atomic import write_json_atomic
from infuser.learn.checkpoint import CheckpointError
from infuser.learn.ensemble import load_policy
from infuser.sim import envs
from infuser.sim.evaluate import (
    evaluate_checkpoint,
    expert_rollouts,
    summarise,
)
from infuser.sim.experts import make_expert


def cmd_eval(args) -> dict[str, Any]:
    try:
        _, header = load_policy(args.checkpoint)
    except CheckpointError as e:
        raise SystemExit(str(e)) from None
    env, env_cfg = checkpoint_env(args, header, p_drop=args.p_drop)

    def make_env():
        # The expert acts on the privileged state: no frames to render.
        return envs.make(env, **{**dataclasses.asdict(env_cfg), "render": False})

    seeds = eval_seeds(args, args.rollouts)
    cut = envs.success_threshold(env)
    result: dict[str, Any] = {
        "env": env,
        "env_config": dataclasses.asdict(env_cfg),
        "T": args.T,
        "p_drop": args.p_drop,
        "drop_mode": args.drop_mode,
        "checkpoint": str(args.checkpoint),
        "members": [],
    }
    out = Path(args.out) if args.out else Path(args.checkpoint).parent
    t = time.perf_counter()
    per_member = evaluate_checkpoint(
        args.checkpoint,
        env,
        dataclasses.asdict(env_cfg),
        seeds,
        drop_mode=args.drop_mode,
        record=args.video,
        workers=args.workers,
    )
    for i, (rolls, frames) in enumerate(per_member):
        stats: dict[str, Any] = dict(summarise(rolls, cut))
        stats["per_rollout"] = [r.to_json() for r in rolls]
        result["members"].append(stats)
        console.print(
            f"member {i}: r_max {stats['r_max_mean']:.3f}  "
            f"r_sum {stats['r_sum_mean']:.3f}  success {stats['success']:.2f}  "
            f"over {len(rolls)} rollouts"
        )
        if frames:
            # Imported here: matplotlib's import is most of a second of every
            # command's start-up.
            from infuser.sim.video import write_video

            channels = envs.make(
                env, **{**dataclasses.asdict(env_cfg), "render": False}
            ).channels()
            path = write_video(
                out / "rollouts.gif", frames, env_cfg.control_dt, channels
            )
            console.print(f"wrote {path}")
    steps = sum(r["steps"] for m in result["members"] for r in m["per_rollout"])
    result["control_steps_per_s"] = steps / (time.perf_counter() - t)
    expert = make_expert(env, make_env())
    ex = summarise(expert_rollouts(make_env, expert, seeds), cut)
    result["expert"] = ex
    console.print(
        f"expert:   r_max {ex['r_max_mean']:.3f}  r_sum {ex['r_sum_mean']:.3f}  "
        f"success {ex['success']:.2f}"
    )
    write_json_atomic(out / "eval.json", result)
    console.print(f"wrote {out / 'eval.json'}")
    return result


def _add_eval(sub: Any) -> None:
    e = sub.add_parser("eval", help="closed-loop rollouts of a checkpoint")
    add_checkpoint(e)
    e.add_argument("--T", type=int, default=2)
    e.add_argument("--p-drop", type=float, default=0.0)
    e.add_argument("--drop-mode", default="stale", choices=DROP_MODES)
    e.add_argument("--rollouts", type=int, default=20)
    e.add_argument("--seed", type=int, default=0)
    e.add_argument(
        "--grid-seeds",
        action="store_true",
        help="the experiment grid's evaluation episodes instead, to check a "
        "grid's figure",
    )
    e.add_argument("--out", default=None)
    e.add_argument(
        "--workers",
        type=int,
        default=None,
        metavar="N",
        help="processes that step the environments (default: one per core, each "
        "with at least 8 rollouts; 0: this process)",
    )
    e.add_argument(
        "--video",
        type=int,
        default=0,
        metavar="K",
        help="write a GIF of the first K rollouts",
    )
    e.set_defaults(func=cmd_eval)


def add_parser(sub: Any) -> None:
    _add_eval(sub)
