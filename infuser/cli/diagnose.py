"""`infuser diagnose`: what limits a task, measured. Four subcommands: ceiling,
localise, hidden, and memory (in `diagnose_memory`)."""

from __future__ import annotations

import dataclasses
from pathlib import Path
from typing import Any

import numpy as np

from infuser.cli.common import console
from infuser.cli.diagnose_memory import add_memory_parser
from infuser.core.actions import ActionSpec
from infuser.lab.ceiling_rollouts import rollouts as ceiling_rollouts
from infuser.lab.diagnose import (
    IMAGE_SHOWS,
    CeilingConfig,
    bc_loss,
    dataset_arrays,
    train_ceiling,
)
from infuser.learn.atomic import write_json_atomic
from infuser.sim import envs
from infuser.sim import seeds as seed_ranges
from infuser.sim.data import collect_to_store
from infuser.sim.data.dataset import metadata


def cmd_diagnose_ceiling(args) -> dict[str, Any]:
    if not 0 <= args.held_out <= 1:
        raise ValueError(f"--held-out is a fraction in [0, 1], got {args.held_out}.")
    data = args.data
    if data is None:
        data = str(Path(args.root) / args.env / "data")
        collect_to_store(
            args.env, envs.default_config(args.env), args.episodes, data, seed=0
        )
    meta = metadata(data)
    f, u, episode = dataset_arrays(data, meta["env"], previous=args.previous_image)
    # The last `held_out` fraction of the episodes stays out of training.
    numbers = np.unique(episode)
    cut_at = numbers[len(numbers) - int(round(args.held_out * len(numbers))) :]
    test = np.isin(episode, cut_at)
    if args.held_out and (test.all() or not test.any()):
        raise ValueError(
            f"--held-out {args.held_out} of {len(numbers)} episodes leaves no "
            "episodes to train on or none to hold out."
        )
    spec = ActionSpec(**meta["action"])
    if args.recurrent < 0:
        raise ValueError(f"--recurrent is a GRU width >= 0, got {args.recurrent}.")
    if args.truncate and not args.recurrent:
        raise ValueError("--truncate trains the recurrent ceiling: give --recurrent.")
    if args.truncate < 0:
        raise ValueError(f"--truncate is a segment length >= 0, got {args.truncate}.")
    cfg = CeilingConfig(
        width=args.width,
        steps=args.steps,
        recurrent=args.recurrent,
        truncate=args.truncate,
    )
    cut = envs.success_threshold(meta["env"])
    # Held-out rollouts: the seeds of `infuser eval`, apart from collection's.
    seeds = seed_ranges.seeds(seed_ranges.CLI_EVAL, args.rollouts)
    per_seed = []
    for k in range(args.seeds):
        net = train_ceiling(
            f[~test], u[~test], spec, cfg, seed=k, episode=episode[~test]
        )
        r_max, r_sum = ceiling_rollouts(
            net, meta["env"], meta["env_config"], seeds, previous=args.previous_image
        )
        row = {
            "success": float(np.mean(r_max > cut)),
            "r_max_mean": float(r_max.mean()),
            "r_max_se": float(r_max.std() / np.sqrt(len(r_max))),
            "r_sum_mean": float(r_sum.mean()),
            "train_loss": bc_loss(net, f[~test], u[~test], spec, episode[~test]),
            "held_out_loss": bc_loss(net, f[test], u[test], spec, episode[test])
            if test.any()
            else None,
        }
        per_seed.append(row)
        held = row["held_out_loss"]
        console.print(
            f"seed {k}: success {row['success']:.3f}  r_max {row['r_max_mean']:.3f} "
            f"± {row['r_max_se']:.3f} (s.e., {len(seeds)} rollouts)  BC loss "
            f"{row['train_loss']:.4g} train"
            + ("" if held is None else f", {held:.4g} on held-out episodes")
        )
    succ = np.array([r["success"] for r in per_seed])
    rmax = np.array([r["r_max_mean"] for r in per_seed])
    result = {
        "env": meta["env"],
        "env_config": meta["env_config"],
        "data": data,
        "windows": len(f),
        "held_out_episodes": len(cut_at) if args.held_out else 0,
        "features": list(IMAGE_SHOWS[meta["env"]])
        + ["x (last interval)", "steps"]
        + (
            [f"previous image's {k}" for k in IMAGE_SHOWS[meta["env"]]]
            if args.previous_image
            else []
        ),
        "previous_image": args.previous_image,
        "recurrent": args.recurrent,
        "truncate": args.truncate,
        "config": dataclasses.asdict(cfg),
        "rollouts_per_seed": len(seeds),
        "per_seed": per_seed,
        "success_mean": float(succ.mean()),
        "success_std": float(succ.std()),
        "r_max_mean": float(rmax.mean()),
        "r_max_std": float(rmax.std()),
    }
    console.print(
        f"{meta['env']} perfect-perception"
        + (f" recurrent (GRU {args.recurrent})" if args.recurrent else "")
        + (f" truncated to {args.truncate} steps" if args.truncate else "")
        + f" ceiling: success {succ.mean():.3f} ± "
        f"{succ.std():.3f}, r_max {rmax.mean():.3f} ± {rmax.std():.3f} (σ across "
        f"{args.seeds} seeds, {len(seeds)} rollouts each)"
    )
    if args.out:
        write_json_atomic(Path(args.out), result)
    return result


