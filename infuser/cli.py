"""The `infuser` command line: train, eval and demo. Each writes to a run directory."""

from __future__ import annotations

import argparse
import dataclasses
import errno
import sys
import time
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import jax
import numpy as np
from rich.console import Console

from . import envs, runs
from . import seeds as seed_ranges
from .actions import ActionSpec
from .atomic import write_json_atomic
from .checkpoint import CheckpointError
from .config import DROP_MODES, MEMORY_CELLS, MODELS, ndp_stable_substeps, policy_preset
from .dagger import collect_dagger
from .data import DatasetError, collect_episodes, collect_to_store, load_episodes
from .data.dataset import metadata
from .diagnose import (
    IMAGE_SHOWS,
    CeilingConfig,
    bc_loss,
    dataset_arrays,
    train_ceiling,
)
from .diagnose import rollouts as ceiling_rollouts
from .ensemble import load_policy, member
from .evaluate import (
    evaluate_checkpoint,
    expert_rollouts,
    policy_rollouts,
    successes,
    summarise,
)
from .executors import EXECUTORS, make_executor
from .experiment import Grid, check_drop_modes, parse_models
from .experts import check_expert_for, make_expert
from .memory_probe import (
    FOLDS,
    RIDGES,
    interval_memories,
    probe_r2,
    success_by_quantile,
)
from .presets import PRESETS, get_preset
from .restore import keep as keep_grid
from .restore import restore as restore_grids
from .sharding import initialize, is_writer
from .streams import hidden_width
from .train import TrainConfig, train

console = Console()


def _episodes(args):
    """Training episodes: a collected dataset (--data), or the synthetic task
    collected on the fly (--env oscillator)."""
    t = time.perf_counter()
    if args.data:
        try:
            eps = load_episodes(args.data)
        except DatasetError as e:
            raise SystemExit(str(e)) from None
        source = f"dataset {args.data}"
    elif args.env == "oscillator":
        cfg = dataclasses.replace(
            envs.default_config("oscillator"), image_size=args.image_size
        )
        eps = collect_episodes("oscillator", cfg, args.episodes, seed=args.seed)
        source = "the oscillator expert"
    else:
        raise SystemExit(
            f"Train on {args.env} from a dataset: `infuser collect --env {args.env} "
            "--out DIR`, then `infuser train --data DIR`."
        )
    console.print(
        f"loaded {len(eps)} episodes ({sum(e.num_steps for e in eps)} control steps) "
        f"from {source} in {time.perf_counter() - t:.1f}s"
    )
    return eps


def _policy_config(args, eps):
    ep = eps[0]
    dims = np.asarray(ep.actions.values).reshape(ep.num_steps, -1).shape[1]
    spec = ActionSpec(dims)
    if args.data:
        # Collected stores say which dims are binary; older ones were all continuous.
        stored = metadata(args.data).get("action")
        if stored is not None:
            spec = ActionSpec(**stored)
        if spec.dim != dims:
            raise SystemExit(
                f"Dataset {args.data} says actions have {spec.dim} dims, its "
                f"episodes have {dims}."
            )
    pc = policy_preset(
        args.widths,
        model=args.model,
        image_shape=tuple(ep.images.values.shape[1:]),
        sensor_dim=ep.sensor_values().shape[1],
        samples_per_step=ep.samples_per_step,
        action=spec,
        interpolation=args.interpolation,
        memory=args.memory,
        memory_cell=args.memory_cell,
        hidden=hidden_width(ep, args.hidden),
    )
    return dataclasses.replace(
        pc,
        encoder=dataclasses.replace(pc.encoder, pool=args.pool),
        substeps=ndp_stable_substeps(pc),
    )


