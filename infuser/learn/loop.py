"""Behaviour-cloning training of an ensemble of seeds in one jitted program.

Every seed is a member of a vmapped ensemble: one step updates all of them, each on
its own batch order, with its own learning-rate schedule and stall counters. The
schedule is the paper's: Adam with a triangular cyclical rate (max/min = 5, cycle =
8 epochs), the max decayed by 5 after `stall_epochs` without a new best training
loss, and a member stops after `stop_epochs`. With `stop_on="test"` the same rule
watches the held-out loss at every evaluation instead, and `max_seconds` bounds a
run's training time; the checkpoint header says why a run stopped early. An optional
final anneal (`anneal`) decays the rate over the end of the run, by steps or by the
time budget, whichever is further along.

Each member's images go through the encoder as one batched NHWC convolution call
(the members unrolled), the rest of the loss is vmapped over members, images are
pooled once when the training set is built, and the next batch is gathered on the
host while the device runs the current step.

A policy with memory trains each window after its predecessor, which starts from
zero memory or, with `stored_memory`, from the memory it last received; `chain`
trains chains of consecutive windows instead, the gradient through all of them.

Data order comes from (seed, member, epoch) alone, and the checkpoint holds the
weights, optimiser state, step and schedule state, so a run resumed from a
checkpoint ends with the same weights as one that was never interrupted.
"""

from __future__ import annotations

import dataclasses
import time
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
from rich.progress import BarColumn, Progress, TextColumn, TimeElapsedColumn

from infuser.core.config import PolicyConfig
from infuser.core.normalise import Normaliser
from infuser.core.policies import AbstractPolicy
from infuser.core.streams import Episode, Windows, make_windows
from infuser.learn import checkpoint as ckpt
from infuser.learn import runs
from infuser.learn.atomic import write_json_atomic
from infuser.learn.chain import chain_loss
from infuser.learn.config import TrainConfig
from infuser.learn.ensemble import checked_header, make_ensemble, untrained
from infuser.learn.feed import _Feed, split_episodes
from infuser.learn.heldout import _held_out, _held_out_loss
from infuser.learn.precision import resolve as resolve_precision
from infuser.learn.schedule import _in_evaluations, _lr, _Schedule, _why_stopped
from infuser.learn.sharding import (
    agree,
    is_writer,
    make_mesh,
    put_members,
    to_host,
)
from infuser.learn.step import _init_optimiser, _train_step, ensemble_loss


def _save(
    run_dir: Path, models, opt_state, step, schedule, policy_cfg, cfg, stop, env
) -> None:
    header = {
        "stop": stop,
        "env": env,
        "kind": "train_state",
        "policy": policy_cfg.to_json(),
        "train": dataclasses.asdict(cfg),
        "ensemble": cfg.seeds,
        "step": step,
        "schedule": schedule.to_json(),
    }
    state = to_host((models, opt_state))
    if is_writer():
        ckpt.save(run_dir / runs.CHECKPOINT, header, state)


def load_train_state(path: str | Path):
    """(header, ensemble, optimiser state) from a training checkpoint."""
    header, payload = ckpt.read(path)
    policy_cfg = checked_header(path, header)

    def build():
        models = untrained(policy_cfg, header["ensemble"])
        return models, _init_optimiser(eqx.filter(models, eqx.is_array))

    models, opt_state = ckpt.restore(payload, eqx.filter_eval_shape(build))
    return header, models, opt_state


