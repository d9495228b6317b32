"""`infuser diagnose memory`: a checkpoint's memory across intervals, ablated
(emptied at every image) and probed for the episode's hidden parameters."""

from __future__ import annotations

import dataclasses
from pathlib import Path
from typing import Any

import numpy as np

from infuser.cli.common import add_checkpoint, checkpoint_env, console
from infuser.lab.memory_probe import (
    FOLDS,
    RIDGES,
    interval_memories,
    probe_r2,
    success_by_quantile,
)
from infuser.learn.atomic import write_json_atomic
from infuser.learn.checkpoint import CheckpointError
from infuser.learn.ensemble import load_policy, member
from infuser.sim import envs
from infuser.sim import seeds as seed_ranges
from infuser.sim.evaluate import policy_rollouts, successes, summarise


def cmd_diagnose_memory(args) -> dict[str, Any]:
    try:
        ensemble, header = load_policy(args.checkpoint)
    except CheckpointError as e:
        raise SystemExit(str(e)) from None
    if not header["policy"]["memory"]:
        raise ValueError(
            f"{args.checkpoint}: its policy has no memory across intervals "
            "(PolicyConfig.memory is 0); there is nothing to ablate or probe."
        )
    if args.rollouts < 5:
        raise ValueError(
            f"--rollouts must be at least 5 (5 folds); got {args.rollouts}."
        )
    if not 1 <= args.bins <= args.rollouts:
        raise ValueError(
            f"--bins must be between 1 and --rollouts ({args.rollouts}); got "
            f"{args.bins}."
        )
    env, cfg = checkpoint_env(args, header, p_drop=0.0)
    T, env_cfg = args.T, dataclasses.asdict(cfg)

    def make_env():
        return envs.make(env, **env_cfg)

    # The grid's evaluation seeds: the figure with memory is the T0's final one.
    seeds = seed_ranges.seeds(seed_ranges.GRID_EVAL, args.rollouts)
    hidden = envs.hidden_parameters(env)
    # The parameters are drawn at reset, before anything is rendered.
    probe_env = envs.make(env, **{**env_cfg, "render": False})
    targets = np.array(
        [[probe_env.reset(seed=s)[1]["privileged"][k] for k in hidden] for s in seeds]
    ).reshape(len(seeds), len(hidden))
    probe_env.close()
    cut = envs.success_threshold(env)
    members = range(header["ensemble"]) if args.members is None else args.members
    if any(not 0 <= i < header["ensemble"] for i in members):
        raise ValueError(
            f"--members are indices into the checkpoint's {header['ensemble']} "
            f"members; got {list(members)}."
        )
    rows = []
    for i in members:
        policy = member(ensemble, i)
        rolls, frames = policy_rollouts(make_env, policy, seeds, record=len(seeds))
        kept = summarise(rolls, cut)
        forgot = summarise(
            policy_rollouts(make_env, policy, seeds, forget_memory=True)[0], cut
        )
        row: dict[str, Any] = {"member": i, "with_memory": kept, "forgotten": forgot}
        probes: list[dict[str, Any]] = []
        for j, (which, mem) in interval_memories(frames, T, args.intervals).items():
            if hidden and len(which) >= FOLDS**2:
                r2 = probe_r2(
                    mem, targets[which], folds=FOLDS, ridge=args.ridge
                ).tolist()
                named = dict(zip(hidden, r2, strict=True))
                probes.append({"interval": j, "episodes": len(which), "r2": named})
        row["probe"] = probes
        ok = successes(rolls, cut)
        row["r_max_per_episode"] = [r.reward_max for r in rolls]
        row["success_by_hidden"] = {
            k: success_by_quantile(targets[:, c], ok, args.bins)
            for c, k in enumerate(hidden)
        }
        rows.append(row)
        console.print(
            f"member {i}: r_max {kept['r_max_mean']:.3f} with its memory, "
            f"{forgot['r_max_mean']:.3f} with every interval's memory empty "
            f"(success {kept['success']:.2f} / {forgot['success']:.2f}, "
            f"{len(seeds)} rollouts)"
        )
        for p in probes:
            r2s = "  ".join(f"{k} {v:.2f}" for k, v in p["r2"].items())
            console.print(
                f"  interval {p['interval']:>3} ({p['episodes']} episodes): "
                f"held-out R² {r2s}"
            )
        for k, parts in row["success_by_hidden"].items():
            cells = "  ".join(
                f"{q['low']:.3g}-{q['high']:.3g}: {q['success']:.2f}" for q in parts
            )
            console.print(f"  success by {k}: {cells}")
    result = {
        "env": env,
        "env_config": env_cfg,
        "checkpoint": str(args.checkpoint),
        "memory": header["policy"]["memory"],
        "memory_cell": header["policy"].get("memory_cell"),
        "rollouts_per_member": len(seeds),
        "hidden": list(hidden),
        "seeds": seeds,
        "hidden_per_episode": targets.tolist(),
        "probe": (
            f"ridge {args.ridge} per row"
            if args.ridge is not None
            else f"ridge per row chosen per target from {list(RIDGES)} by "
            f"{FOLDS}-fold cross-validation within each training fold"
        )
        + f", {FOLDS} contiguous folds over episodes, standardised memory",
        "members": rows,
    }
    if args.out:
        write_json_atomic(Path(args.out), result)
    return result


def add_memory_parser(ds: Any) -> None:
    dm = ds.add_parser(
        "memory",
        help="a checkpoint's memory across intervals: r_max with it and with it "
        "emptied at every image, and how much of the episode's hidden parameters "
        "a linear probe reads from it",
    )
    add_checkpoint(dm)
    dm.add_argument("--T", type=int, default=2)
    dm.add_argument("--rollouts", type=int, default=100, help="per member")
    dm.add_argument(
        "--members", type=int, nargs="+", default=None, help="default: every member"
    )
    dm.add_argument(
        "--intervals",
        type=int,
        nargs="+",
        default=[1, 2, 5, 10, 20, 40],
        help="interval indices at which the memory is probed",
    )
    dm.add_argument(
        "--bins",
        type=int,
        default=4,
        help="equal-count ranges of each hidden parameter that success is shown in",
    )
    dm.add_argument(
        "--ridge",
        type=float,
        default=None,
        help="the probe's penalty per training row (default: chosen by inner "
        "cross-validation)",
    )
    dm.add_argument("--out", default=None, help="write the figures as JSON")
    dm.set_defaults(func=cmd_diagnose_memory)