def cmd_train(args) -> dict[str, Any]:
    if args.processes > 1:
        if args.coordinator is None:
            raise ValueError("--processes > 1 needs --coordinator host:port.")
        initialize(args.coordinator, args.processes, args.process_id)
    devices = args.devices
    if devices is None:  # every process's devices, or this one's first
        devices = jax.device_count() if args.processes > 1 else 1
    eps = _episodes(args)
    pc = _policy_config(args, eps)
    tc = TrainConfig(
        T=args.T,
        batch_size=args.batch_size,
        min_lr=args.lr,
        constant_lr=args.constant_lr,
        max_steps=args.steps,
        eval_every=args.eval_every,
        checkpoint_every=args.checkpoint_every,
        seeds=args.seeds,
        seed=args.seed,
        devices=devices,
        p_drop=args.p_drop,
        stall_epochs=args.stall_epochs,
        stop_epochs=args.stop_epochs,
        stored_memory=args.stored_memory,
        chain=args.chain,
        hidden=tuple(args.hidden),
        hidden_weight=args.hidden_weight if args.hidden else 0.0,
    )
    out = Path(args.out)
    t = time.perf_counter()
    train(out, pc, tc, eps, resume=args.resume, init_from=args.init_from)
    if not is_writer():
        # Process 0 writes the run's files, and may still be writing them.
        return {"run_dir": str(out), "process": jax.process_index()}
    rows = runs.read_jsonl(out / runs.METRICS)
    last = rows[-1] if rows else {}
    summary = {
        "run_dir": str(out),
        "seconds": time.perf_counter() - t,
        "step": last.get("step"),
        "train_loss": last.get("train_loss"),
        "test_loss": last.get("test_loss"),
    }
    console.print(f"trained {pc.model} x{tc.seeds} seeds: {summary}")
    return summary


def _option_value(name: str, text: str, default: Any) -> Any:
    """`text` read as the type of the field's default (bool before int: a bool is
    an int)."""
    if isinstance(default, bool):
        words = {"true": True, "1": True, "false": False, "0": False}
        if text.lower() not in words:
            raise SystemExit(f"--option {name}= takes true or false; got {text!r}.")
        return words[text.lower()]
    try:
        return type(default)(text)
    except (TypeError, ValueError):
        raise SystemExit(
            f"--option {name}= takes {type(default).__name__} values; got {text!r}."
        ) from None


def _with_options(cfg: Any, options: Sequence[str]) -> Any:
    """The environment config with each NAME=VALUE of --option replaced."""
    fields = {f.name: getattr(cfg, f.name) for f in dataclasses.fields(cfg)}
    changes = {}
    for option in options:
        name, eq, text = option.partition("=")
        if not eq or name not in fields:
            raise SystemExit(
                f"--option takes NAME=VALUE with NAME a field of "
                f"{type(cfg).__name__} ({', '.join(fields)}); got {option!r}."
            )
        changes[name] = _option_value(name, text, fields[name])
    try:
        return dataclasses.replace(cfg, **changes)
    except ValueError as e:
        raise SystemExit(str(e)) from None


def cmd_collect(args) -> dict[str, Any]:
    cfg = _with_options(envs.default_config(args.env), args.option)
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


def _lerobot() -> Any:
    """The LeRobot converters, imported only when asked for: the extra lives in an
    environment of its own and imports PyTorch."""
    try:
        from .data import lerobot
    except ImportError as e:
        raise SystemExit(str(e)) from None
    return lerobot


def cmd_export_lerobot(args) -> dict[str, Any]:
    stats = _lerobot().export_lerobot(
        args.data, args.out, repo_id=args.repo_id, task=args.task
    )
    console.print(
        f"wrote {stats['episodes']} episodes ({stats['frames']} frames at "
        f"{stats['fps']} fps) to {args.out}"
    )
    return stats


def cmd_import_lerobot(args) -> dict[str, Any]:
    lr = _lerobot()
    choice = lr.ImportChoice(
        image_key=args.image_key,
        state_keys=tuple(k.strip() for k in args.state_keys.split(",") if k.strip()),
        action_key=args.action_key,
        image_every=args.image_every,
        binary=args.binary,
    )
    stats = lr.import_lerobot(args.repo_dir, args.out, choice)
    console.print(
        f"wrote {stats['episodes']} episodes ({stats['control_steps']} control steps) "
        f"to {args.out}"
    )
    return stats


