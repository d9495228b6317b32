"""`infuser collect` and `infuser dagger`: write demonstrations to a dataset."""

from __future__ import annotations

import dataclasses
from pathlib import Path
from typing import Any

from infuser.cli.common import add_option, console
from infuser.lab.dagger import collect_dagger
from infuser.sim import envs
from infuser.sim.data import collect_to_store
from infuser.sim.envs.options import with_options


def cmd_collect(args) -> dict[str, Any]:
    cfg = with_options(envs.default_config(args.env), args.option)
    if args.T is not None:
        cfg = dataclasses.replace(cfg, T=args.T)
    stats = collect_to_store(
        args.env,
        cfg,
        args.episodes,
        args.out,
        seed=args.seed,
        workers=args.workers,
        dart=args.dart,
        expert=args.expert,
    )
    console.print(
        f"{args.env}: {stats['new_episodes']} new episodes, {stats['skipped']} "
        f"already complete, {stats['steps_per_s']:.0f} control steps/s, "
        f"expert success {stats['success']}"
    )
    return stats


def cmd_dagger(args) -> dict[str, Any]:
    stats = collect_dagger(
        args.data,
        args.checkpoint,
        args.episodes,
        source=args.source or Path(args.checkpoint).name,
        beta=args.beta,
        batch=args.batch,
    )
    console.print(
        f"{args.data}: {stats['new_episodes']} new DAgger episodes from index "
        f"{stats['first']}, {stats['failed']} failed in all, "
        f"{stats['steps_per_s']:.0f} control steps/s"
    )
    return stats


def _add_collect(sub: Any) -> None:
    c = sub.add_parser("collect", help="write expert demonstrations to a dataset")
    c.add_argument("--env", required=True, choices=envs.names())
    c.add_argument("--episodes", type=int, default=1000)
    c.add_argument("--out", required=True)
    c.add_argument(
        "--T",
        type=int,
        default=None,
        help="image period of the data (T0; default: the environment's, 2 for "
        "Ball-in-Cup, 10 for Cloth-Covering)",
    )
    c.add_argument("--seed", type=int, default=0)
    c.add_argument("--workers", type=int, default=2)
    c.add_argument(
        "--dart",
        type=float,
        default=0.0,
        help="std of the noise added to the expert's executed continuous actions "
        "(its clean actions are recorded): demonstrations of recovery",
    )
    c.add_argument(
        "--expert",
        default=None,
        help="a named expert for the env (vbic-blind); default: the env's own",
    )
    add_option(c)
    c.set_defaults(func=cmd_collect)


def _add_dagger(sub: Any) -> None:
    d = sub.add_parser(
        "dagger",
        help="add to an expert dataset the states a trained policy visits, "
        "labelled by the expert",
    )
    d.add_argument("--data", required=True, help="the expert dataset to add to")
    d.add_argument("--checkpoint", required=True, help="the policy that drives")
    d.add_argument("--episodes", type=int, required=True)
    d.add_argument(
        "--beta",
        type=float,
        default=0.0,
        help="share of steps that execute the expert's action instead",
    )
    d.add_argument("--batch", type=int, default=50, help="environments in lockstep")
    d.add_argument(
        "--source",
        default=None,
        help="the policy's name in the dataset's record (default: the "
        "checkpoint's file name)",
    )
    d.set_defaults(func=cmd_dagger)


def add_parser(sub: Any) -> None:
    _add_collect(sub)
    _add_dagger(sub)
