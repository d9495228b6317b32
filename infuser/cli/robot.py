"""`infuser robot`: a simulated robot in its own process, driven through a
policy server in lock step or against the wall clock (infuser.deploy.robot)."""

from __future__ import annotations

import dataclasses
from pathlib import Path
from typing import Any

import numpy as np

from infuser.cli.common import add_option, console, eval_seeds
from infuser.learn.atomic import write_json_atomic
from infuser.sim import envs
from infuser.sim.envs.options import with_options


def cmd_robot(args) -> dict[str, Any]:
    from infuser.client import PolicyClient
    from infuser.deploy.robot import run_episode
    from infuser.sim.evaluate import summarise

    client = PolicyClient(args.server, token=args.token, safe=args.safe)
    if client.policy is None:
        raise SystemExit(f"No policy server at {args.server}.")
    info = client.policy
    env_name = args.env or info["env"]
    # The server's environment as its policy's data were collected, unless --env
    # names another.
    base = envs.default_config(env_name)
    if env_name == info["env"]:
        known = {f.name for f in dataclasses.fields(base)}
        base = dataclasses.replace(
            base, **{k: v for k, v in info["env_config"].items() if k in known}
        )
    cfg = with_options(base, args.option)
    cfg = dataclasses.replace(cfg, T=info["T"], image_size=info["image_shape"][0])

    def make_env():
        return envs.make(env_name, **dataclasses.asdict(cfg))

    seeds = eval_seeds(args, args.episodes)
    episodes = []
    with client:
        for i, s in enumerate(seeds):
            episodes.append(
                run_episode(
                    client, make_env, s, realtime=args.realtime, record=i < args.video
                )
            )
    rolls = [e.rollout for e in episodes]
    stats = summarise(rolls, envs.success_threshold(env_name))
    latency = np.concatenate([e.latency_s for e in episodes]) * 1e3
    result: dict[str, Any] = {
        "env": env_name,
        "server": args.server,
        "policy": info,
        "mode": "realtime" if args.realtime else "lockstep",
        **stats,
        "deadline_misses": int(sum(e.misses for e in episodes)),
        "safe_actions": int(sum(e.safe for e in episodes)),
        "latency_ms": {
            q: float(np.percentile(latency, p))
            for q, p in (("p50", 50), ("p99", 99), ("max", 100))
        },
        "episodes": [
            {
                **e.rollout.to_json(),
                "actions": np.asarray(e.actions).tolist(),
                "latency_ms": (np.asarray(e.latency_s) * 1e3).tolist(),
                "image_t": e.image_t,
            }
            for e in episodes
        ],
    }
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    write_json_atomic(out / "robot.json", result)
    console.print(
        f"{result['mode']}: r_max {stats['r_max_mean']:.3f}  success "
        f"{stats['success']:.2f} over {len(rolls)} episodes; action round trip p50 "
        f"{result['latency_ms']['p50']:.2f} ms, p99 {result['latency_ms']['p99']:.2f} "
        f"ms, max {result['latency_ms']['max']:.2f} ms; "
        f"{result['deadline_misses']} deadline misses",
        highlight=False,
    )
    frames = [e.frames for e in episodes if e.frames]
    if frames:
        from infuser.sim.video import write_video

        probe = make_env()
        path = write_video(out / "robot.gif", frames, cfg.control_dt, probe.channels())
        console.print(f"wrote {path}")
    return result


def add_parser(sub: Any) -> None:
    r = sub.add_parser("robot", help="drive a simulated robot through a policy server")
    r.add_argument("--server", required=True, help="ws://HOST:PORT")
    r.add_argument(
        "--env", default=None, choices=envs.names(), help="default: the server's"
    )
    r.add_argument("--token", default=None)
    r.add_argument("--episodes", type=int, default=20)
    r.add_argument("--seed", type=int, default=0)
    r.add_argument(
        "--grid-seeds", action="store_true", help="the grid's evaluation episodes"
    )
    r.add_argument(
        "--realtime",
        action="store_true",
        help="against the wall clock (default: lock step, waiting for each action)",
    )
    r.add_argument("--safe", default="hold", choices=("hold", "zero"))
    r.add_argument("--video", type=int, default=0, metavar="K")
    r.add_argument("--out", default="runs/robot")
    add_option(r, "beyond the server's environment, ")
    r.set_defaults(func=cmd_robot)