def _checkpoint_env(args, header: dict[str, Any], p_drop: float) -> Any:
    """The config of --env with each --option, at --T and `p_drop`, rendering at
    the checkpoint's image size."""
    return dataclasses.replace(
        _with_options(envs.default_config(args.env), args.option),
        T=args.T,
        p_drop=p_drop,
        image_size=header["policy"]["image_shape"][0],
    )


def cmd_eval(args) -> dict[str, Any]:
    try:
        _, header = load_policy(args.checkpoint)
    except CheckpointError as e:
        raise SystemExit(str(e)) from None
    env_cfg = _checkpoint_env(args, header, p_drop=args.p_drop)

    def make_env():
        return envs.make(args.env, **dataclasses.asdict(env_cfg))

    seeds = seed_ranges.seeds(seed_ranges.CLI_EVAL + args.seed * 100_000, args.rollouts)
    cut = envs.success_threshold(args.env)
    result: dict[str, Any] = {
        "env": args.env,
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
        args.env,
        dataclasses.asdict(env_cfg),
        seeds,
        drop_mode=args.drop_mode,
        record=args.video,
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
            from .video import write_video

            path = write_video(out / "rollouts.gif", frames, env_cfg.control_dt)
            console.print(f"wrote {path}")
    steps = sum(r["steps"] for m in result["members"] for r in m["per_rollout"])
    result["control_steps_per_s"] = steps / (time.perf_counter() - t)
    expert = make_expert(args.env, make_env())
    ex = summarise(expert_rollouts(make_env, expert, seeds), cut)
    result["expert"] = ex
    console.print(
        f"expert:   r_max {ex['r_max_mean']:.3f}  r_sum {ex['r_sum_mean']:.3f}  "
        f"success {ex['success']:.2f}"
    )
    write_json_atomic(out / "eval.json", result)
    console.print(f"wrote {out / 'eval.json'}")
    return result


def _load_theta(path: str) -> np.ndarray:
    with np.load(path, allow_pickle=False) as z:
        return np.asarray(z["theta"], np.float64)


def cmd_expert_train(args) -> None:
    from .experts.es import DEFAULT_STAGES, Stage, train_staged
    from .experts.mlp_expert import WEIGHTS_DIR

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
    from .video import write_frames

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


_DEMO_TEXT = {
    "bic": (
        "Ball-in-Cup: 64x64 images every 2 control steps (25 Hz), cup position and "
        "velocity at 500 Hz; the shipped ES expert provides demonstrations."
    ),
    "oscillator": (
        "Synthetic oscillator: images (goal + mass) every 2 control steps, mass "
        "position/velocity at 10x the control rate; an analytic expert."
    ),
}


_DEMO_KEY = {
    "bic": (
        "Each rollout is one episode from a held-out seed. r_max is its best reward "
        "(1 once the ball is in the cup), r_sum its summed reward, and success the "
        "share of rollouts that caught the ball. The expert acts on the simulator's "
        "full state; the policy sees only images and the high-rate sensor."
    ),
    "oscillator": (
        "Each rollout is one episode from a held-out seed. The reward is minus the "
        "distance to the goal: r_max is its best value, and success the share of "
        "rollouts ending within 0.05 of the goal. The expert is analytic."
    ),
}


def cmd_demo(args) -> None:
    out = Path(args.out)
    console.rule(f"infuser demo: {args.env}")
    console.print(_DEMO_TEXT[args.env])
    # Each stage is the real subcommand with its own parser defaults.
    parser = build_parser()

    def run(*argv):
        sub = parser.parse_args([str(a) for a in argv])
        return sub.func(sub)

    train_argv = [
        "train",
        "--env",
        args.env,
        "--model",
        args.model,
        "--batch-size",
        64,
        "--eval-every",
        100,
        "--seeds",
        args.seeds,
    ]
    if args.env == "oscillator":
        train_argv += ["--episodes", args.episodes]
    else:
        console.rule(f"collect {args.episodes} expert episodes")
        run(
            "collect",
            "--env",
            args.env,
            "--T",
            2,
            "--episodes",
            args.episodes,
            "--out",
            out / "data",
        )
        train_argv += ["--data", out / "data", "--pool", 2]
    console.rule(f"train {args.model} at T=2")
    summary = run(*train_argv, "--T", 2, "--steps", args.steps, "--out", out / "train")
    # Throttled-BC as the paper runs it: the T=2 model fine-tuned at T=4 on the
    # same episodes, with images half as often, before it is evaluated there.
    console.rule(f"fine-tune at T=4 ({args.finetune_steps} steps from the T=2 model)")
    finetune = run(
        *train_argv,
        "--T",
        4,
        "--steps",
        args.finetune_steps,
        "--out",
        out / "finetune_T4",
        "--lr",
        1e-4,
        "--init-from",
        out / "train" / runs.CHECKPOINT,
    )
    result: dict[str, Any] = {"train": summary, "finetune_T4": finetune, "eval": {}}
    checkpoints = {
        2: out / "train" / runs.CHECKPOINT,
        4: out / "finetune_T4" / runs.CHECKPOINT,
    }
    for T, ckpt_path in checkpoints.items():
        console.rule(f"closed-loop evaluation at T={T}")
        res = run(
            "eval",
            "--checkpoint",
            ckpt_path,
            "--env",
            args.env,
            "--T",
            T,
            "--rollouts",
            args.rollouts,
            "--out",
            out / f"eval_T{T}",
            "--video",
            2 if T == 2 else 0,
        )
        result["eval"][T] = {
            "members": [
                {k: v for k, v in m.items() if k != "per_rollout"}
                for m in res["members"]
            ],
            "expert": res["expert"],
        }
    console.rule("what the figures mean")
    console.print(_DEMO_KEY[args.env])
    for T, what in ((2, "trained at T=2"), (4, "the T=2 model fine-tuned at T=4")):
        ev = result["eval"][T]
        for k, m in enumerate(ev["members"]):
            console.print(
                f"T={T} ({what}), seed {k}: success {m['success']:.2f}, r_max "
                f"{m['r_max_mean']:.3f}, r_sum {m['r_sum_mean']:.2f} over "
                f"{m['rollouts']} rollouts; the expert on the same episodes: "
                f"success {ev['expert']['success']:.2f}"
            )
    write_json_atomic(out / "demo.json", result)
    console.print(f"demo finished; outputs in {out}")


def _grid(args):
    try:
        exp = get_preset(args.preset)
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


def cmd_experiment_report(args) -> None:
    # The report's plotting stack loads only for the command that draws.
    from .report import build_report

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
    from .config import EncoderConfig
    from .localise import LocaliseConfig, first_images, localise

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
    from .experts.hidden import hidden_parameter_rows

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
    env, T = args.env, args.T
    env_cfg = dataclasses.asdict(_checkpoint_env(args, header, p_drop=0.0))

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


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="infuser", description=__doc__)
    sub = p.add_subparsers(dest="command", required=True)
    _add_train(sub)
    _add_collect(sub)
    _add_dagger(sub)
    _add_lerobot(sub)
    _add_eval(sub)
    _add_expert(sub)
    _add_experiment(sub)
    _add_diagnose(sub)
    _add_demo(sub)
    return p


