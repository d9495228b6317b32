"""`infuser experiment`: the paper's grids, their report, and carrying them
between machines."""

from __future__ import annotations

import dataclasses
import sys
from typing import Any

from infuser.cli.common import add_preset, console
from infuser.experiment.configs import get_preset, preset_names, summary
from infuser.experiment.executors import EXECUTORS, make_executor
from infuser.experiment.grid import Grid
from infuser.experiment.restore import keep as keep_grid
from infuser.experiment.restore import restore as restore_grids
from infuser.experiment.summary import check_drop_modes, parse_models
from infuser.learn import runs
from infuser.learn.checkpoint import CheckpointError
from infuser.sim import envs
from infuser.sim.data import DatasetError


def _grid(args):
    try:
        exp = get_preset(args.preset, args.set)
        models = parse_models(args.models)
        grid = Grid(
            args.root,
            args.env,
            exp,
            seeds=args.seeds,
            log=console.print,
            workers=args.workers,
        )
        executor = make_executor(args.executor, args.ray_address, args.cpus_per_cell)
    except (ValueError, DatasetError) as e:
        raise SystemExit(str(e)) from None
    return grid, models, executor


def cmd_experiment_throttled(args) -> None:
    grid, models, executor = _grid(args)
    try:
        Ts = [int(t) for t in args.T.split(",")] if args.T else list(grid.proto.Ts)
        # Checked, then collected, then trained: a bad --T costs no collection.
        grid.throttled(models, Ts, executor)
    except ValueError as e:
        raise SystemExit(f"--T {args.T}: {e}") from None
    console.print(f"throttled grid complete under {grid.dir}")


def cmd_experiment_dropped(args) -> None:
    grid, models, executor = _grid(args)
    modes = tuple(m.strip() for m in args.modes.split(","))
    try:
        check_drop_modes(modes)
    except ValueError as e:
        raise SystemExit(f"--modes {args.modes}: {e}") from None
    grid.dropped(models, modes, executor)
    console.print(f"dropped grid complete under {grid.dir}")


def cmd_experiment_delayed(args) -> None:
    grid, models, executor = _grid(args)
    settings = tuple(m.strip() for m in args.settings.split(","))
    try:
        grid.delayed(models, settings, executor)
    except ValueError as e:
        raise SystemExit(str(e)) from None
    console.print(f"delayed grid complete under {grid.dir}")


def cmd_experiment_report(args) -> None:
    # The report's plotting stack loads only for the command that draws.
    from infuser.report import build_report

    command = "infuser " + " ".join(sys.argv[1:]) if sys.argv[1:] else "report"
    path = build_report(args.root, args.out, command=command, gifs=args.gifs)
    console.print(f"wrote {path}")


def cmd_experiment_keep(args) -> None:
    for name in args.grids:
        try:
            kept = keep_grid(args.root, args.out, name, memory=not args.without_memory)
        except (FileNotFoundError, ValueError) as e:
            raise SystemExit(str(e)) from None
        console.print(f"{name}: kept {len(kept)} checkpoint(s) under {args.out}")
        for p in kept:
            console.print(f"  {p}")


def cmd_experiment_restore(args) -> None:
    try:
        done = restore_grids(args.source, args.root)
    except (FileNotFoundError, CheckpointError) as e:
        raise SystemExit(str(e)) from None
    console.print(
        f"restored under {args.root}: {len(done.finished)} finished run(s), "
        f"{len(done.resumable)} to resume from their checkpoints; "
        f"{len(done.skipped)} left as they were (already there)"
    )


def cmd_experiment_presets(args) -> None:
    """Every preset with its first line of explanation; with --preset, that one
    resolved for --env, field by field, and the grid directory it runs in."""
    if args.preset is None:
        for name in preset_names():
            console.print(f"[bold]{name}[/bold]\n    {summary(name)}", highlight=False)
        return
    exp = get_preset(args.preset, args.set).for_env(args.env)
    console.print(
        f"{args.preset} -> {exp.name}, for {args.env}", highlight=False, soft_wrap=True
    )
    grid = runs.grid_dir(args.root, args.env, exp.name)
    console.print(f"grid directory: {grid}", highlight=False, soft_wrap=True)
    for k, v in dataclasses.asdict(exp).items():
        console.print(f"  {k} = {v!r}", highlight=False, soft_wrap=True)
    console.print(f"  environment: {exp.env_config(args.env)}", highlight=False)
    console.print(f"  protocol: {exp.env_protocol(args.env)}", highlight=False)