def train(
    run_dir: str | Path,
    policy_cfg: PolicyConfig,
    cfg: TrainConfig,
    episodes: Sequence[Episode],
    *,
    resume: bool = False,
    init_from: str | Path | None = None,
    progress: bool = True,
    env: Mapping[str, Any] | None = None,
) -> AbstractPolicy:
    """Train `cfg.seeds` members of `policy_cfg` on `episodes`; writes the checkpoint,
    `metrics.jsonl` and `config.json` under `run_dir` and returns the ensemble.
    `env`: the environment the episodes came from and its config
    (`experiment.provenance.env_record`), recorded in the checkpoint's header so
    that evaluation builds that environment."""
    run_dir = Path(run_dir)
    run_dir.mkdir(parents=True, exist_ok=True)
    policy_cfg = _with_precision(run_dir, policy_cfg, cfg, resume)
    train_eps, test_eps = split_episodes(episodes, cfg.test_fraction, cfg.seed)
    if cfg.stop_on == "test" and not test_eps:
        raise ValueError(
            "stop_on='test' needs held-out episodes: set test_fraction > 0 and "
            f"give more than one episode (got {len(episodes)})."
        )
    ahead, delay = policy_cfg.actions_ahead, cfg.delay
    base_windows = make_windows(
        train_eps, cfg.T, hidden=cfg.hidden, ahead=ahead, delay=delay
    )
    test_windows = (
        make_windows(test_eps, cfg.T, ahead=ahead, delay=delay) if test_eps else None
    )
    width = 0 if base_windows.hidden is None else base_windows.hidden.shape[1]
    if policy_cfg.hidden != width:
        raise ValueError(
            f"The policy's head reads {policy_cfg.hidden} hidden parameters "
            f"(PolicyConfig.hidden), but TrainConfig.hidden {cfg.hidden} holds "
            f"{width} numbers a window."
        )

    if cfg.stored_memory and policy_cfg.memory == 0:
        raise ValueError(
            "stored_memory needs a policy with memory (PolicyConfig.memory > 0)."
        )
    if cfg.stretch and (policy_cfg.memory or policy_cfg.actions_ahead):
        # A stretched window runs on past its interval, so the memory it passes
        # on would be read past the next image.
        raise ValueError(
            "TrainConfig.stretch (continue-mode windows) needs a policy without "
            f"memory or actions ahead; got memory={policy_cfg.memory}, "
            f"actions_ahead={policy_cfg.actions_ahead}."
        )
    if resume and (run_dir / runs.CHECKPOINT).exists():
        models, opt_state, step, schedule = _resumed(run_dir, policy_cfg, cfg)
    else:
        models, opt_state, schedule = _fresh(
            run_dir, policy_cfg, cfg, base_windows, init_from, env
        )
        step = 0
    mesh = None
    if cfg.devices > 1:
        mesh = make_mesh(cfg.devices, cfg.seeds, min(cfg.per_step, len(base_windows)))
        models, opt_state = put_members((models, opt_state), mesh)
    test_arrays = None if test_windows is None else _held_out(models, test_windows)
    feed = _Feed(cfg, policy_cfg, train_eps, base_windows, mesh)
    # A jax Partial is compared by its function and weight, so a grid's repeated
    # calls of train() (one per tracked evaluation) reuse the compiled step,
    # where a functools.partial is a new static argument, compiled again.
    loss_of: Any = (
        jax.tree_util.Partial(chain_loss, hidden_weight=cfg.hidden_weight)
        if cfg.chain
        else ensemble_loss
    )
    if step:
        feed.resume_received(run_dir / runs.RECEIVED, step, models)
    steps_per_epoch = feed.steps_per_epoch
    sample_key = jax.random.key(cfg.seed + 1_000_003)

    bar = Progress(
        TextColumn("[bold]{task.description}"),
        BarColumn(),
        TextColumn("{task.completed}/{task.total}"),
        TextColumn("loss {task.fields[loss]}"),
        TextColumn("lr {task.fields[lr]}"),
        TextColumn("{task.fields[rate]} steps/s"),
        TimeElapsedColumn(),
        disable=not progress,
        transient=False,
    )
    t_last, s_last = time.perf_counter(), step
    with bar:
        task = bar.add_task(
            f"train {policy_cfg.model} T={cfg.T}",
            total=cfg.max_steps,
            completed=step,
            loss="-",
            lr="-",
            rate="-",
        )
        # The stall/stop spans in epochs, as counts of held-out readings.
        held_out_rule = (
            _in_evaluations(cfg.stall_epochs, steps_per_epoch, cfg.eval_every),
            _in_evaluations(cfg.stop_epochs, steps_per_epoch, cfg.eval_every),
        )
        batch = feed.batch(step)
        while _why_stopped(cfg, schedule, step) is None and step < cfg.max_steps:
            t_step = time.perf_counter()
            lr = _lr(cfg, step, steps_per_epoch, schedule.max_lr, schedule.seconds)
            lr = np.where(schedule.stopped, 0.0, lr)
            lr_in = np.asarray(lr, np.float32)
            models, opt_state, loss, received = _train_step(
                models,
                opt_state,
                jnp.asarray(lr_in) if mesh is None else put_members(lr_in, mesh),
                cfg.penalty_weight,
                *batch,
                loss=loss_of,
                # A loss that samples (ACT's CVAE) draws from this, per step, so
                # a resumed run draws the same; the others ignore it. Chains are
                # for policies with memory, whose losses never sample.
                key=None if cfg.chain else jax.random.fold_in(sample_key, step),
            )
            # The step runs asynchronously: gather the next batch meanwhile. With
            # stored memory that batch starts from what this step's windows
            # received, so it waits for the step: a resumed run, whose memory is
            # saved after each step, then gathers the very same batches.
            feed.store(step, received)
            if step + 1 < cfg.max_steps:
                batch = feed.batch(step + 1)
            loss = np.asarray(to_host(loss), np.float64)
            if not np.all(np.isfinite(loss)):
                raise FloatingPointError(
                    f"Training loss became non-finite at step {step}: {loss.tolist()}."
                )
            step += 1
            schedule.seconds += agree(time.perf_counter() - t_step)
            schedule.epoch_sum += loss
            schedule.epoch_steps += 1
            if step % steps_per_epoch == 0:
                schedule.end_epoch(cfg)
            done = (
                step >= cfg.max_steps or _why_stopped(cfg, schedule, step) is not None
            )
            if step % cfg.eval_every == 0 or done:
                now = time.perf_counter()
                rate = (step - s_last) / max(now - t_last, 1e-9)
                t_last, s_last = now, step
                test = (
                    _held_out_loss(
                        models, test_arrays, 256, mesh, chained=cfg.stored_memory
                    ).tolist()
                    if test_arrays is not None
                    else None
                )
                if cfg.stop_on == "test" and test is not None:
                    schedule.observe(np.asarray(test), *held_out_rule, cfg.min_lr)
                row = {
                    "step": step,
                    "epoch": step / steps_per_epoch,
                    "train_loss": loss.tolist(),
                    "test_loss": test,
                    "lr": lr.tolist(),
                    "steps_per_s": rate,
                }
                if is_writer():
                    runs.append_jsonl(run_dir / runs.METRICS, row)
                bar.update(task, rate=f"{rate:.1f}")
            # A held-out reading may just have stopped the run: save it now.
            stop = _why_stopped(cfg, schedule, step)
            if step % cfg.checkpoint_every == 0 or done or stop is not None:
                # The stored memory first: a checkpoint never points past it.
                feed.save_received(run_dir / runs.RECEIVED, step)
                _save(
                    run_dir,
                    models,
                    opt_state,
                    step,
                    schedule,
                    policy_cfg,
                    cfg,
                    stop,
                    env,
                )
            bar.update(
                task,
                completed=step,
                loss=f"{float(np.mean(loss)):.4g}",
                lr=f"{float(np.mean(lr)):.2g}",
            )
    return to_host(models) if jax.process_count() > 1 else models