def _add_train(sub: Any) -> None:
    t = sub.add_parser("train", help="behaviour-clone a policy on expert data")
    t.add_argument("--data", default=None, help="dataset written by `collect`")
    t.add_argument(
        "--env",
        default="oscillator",
        choices=envs.names(),
        help="without --data: the synthetic task, collected on the fly",
    )
    t.add_argument("--episodes", type=int, default=200)
    t.add_argument("--image-size", type=int, default=16)
    t.add_argument("--model", default="infuser", choices=MODELS)
    t.add_argument(
        "--pool",
        type=int,
        default=1,
        help="average-pool images by this factor inside the encoder (2: 64 -> 32 px)",
    )
    t.add_argument(
        "--widths",
        "--preset",  # its old name, which the experiment presets also used
        dest="widths",
        default="cpu",
        choices=("cpu", "paper"),
        help="the policy's widths: sized for 2 cores, or the paper's",
    )
    t.add_argument(
        "--interpolation", default="cubic", choices=("cubic", "linear", "rectilinear")
    )
    t.add_argument(
        "--memory",
        type=int,
        default=0,
        help="hybrid reset with memory: each interval passes this many numbers of "
        "its final latent on to the next (0: the paper's reset)",
    )
    t.add_argument(
        "--memory-cell",
        default="map",
        choices=MEMORY_CELLS,
        help="with --memory: how an interval makes the memory it passes on: a tanh "
        "map of its final latent, or a GRU cell's update of the memory it started "
        "with",
    )
    t.add_argument(
        "--stored-memory",
        action="store_true",
        help="with --memory: train each window's predecessor from the memory it "
        "last received rather than from zero, so the memory can carry a whole "
        "episode's history",
    )
    t.add_argument(
        "--chain",
        type=int,
        default=0,
        metavar="L",
        help="with --stored-memory: train on chains of L consecutive windows, "
        "the gradient through all of them (batch-size // L chains a step)",
    )
    t.add_argument(
        "--hidden",
        nargs="+",
        default=[],
        metavar="NAME",
        help="with --chain: privileged arrays of the data (e.g. ball_mass "
        "string_length) that a head on the memory learns to predict, beside the "
        "BC loss (training only)",
    )
    t.add_argument(
        "--hidden-weight",
        type=float,
        default=1e-2,
        help="with --hidden: the weight of the head's squared error",
    )
    t.add_argument("--T", type=int, default=2, help="control steps per image")
    t.add_argument("--batch-size", type=int, default=128)
    t.add_argument("--lr", type=float, default=1e-3, help="minimum learning rate")
    t.add_argument("--constant-lr", action="store_true")
    t.add_argument("--steps", type=int, default=2000)
    t.add_argument("--eval-every", type=int, default=200)
    t.add_argument("--checkpoint-every", type=int, default=500)
    t.add_argument("--seeds", type=int, default=3, help="ensemble members")
    t.add_argument(
        "--devices",
        type=int,
        default=None,
        help="split the ensemble and the batch over this many devices (default 1; "
        "with --processes, every process's)",
    )
    mh = t.add_argument_group(
        "several processes (jax.distributed): start one per host, each with the "
        "same arguments but its own --process-id"
    )
    mh.add_argument(
        "--coordinator", default=None, help="host:port where process 0 listens"
    )
    mh.add_argument("--processes", type=int, default=1)
    mh.add_argument("--process-id", type=int, default=0)
    t.add_argument("--seed", type=int, default=0)
    t.add_argument("--p-drop", type=float, default=0.0)
    t.add_argument("--stall-epochs", type=int, default=50)
    t.add_argument("--stop-epochs", type=int, default=100)
    t.add_argument("--out", required=True, help="run directory")
    t.add_argument("--resume", action="store_true")
    t.add_argument("--init-from", default=None, help="checkpoint to warm-start from")
    t.set_defaults(func=cmd_train)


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
    _add_option(c)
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