def cmd_diagnose_localise(args) -> dict[str, Any]:
    from infuser.core.config import EncoderConfig
    from infuser.lab.localise import LocaliseConfig, first_images, localise

    pools = [int(p) for p in args.pool.split(",")]
    widths = [int(w) for w in args.width.split(",")]
    if min(pools + widths) < 1 or args.seeds < 1:
        raise ValueError(
            f"--pool and --width take integers >= 1 and --seeds >= 1; got "
            f"{args.pool!r}, {args.width!r} and {args.seeds}."
        )
    meta = metadata(args.data)
    images, shown = first_images(args.data, meta["env"])
    cfg = LocaliseConfig(steps=args.steps)
    rows = []
    for pool in pools:
        for width in widths:
            enc = EncoderConfig(width=width, pool=pool)
            runs_ = [
                localise(images, shown, enc, cfg, held_out=args.held_out, seed=s)
                for s in range(args.seeds)
            ]
            row: dict[str, Any] = {
                "pool": pool,
                "pixels": images.shape[1] // pool,
                "encoder": dataclasses.asdict(enc),
                "per_seed": runs_,
            }
            for k in shown:
                rmse = np.array([r[k]["rmse"] for r in runs_])
                row[k] = {
                    "rmse_mean": float(rmse.mean()),
                    "rmse_std": float(rmse.std()),
                }
                console.print(
                    f"{meta['env']} {k} from the first image at {row['pixels']} px, "
                    f"encoder width {width}: held-out RMSE {100 * rmse.mean():.2f} ± "
                    f"{100 * rmse.std():.2f} cm (the training mean: "
                    f"{100 * runs_[0][k]['rmse_of_mean']:.2f} cm; {args.seeds} seeds, "
                    f"{runs_[0]['held_out_episodes']} held-out episodes)"
                )
            rows.append(row)
    result = {
        "data": args.data,
        "env": meta["env"],
        "config": dataclasses.asdict(cfg),
        "held_out": args.held_out,
        "rows": rows,
    }
    if args.out:
        write_json_atomic(Path(args.out), result)
    return result


def cmd_diagnose_hidden(args) -> list[dict[str, Any]]:
    from infuser.sim.experts.hidden import hidden_parameter_rows

    if args.episodes < 1:
        raise ValueError(f"--episodes must be at least 1, got {args.episodes}.")
    seeds = seed_ranges.seeds(seed_ranges.EXPERT_EVAL, args.episodes)
    rows = hidden_parameter_rows(seeds)
    console.print(
        f"vBiC's privileged expert told the episode's parameters as below "
        f"({args.episodes} held-out episodes each; 'seen': the longest "
        "ball-to-anchor distance so far in the episode):"
    )
    for row in rows:
        console.print(
            f"  mass {row['mass']:<8} length {row['length']:<8} success "
            f"{row['success']:.3f}  r_max {row['r_max_mean']:.3f} ± "
            f"{row['r_max_se']:.3f} (s.e.)"
        )
    if args.out:
        write_json_atomic(Path(args.out), {"env": "vbic", "rows": rows})
    return rows


def _add_diagnose(sub: Any) -> None:
    dg = sub.add_parser("diagnose", help="what limits a task, measured")
    ds = dg.add_subparsers(dest="diagnose_command", required=True)
    dc = ds.add_parser(
        "ceiling",
        help="behaviour cloning with perfect perception: privileged positions the "
        "image shows plus the high-rate stream, evaluated closed loop",
    )
    dc.add_argument("--env", required=True, choices=sorted(IMAGE_SHOWS))
    dc.add_argument("--data", default=None, help="dataset (default: collect one)")
    dc.add_argument("--episodes", type=int, default=200, help="to collect")
    dc.add_argument("--seeds", type=int, default=3)
    dc.add_argument("--rollouts", type=int, default=100, help="per seed")
    dc.add_argument("--steps", type=int, default=5000)
    dc.add_argument("--width", type=int, default=256)
    dc.add_argument(
        "--held-out",
        type=float,
        default=0.0,
        help="fraction of the episodes kept out of training, for a held-out BC loss",
    )
    dc.add_argument(
        "--previous-image",
        action="store_true",
        help="also what the image before the last showed: the ceiling of a policy "
        "with memory",
    )
    dc.add_argument(
        "--recurrent",
        type=int,
        default=0,
        metavar="H",
        help="put a GRU of width H under the MLP, trained through whole episodes: "
        "the ceiling of a policy that remembers everything the episode showed",
    )
    dc.add_argument(
        "--truncate",
        type=int,
        default=0,
        metavar="L",
        help="with --recurrent: train on segments of L control steps, each from "
        "the state its first step last received (as a policy's stored memory)",
    )
    dc.add_argument("--out", default=None, help="write the figures as JSON")
    dc.add_argument("--root", default="runs/diagnose", help="where data is collected")
    dc.set_defaults(func=cmd_diagnose_ceiling)
    dl = ds.add_parser(
        "localise",
        help="how precisely the policy's image encoder reads the positions the "
        "first image shows, per image size and width",
    )
    dl.add_argument("--data", required=True, help="an expert dataset")
    dl.add_argument("--pool", default="1,2", help="pooling factors, e.g. 1,2")
    dl.add_argument("--width", default="16", help="encoder widths, e.g. 16,32")
    dl.add_argument("--steps", type=int, default=3000)
    dl.add_argument("--seeds", type=int, default=3)
    dl.add_argument("--held-out", type=float, default=0.2)
    dl.add_argument("--out", default=None, help="write the figures as JSON")
    dl.set_defaults(func=cmd_diagnose_localise)
    dh = ds.add_parser(
        "hidden",
        help="vBiC's privileged expert told nominal (or seen) values of the "
        "episode's ball mass and string length instead of the true ones",
    )
    dh.add_argument("--episodes", type=int, default=200)
    dh.add_argument("--out", default=None, help="write the figures as JSON")
    dh.set_defaults(func=cmd_diagnose_hidden)
    add_memory_parser(ds)


def add_parser(sub: Any) -> None:
    _add_diagnose(sub)
