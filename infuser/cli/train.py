"""`infuser train`: behaviour-clone a policy on a dataset."""

from __future__ import annotations

import dataclasses
import time
from pathlib import Path
from typing import Any

import jax
import numpy as np

from infuser.cli.common import console
from infuser.core.actions import ActionSpec
from infuser.core.config import (
    MEMORY_CELLS,
    MODELS,
    ndp_stable_substeps,
    policy_preset,
)
from infuser.core.streams import hidden_width
from infuser.experiment.provenance import env_record
from infuser.learn import runs
from infuser.learn.config import TrainConfig
from infuser.learn.loop import train
from infuser.learn.sharding import initialize, is_writer
from infuser.sim import envs
from infuser.sim.data import (
    DatasetError,
    collect_episodes,
    load_episodes,
)
from infuser.sim.data.dataset import metadata


def _episodes(args):
    """Training episodes: a collected dataset (--data), or the synthetic task
    collected on the fly (--env oscillator); and the environment they came from
    (`provenance.env_record`; None for a dataset that does not say)."""
    t = time.perf_counter()
    if args.data:
        try:
            eps = load_episodes(args.data)
            meta = metadata(args.data)
        except DatasetError as e:
            raise SystemExit(str(e)) from None
        source = f"dataset {args.data}"
        env = (
            env_record(meta["env"], meta["env_config"])
            if "env" in meta and "env_config" in meta
            else None
        )
    elif args.env == "oscillator":
        cfg = dataclasses.replace(
            envs.default_config("oscillator"), image_size=args.image_size
        )
        eps = collect_episodes("oscillator", cfg, args.episodes, seed=args.seed)
        source = "the oscillator expert"
        env = env_record("oscillator", cfg)
    else:
        raise SystemExit(
            f"Train on {args.env} from a dataset: `infuser collect --env {args.env} "
            "--out DIR`, then `infuser train --data DIR`."
        )
    console.print(
        f"loaded {len(eps)} episodes ({sum(e.num_steps for e in eps)} control steps) "
        f"from {source} in {time.perf_counter() - t:.1f}s"
    )
    return eps, env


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
    eps, env = _episodes(args)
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
        precision=args.precision,
        stall_epochs=args.stall_epochs,
        stop_epochs=args.stop_epochs,
        stored_memory=args.stored_memory,
        chain=args.chain,
        hidden=tuple(args.hidden),
        hidden_weight=args.hidden_weight if args.hidden else 0.0,
    )
    out = Path(args.out)
    t = time.perf_counter()
    train(out, pc, tc, eps, resume=args.resume, init_from=args.init_from, env=env)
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
    t.add_argument(
        "--precision",
        default="fp32",
        choices=("auto", "fp32", "bf16"),
        help="the encoder's convolutions: bf16 with float32 sums, or auto: bf16 "
        "where the device computes it natively",
    )
    t.add_argument("--stall-epochs", type=int, default=50)
    t.add_argument("--stop-epochs", type=int, default=100)
    t.add_argument("--out", required=True, help="run directory")
    t.add_argument("--resume", action="store_true")
    t.add_argument("--init-from", default=None, help="checkpoint to warm-start from")
    t.set_defaults(func=cmd_train)


def add_parser(sub: Any) -> None:
    _add_train(sub)