def _add_experiment(sub: Any) -> None:
    ex = sub.add_parser(
        "experiment", help="the paper's Throttled-BC / Dropped-BC grids and report"
    )
    es = ex.add_subparsers(dest="experiment_command", required=True)
    for name, func, text in (
        ("throttled", cmd_experiment_throttled, "train at T0, fine-tune at each T"),
        ("dropped", cmd_experiment_dropped, "fine-tune at p_drop 0.1, sweep p_drop"),
        (
            "delayed",
            cmd_experiment_delayed,
            "fine-tune with late images, sweep the delay (beyond the paper)",
        ),
    ):
        g = es.add_parser(name, help=text)
        g.add_argument("--env", required=True, choices=envs.names())
        # Delayed-BC, beyond the paper, runs today's baseline beside its four.
        every = "infuser,sb,masb,ndp" + (",act" if name == "delayed" else "")
        g.add_argument("--models", default=every)
        g.add_argument("--seeds", type=int, default=3)
        add_preset(g)
        g.add_argument("--root", default="runs/experiments")
        g.add_argument("--workers", type=int, default=2, help="collection workers")
        g.add_argument(
            "--executor",
            default="local",
            choices=EXECUTORS,
            help="where the cells train: here, in order, or as Ray tasks",
        )
        g.add_argument(
            "--ray-address",
            default=None,
            help="a running Ray cluster ('auto', 'ray://host:10001'); default: "
            "start one on this machine",
        )
        g.add_argument(
            "--cpus-per-cell",
            type=float,
            default=1.0,
            help="CPUs Ray reserves for each cell",
        )
        if name == "throttled":
            g.add_argument(
                "--T", default=None, help="comma-separated (default: the paper's)"
            )
        elif name == "dropped":
            g.add_argument(
                "--modes",
                default="stale,continue",
                help="stale, continue (the paper's fine-tune, evaluated each way) "
                "and continue-trained (a fine-tune whose dropped images lengthen "
                "the interval, evaluated in continue mode)",
            )
        else:
            g.add_argument(
                "--settings",
                default="stamped,naive",
                help="stamped: images keep their capture stamps; naive: stamped "
                "on arrival",
            )
        g.set_defaults(func=func)
    ep = es.add_parser(
        "presets", help="list the presets, or show one resolved (--preset)"
    )
    ep.add_argument("--preset", default=None, metavar="NAME|FILE")
    ep.add_argument("--set", action="append", default=[], metavar="FIELD=VALUE")
    ep.add_argument("--env", default="bic", choices=envs.names())
    ep.add_argument("--root", default="runs/experiments")
    ep.set_defaults(func=cmd_experiment_presets)
    er = es.add_parser("report", help="tables, figures and GIFs from the run dirs")
    er.add_argument("--root", default="runs/experiments")
    er.add_argument("--out", default="results/experiments")
    er.add_argument("--gifs", type=int, default=2, help="rollouts per GIF (0: none)")
    er.set_defaults(func=cmd_experiment_report)
    ek = es.add_parser(
        "keep",
        help="copy the checkpoints a grid still needs (T0s, unfinished runs) into "
        "the results, to commit",
    )
    ek.add_argument("grids", nargs="+", help="grid directories, e.g. bic-cpu")
    ek.add_argument("--root", default="runs/experiments")
    ek.add_argument("--out", default="results/experiments")
    ek.add_argument(
        "--without-memory",
        action="store_true",
        help="leave unfinished runs' stored memory behind (hundreds of MB for a "
        "large dataset); a resumed run refills it from its checkpoint's weights",
    )
    ek.set_defaults(func=cmd_experiment_keep)
    rs = es.add_parser(
        "restore", help="put committed runs and kept checkpoints back under --root"
    )
    rs.add_argument("--from", dest="source", default="results/experiments")
    rs.add_argument("--root", default="runs/experiments")
    rs.set_defaults(func=cmd_experiment_restore)


def add_parser(sub: Any) -> None:
    _add_experiment(sub)
