"""`infuser expert`: train, evaluate and draw the privileged experts."""

from __future__ import annotations

import dataclasses
import time
from pathlib import Path
from typing import Any

import numpy as np

from infuser.cli.common import console
from infuser.learn.atomic import write_json_atomic
from infuser.sim import envs
from infuser.sim import seeds as seed_ranges
from infuser.sim.evaluate import (
    expert_rollouts,
    summarise,
)
from infuser.sim.experts import check_expert_for, make_expert


def _load_theta(path: str) -> np.ndarray:
    with np.load(path, allow_pickle=False) as z:
        return np.asarray(z["theta"], np.float64)


def cmd_expert_train(args) -> None:
    from infuser.sim.experts.es import DEFAULT_STAGES, Stage, train_staged
    from infuser.sim.experts.mlp_expert import WEIGHTS_DIR

    stages: tuple[Stage, ...] | None = None
    if args.iterations is not None:
        stages = (
            Stage(
                args.iterations,
                args.sigma,
                args.lr,
                args.population,
                args.episodes,
                args.seed,
                hard=args.hard,
                check_episodes=args.check_episodes,
                extended=args.extended_features,
            ),
        )
    if args.blind:
        if args.env != "vbic":
            raise ValueError(
                "--blind is for vbic, whose expert may see the episode's "
                f"ball mass and string length; got --env {args.env}."
            )
        stages = tuple(
            dataclasses.replace(st, blind=True)
            for st in (stages or DEFAULT_STAGES[args.env])
        )
    expert = train_staged(
        args.env,
        stages,
        out=Path(args.out) if args.out else WEIGHTS_DIR,
        init=_load_theta(args.init) if args.init else None,
        log=console.print,
    )
    console.print(f"saved the {expert.env} expert")


def cmd_expert_frames(args) -> None:
    """The expert's episode at its start, the first step it holds the cloth (or the
    middle step, where nothing is grasped) and its end."""
    from infuser.sim.video import write_frames

    env = envs.make(args.env, T=1, image_size=args.size)
    expert = make_expert(args.env, env)
    obs, info = env.reset(seed=args.seed)
    frames = [("start", obs["image"])]
    rewards: list[float] = []
    middle = None
    while True:
        obs, r, term, trunc, info = env.step(expert(info))
        rewards.append(r)
        k = info["step"]
        held = info["privileged"].get("grasped", 0) > 0
        if middle is None and (held or k == env.config.max_steps // 2):
            middle = (f"{'grasp' if held else 'middle'}, step {k}", obs["image"])
        if term or trunc:
            break
    assert middle is not None
    frames += [middle, (f"end, step {k}, reward {rewards[-1]:.2f}", obs["image"])]
    path = write_frames(args.out, frames)
    console.print(
        f"{args.env} seed {args.seed}: r_max {max(rewards):.3f}, "
        f"r_sum {sum(rewards):.2f}; wrote {path}"
    )


def cmd_expert_eval(args) -> dict[str, Any]:
    cfg = envs.default_config(args.env)

    def make_env():
        return (
            envs.make(args.env, render=False)
            if args.env != "oscillator"
            else (envs.make(args.env))
        )

    name = args.expert or args.env
    check_expert_for(name, args.env)
    expert = make_expert(name, make_env())
    seeds = seed_ranges.seeds(seed_ranges.EXPERT_EVAL, args.episodes)
    t = time.perf_counter()
    rolls = expert_rollouts(make_env, expert, seeds)
    stats = summarise(rolls, envs.success_threshold(args.env))
    steps = sum(r.steps for r in rolls)
    stats["mean_steps"] = steps / len(rolls)
    stats["control_steps_per_s"] = steps / (time.perf_counter() - t)
    console.print(
        f"{name} expert over {len(rolls)} held-out episodes: success "
        f"{stats['success']:.3f}, r_sum {stats['r_sum_mean']:.3f}, r_max "
        f"{stats['r_max_mean']:.3f}, {stats['mean_steps']:.1f} steps/episode "
        f"(max {cfg.max_steps})"
    )
    if args.out:
        write_json_atomic(
            Path(args.out),
            {
                "env": args.env,
                "expert": name,
                "env_config": dataclasses.asdict(cfg),
                **stats,
            },
        )
    return stats


def _add_expert(sub: Any) -> None:
    x = sub.add_parser("expert", help="train or evaluate a privileged expert")
    xs = x.add_subparsers(dest="expert_command", required=True)
    xt = xs.add_parser("train", help="evolution strategy on privileged state")
    xt.add_argument("--env", required=True, choices=("bic", "vbic"))
    xt.add_argument(
        "--iterations",
        type=int,
        default=None,
        help="one stage of this many iterations instead of the shipped "
        "multi-stage schedule",
    )
    xt.add_argument("--population", type=int, default=32)
    xt.add_argument("--episodes", type=int, default=6)
    xt.add_argument("--sigma", type=float, default=0.1)
    xt.add_argument("--lr", type=float, default=0.03)
    xt.add_argument("--init", default=None, help="continue from these weights (.npz)")
    xt.add_argument("--seed", type=int, default=0)
    xt.add_argument(
        "--hard",
        type=int,
        default=0,
        help="extra episodes per iteration replayed from starts the current "
        "weights fail on",
    )
    xt.add_argument("--check-episodes", type=int, default=64)
    xt.add_argument(
        "--extended-features",
        action="store_true",
        help="add string direction, slack and rates (widens --init weights)",
    )
    xt.add_argument(
        "--blind",
        action="store_true",
        help="vbic: an expert without the ball's mass and the string's length, on "
        "what a robot can measure (saved as vbic-blind; narrows --init weights)",
    )
    xt.add_argument("--out", default=None, help="default: the package's weights")
    xt.set_defaults(func=cmd_expert_train)
    xe = xs.add_parser("eval", help="success and r_sum on held-out episodes")
    xe.add_argument("--env", required=True, choices=envs.names())
    xe.add_argument("--episodes", type=int, default=500)
    xe.add_argument(
        "--expert", default=None, help="a named expert (vbic-blind); default: the env's"
    )
    xe.add_argument("--out", default=None, help="write the figures as JSON")
    xe.set_defaults(func=cmd_expert_eval)
    xf = xs.add_parser("frames", help="a PNG of one expert episode's key frames")
    xf.add_argument("--env", required=True, choices=envs.names())
    xf.add_argument("--seed", type=int, default=0)
    xf.add_argument("--size", type=int, default=256, help="image side in pixels")
    xf.add_argument("--out", required=True)
    xf.set_defaults(func=cmd_expert_frames)


def add_parser(sub: Any) -> None:
    _add_expert(sub)