def _with_precision(
    run_dir: Path, policy_cfg: PolicyConfig, cfg: TrainConfig, resume: bool
) -> PolicyConfig:
    """`policy_cfg` with the encoder precision TrainConfig.precision comes to here
    (a resumed "auto" run keeps its checkpoint's), said on start-up."""
    path = run_dir / runs.CHECKPOINT
    if cfg.precision == "auto" and resume and path.exists():
        saved = PolicyConfig.from_json(ckpt.read(path)[0]["policy"])
        precision, why = saved.encoder.precision, "auto: as the run began"
    else:
        precision, why = resolve_precision(cfg.precision)
    if is_writer():
        print(f"{run_dir}: encoder precision {precision} ({why})", flush=True)
    encoder = dataclasses.replace(policy_cfg.encoder, precision=precision)
    return dataclasses.replace(policy_cfg, encoder=encoder)


def _recast(models: AbstractPolicy, policy_cfg: PolicyConfig, E: int):
    """Warm-started weights in `policy_cfg`'s skeleton: its static settings (the
    encoder's precision) instead of those the weights were trained with."""
    skeleton = eqx.filter_eval_shape(lambda: untrained(policy_cfg, E))
    leaves = jax.tree_util.tree_leaves(models)
    return jax.tree_util.tree_unflatten(jax.tree_util.tree_structure(skeleton), leaves)


def _resumed(
    run_dir: Path, policy_cfg: PolicyConfig, cfg: TrainConfig
) -> tuple[AbstractPolicy, Any, int, _Schedule]:
    """Weights, optimiser, step and schedule from the run's own checkpoint."""
    header, models, opt_state = load_train_state(run_dir / runs.CHECKPOINT)
    saved = PolicyConfig.from_json(header["policy"])
    if saved != policy_cfg or header["ensemble"] != cfg.seeds:
        raise ValueError(
            f"Cannot resume {run_dir}: its checkpoint has {header['ensemble']} "
            f"members of {saved}, this run asks for {cfg.seeds} of {policy_cfg}."
        )
    step = int(header["step"])
    # Rows logged after the checkpoint are redone from it.
    if is_writer():
        runs.keep_jsonl(run_dir / runs.METRICS, lambda r: r["step"] <= step)
    return models, opt_state, step, _Schedule.from_json(header["schedule"])


def _fresh(
    run_dir: Path,
    policy_cfg: PolicyConfig,
    cfg: TrainConfig,
    windows: Windows,
    init_from: str | Path | None,
    env: Mapping[str, Any] | None,
) -> tuple[AbstractPolicy, Any, _Schedule]:
    """A new run: new or warm-started weights, a fresh optimiser and schedule, and
    the run's config and empty metrics written."""
    E = cfg.seeds
    if init_from is not None:
        _, models, _ = load_train_state(init_from)
        got = jax.tree_util.tree_leaves(models)[0].shape[0]
        if got != E:
            raise ValueError(
                f"Warm start from {init_from}: it has {got} members, "
                f"this run trains {E}."
            )
        models = _recast(models, policy_cfg, E)
    else:
        models = make_ensemble(
            policy_cfg, Normaliser.fit(windows, policy_cfg.action), E, cfg.seed
        )
    opt_state = _init_optimiser(eqx.filter(models, eqx.is_array))
    schedule = _Schedule(
        max_lr=np.full(E, cfg.min_lr * cfg.lr_ratio),
        best=np.full(E, np.inf),
        since_best=np.zeros(E, np.int64),
        stopped=np.zeros(E, bool),
        epoch_sum=np.zeros(E),
        epoch_steps=0,
    )
    if is_writer():
        write_json_atomic(
            run_dir / runs.CONFIG,
            {
                "policy": policy_cfg.to_json(),
                "train": dataclasses.asdict(cfg),
                "env": env,
            },
        )
        runs.write_jsonl(run_dir / runs.METRICS, [])
    return models, opt_state, schedule
