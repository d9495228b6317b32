"""`infuser demo`: collect, train and evaluate end to end."""

from __future__ import annotations

from pathlib import Path
from typing import Any

from infuser.cli.common import console
from infuser.core.config import MODELS
from infuser.learn import runs
from infuser.learn.atomic import write_json_atomic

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
    from infuser.cli import build_parser  # the package imports this module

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


def add_parser(sub: Any) -> None:
    _add_demo(sub)