def _add_option(p: Any, which: str = "") -> None:
    p.add_argument(
        "--option",
        action="append",
        default=[],
        metavar="NAME=VALUE",
        help=f"an environment config field (repeatable), {which}e.g. "
        "proprio_in_stream=true for vbic",
    )


def _add_lerobot(sub: Any) -> None:
    ex = sub.add_parser("export", help="write a dataset in another format")
    e = ex.add_subparsers(dest="export_format", required=True).add_parser(
        "lerobot", help="a LeRobotDataset (v3), one frame per control step"
    )
    e.add_argument("--data", required=True, help="dataset written by `collect`")
    e.add_argument("--out", required=True, help="a new directory")
    e.add_argument("--repo-id", default="infuser/export")
    e.add_argument("--task", default=None, help="the frames' task text")
    e.set_defaults(func=cmd_export_lerobot)
    im = sub.add_parser("import", help="read a dataset of another format")
    i = im.add_subparsers(dest="import_format", required=True).add_parser(
        "lerobot", help="a LeRobotDataset (v3) in a local directory"
    )
    i.add_argument("--repo-dir", required=True)
    i.add_argument("--out", required=True, help="a new dataset directory")
    i.add_argument("--image-key", default="observation.image")
    i.add_argument(
        "--image-every",
        type=int,
        default=None,
        help="an image every k-th frame (default: the frames observation.camera_fresh "
        "marks, or every frame)",
    )
    i.add_argument(
        "--state-keys",
        default="observation.high_rate",
        help="comma-separated features that form the high-rate stream",
    )
    i.add_argument("--action-key", default="action")
    i.add_argument(
        "--binary",
        type=int,
        default=None,
        help="binary action dims, the last ones (default: from the action's names)",
    )
    i.set_defaults(func=cmd_import_lerobot)


