"""`infuser reference lerobot`: a policy trained by LeRobot's own trainer, rolled
out closed loop in our environment on the episodes `infuser eval` runs, the
reference our ACT is checked against (`infuser.lab.lerobot_policy`; the
[lerobot] extra's environment)."""

from __future__ import annotations

import dataclasses
import datetime
import json
import sys
import time
from pathlib import Path
from typing import Any

from infuser.cli.common import add_option, console, eval_seeds
from infuser.experiment.summary import machine
from infuser.learn.atomic import write_json_atomic
from infuser.sim import envs
from infuser.sim.envs.options import with_options
from infuser.sim.evaluate import summarise


def _trained(policy: Path) -> dict[str, Any]:
    """What LeRobot's trainer recorded beside the checkpoint: its steps, batch and
    the policy's chunking."""
    path = policy / "train_config.json"
    if not path.is_file():
        return {}
    cfg = json.loads(path.read_text())
    p = cfg.get("policy", {})
    keys = ("chunk_size", "n_action_steps", "temporal_ensemble_coeff", "dim_model")
    return {
        "steps": cfg.get("steps"),
        "batch_size": cfg.get("batch_size"),
        "policy": {k: p.get(k) for k in ("type", *keys)},
    }


def cmd_reference_lerobot(args) -> dict[str, Any]:
    try:
        from infuser.lab.lerobot_policy import LeRobotPolicy, lerobot_rollouts
    except ImportError as e:
        raise SystemExit(str(e)) from None
    policy = LeRobotPolicy(args.policy)
    cfg = dataclasses.replace(
        with_options(envs.default_config(args.env), args.option), T=args.T
    )

    def make_env() -> Any:
        return envs.make(args.env, **dataclasses.asdict(cfg))

    seeds = eval_seeds(args, args.rollouts)
    start = time.perf_counter()
    rolls = lerobot_rollouts(make_env, policy, seeds)
    took = time.perf_counter() - start
    stats: dict[str, Any] = dict(summarise(rolls, envs.success_threshold(args.env)))
    result = {
        "command": "infuser " + " ".join(sys.argv[1:]),
        "date": datetime.datetime.now(datetime.UTC).isoformat(timespec="seconds"),
        "machine": machine(),
        "env": args.env,
        "env_config": dataclasses.asdict(cfg),
        "T": args.T,
        "policy": str(args.policy),
        "trained": _trained(Path(args.policy)),
        "seconds": took,
        **stats,
        "per_rollout": [r.to_json() for r in rolls],
    }
    console.print(
        f"LeRobot policy: r_max {stats['r_max_mean']:.3f}  success "
        f"{stats['success']:.2f} over {len(rolls)} rollouts ({took:.0f} s)"
    )
    if args.out:
        write_json_atomic(Path(args.out), result)
        console.print(f"wrote {args.out}")
    return result


def add_parser(sub: Any) -> None:
    ref = sub.add_parser(
        "reference", help="run another project's policy in our environments"
    )
    r = ref.add_subparsers(dest="reference", required=True).add_parser(
        "lerobot",
        help="a LeRobot checkpoint (its pretrained_model directory), closed loop",
    )
    r.add_argument("--policy", required=True, help="the pretrained_model directory")
    r.add_argument("--env", required=True, choices=envs.names())
    r.add_argument("--T", type=int, required=True, help="control steps per image")
    r.add_argument("--rollouts", type=int, default=100)
    r.add_argument("--seed", type=int, default=0)
    r.add_argument(
        "--grid-seeds",
        action="store_true",
        help="the experiment grid's held-out episodes, as its final evaluations",
    )
    r.add_argument("--out", default=None, help="a JSON file for the result")
    add_option(r)
    r.set_defaults(func=cmd_reference_lerobot)
