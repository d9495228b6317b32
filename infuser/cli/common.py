"""What several commands share: the console and environment options."""

from __future__ import annotations

import dataclasses
from typing import Any

from rich.console import Console

from infuser.experiment import provenance
from infuser.sim import envs
from infuser.sim import seeds as seed_ranges

console = Console()


def add_option(p: Any, which: str = "") -> None:
    p.add_argument(
        "--option",
        action="append",
        default=[],
        metavar="NAME=VALUE",
        help=f"an environment config field (repeatable), {which}e.g. "
        "proprio_in_stream=true for vbic",
    )


def add_checkpoint(p: Any) -> None:
    """--checkpoint, and the --env and --option that checkpoint_env reads."""
    p.add_argument("--checkpoint", required=True)
    p.add_argument(
        "--env",
        default=None,
        choices=envs.names(),
        help="default: the environment the checkpoint's data came from",
    )
    add_option(
        p,
        "beyond the checkpoint's own (those shaping its streams must stay as its "
        "data had them), ",
    )


def checkpoint_env(args, header: dict[str, Any], p_drop: float) -> tuple[str, Any]:
    """The environment the checkpoint's data came from (or --env for one that
    does not record it), with each --option, at --T and `p_drop`, rendering at
    the checkpoint's image size (infuser.experiment.provenance)."""
    name, cfg = provenance.checkpoint_env(
        args.checkpoint, header, args.env, args.option
    )
    return name, dataclasses.replace(
        cfg, T=args.T, p_drop=p_drop, image_size=header["policy"]["image_shape"][0]
    )


def add_preset(p: Any) -> None:
    """--preset NAME|FILE and --set FIELD=VALUE (infuser.experiment.configs)."""
    p.add_argument(
        "--preset",
        default="cpu",
        metavar="NAME|FILE",
        help="a preset in code (paper, cpu, cpu-converged, smoke), a file's name "
        "under configs/ (e.g. vbic-best), or a .toml file; default: cpu",
    )
    p.add_argument(
        "--set",
        action="append",
        default=[],
        metavar="FIELD=VALUE",
        help="change a field of the preset (repeatable; dots reach into mappings: "
        "per_env.cc.solver=rk4; none clears a field)",
    )


def eval_seeds(args, n: int) -> list[int]:
    """The episodes `eval` and `robot` run: the CLI's range (+ 100000 per
    --seed), or with --grid-seeds the experiment grid's, to check its figures."""
    first = (
        seed_ranges.GRID_EVAL
        if args.grid_seeds
        else seed_ranges.CLI_EVAL + args.seed * 100_000
    )
    return seed_ranges.seeds(first, n)