def _add_eval(sub: Any) -> None:
    e = sub.add_parser("eval", help="closed-loop rollouts of a checkpoint")
    e.add_argument("--checkpoint", required=True)
    e.add_argument("--env", default="oscillator", choices=envs.names())
    e.add_argument("--T", type=int, default=2)
    e.add_argument("--p-drop", type=float, default=0.0)
    e.add_argument("--drop-mode", default="stale", choices=DROP_MODES)
    e.add_argument("--rollouts", type=int, default=20)
    e.add_argument("--seed", type=int, default=0)
    e.add_argument("--out", default=None)
    e.add_argument(
        "--video",
        type=int,
        default=0,
        metavar="K",
        help="write a GIF of the first K rollouts",
    )
    _add_option(e, "as the checkpoint's data was collected with, ")
    e.set_defaults(func=cmd_eval)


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


def _add_experiment(sub: Any) -> None:
    ex = sub.add_parser(
        "experiment", help="the paper's Throttled-BC / Dropped-BC grids and report"
    )
    es = ex.add_subparsers(dest="experiment_command", required=True)
    for name, func, text in (
        ("throttled", cmd_experiment_throttled, "train at T0, fine-tune at each T"),
        ("dropped", cmd_experiment_dropped, "fine-tune at p_drop 0.1, sweep p_drop"),
    ):
        g = es.add_parser(name, help=text)
        g.add_argument("--env", required=True, choices=envs.names())
        g.add_argument("--models", default="infuser,sb,masb,ndp")
        g.add_argument("--seeds", type=int, default=3)
        g.add_argument("--preset", default="cpu", help=", ".join(PRESETS))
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
        else:
            g.add_argument("--modes", default="stale,continue")
        g.set_defaults(func=func)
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
    dm = ds.add_parser(
        "memory",
        help="a checkpoint's memory across intervals: r_max with it and with it "
        "emptied at every image, and how much of the episode's hidden parameters "
        "a linear probe reads from it",
    )
    dm.add_argument("--checkpoint", required=True)
    dm.add_argument("--env", required=True, choices=envs.names())
    dm.add_argument("--T", type=int, default=2)
    _add_option(dm, "as the checkpoint's data was collected with, ")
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


def _add_demo(sub: Any) -> None:
    d = sub.add_parser("demo", help="collect, train and evaluate end to end")
    d.add_argument("--out", default="runs/demo")
    d.add_argument("--env", default="bic", choices=("bic", "oscillator"))
    d.add_argument("--model", default="infuser", choices=MODELS)
    d.add_argument("--episodes", type=int, default=200)
    d.add_argument("--steps", type=int, default=1500)
    d.add_argument("--seeds", type=int, default=1)
    d.add_argument("--finetune-steps", type=int, default=500)
    d.add_argument("--rollouts", type=int, default=20)
    d.set_defaults(func=cmd_demo)


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    try:
        args.func(args)
    except ValueError as e:
        console.print(f"[red]error:[/red] {e}")
        return 2
    except OSError as e:
        # A full disk or a lost mount: our writers name the file and what is
        # intact; a traceback would bury that.
        if e.errno not in (errno.ENOSPC, errno.EDQUOT, errno.EIO, errno.EROFS):
            raise
        console.print(f"[red]error:[/red] {e}")
        return 3
    return 0


if __name__ == "__main__":
    sys.exit(main())
