"""Behaviour-cloning training of an ensemble of seeds in one jitted program.

Every seed is a member of a vmapped ensemble: one step updates all of them, each on
its own batch order, with its own learning-rate schedule and stall counters. The
schedule is the paper's: Adam with a triangular cyclical rate (max/min = 5, cycle =
8 epochs), the max decayed by 5 after `stall_epochs` without a new best training
loss, and a member stops after `stop_epochs`.

Data order comes from (seed, member, epoch) alone, and the checkpoint holds the
weights, optimiser state, step and schedule state, so a run resumed from a
checkpoint ends with the same weights as one that was never interrupted.
"""

from __future__ import annotations

import dataclasses
import json
import time
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import optax
from rich.progress import BarColumn, Progress, TextColumn, TimeElapsedColumn

from . import checkpoint as ckpt
from .config import PolicyConfig
from .loss import batch_loss
from .normalise import Normaliser
from .policies import AbstractPolicy, make_policy
from .streams import Episode, Windows, make_windows

CHECKPOINT = "checkpoint.ckpt"


@dataclasses.dataclass(frozen=True)
class TrainConfig:
    T: int
    batch_size: int = 128
    min_lr: float = 1e-3
    lr_ratio: float = 5.0
    cycle_epochs: float = 8.0
    constant_lr: bool = False
    stall_epochs: int = 50
    stop_epochs: int = 100
    max_steps: int = 10_000
    eval_every: int = 200
    checkpoint_every: int = 1_000
    seeds: int = 3
    seed: int = 0
    penalty_weight: float = 1e-4
    p_drop: float = 0.0
    test_fraction: float = 0.1

    def __post_init__(self) -> None:
        checks = {
            "T >= 1": self.T >= 1,
            "batch_size >= 1": self.batch_size >= 1,
            "seeds >= 1": self.seeds >= 1,
            "min_lr > 0": self.min_lr > 0,
            "lr_ratio >= 1": self.lr_ratio >= 1,
            "0 <= p_drop < 1": 0 <= self.p_drop < 1,
            "0 <= test_fraction < 1": 0 <= self.test_fraction < 1,
            "max_steps >= 1": self.max_steps >= 1,
        }
        bad = [k for k, ok in checks.items() if not ok]
        if bad:
            raise ValueError(f"TrainConfig needs {', '.join(bad)}; got {self}.")


def split_episodes(
    episodes: Sequence[Episode], test_fraction: float, seed: int
) -> tuple[list[Episode], list[Episode]]:
    """A train/test split by episode, fixed by the seed."""
    order = np.random.default_rng([seed, 7]).permutation(len(episodes))
    n_test = int(round(test_fraction * len(episodes)))
    if test_fraction > 0 and len(episodes) > 1:
        n_test = max(1, n_test)
    test = [episodes[i] for i in sorted(order[:n_test])]
    train = [episodes[i] for i in sorted(order[n_test:])]
    if not train:
        raise ValueError(f"No training episodes left from {len(episodes)} episodes.")
    return train, test


def make_ensemble(
    config: PolicyConfig, norm: Normaliser, seeds: int, seed: int
) -> AbstractPolicy:
    keys = jax.random.split(jax.random.key(seed), seeds)
    return eqx.filter_vmap(lambda k: make_policy(config, norm, key=k))(keys)


def member(ensemble: AbstractPolicy, i: int) -> AbstractPolicy:
    """One seed's policy out of a vmapped ensemble."""
    return jax.tree_util.tree_map(lambda a: a[i] if eqx.is_array(a) else a, ensemble)


_optimiser = optax.scale_by_adam()


@eqx.filter_jit
def _train_step(models, opt_state, lr, penalty_weight, image, tau, x, u):
    def one(model, state, lr, image, tau, x, u):
        loss, grads = eqx.filter_value_and_grad(batch_loss)(
            model, image, tau, x, u, penalty_weight=penalty_weight
        )
        updates, state = _optimiser.update(grads, state)
        updates = jax.tree_util.tree_map(lambda g: -lr * g, updates)
        return eqx.apply_updates(model, updates), state, loss

    return eqx.filter_vmap(one)(models, opt_state, lr, image, tau, x, u)


@eqx.filter_jit
def _eval_loss(models, image, tau, x, u):
    return eqx.filter_vmap(
        lambda m: batch_loss(m, image, tau, x, u, penalty_weight=0.0)
    )(models)


def evaluate_loss(
    models: AbstractPolicy, windows: Windows, chunk: int = 256
) -> np.ndarray:
    """Mean held-out BC loss of every ensemble member."""
    total = None
    for lo in range(0, len(windows), chunk):
        w = windows.take(np.arange(lo, min(lo + chunk, len(windows))))
        part = np.asarray(_eval_loss(models, w.image, w.tau, w.x, w.u)) * len(w)
        total = part if total is None else total + part
    assert total is not None
    return total / len(windows)


def _lr(cfg: TrainConfig, step: int, steps_per_epoch: int, max_lr: np.ndarray):
    if cfg.constant_lr:
        return np.full_like(max_lr, cfg.min_lr)
    cycle = cfg.cycle_epochs * steps_per_epoch
    pos = (step % cycle) / cycle
    tri = 1.0 - abs(2.0 * pos - 1.0)
    return cfg.min_lr + (max_lr - cfg.min_lr) * tri


def _batches(n: int, batch: int, seed: int, members: int, epoch: int) -> np.ndarray:
    """[steps, members, batch] indices: each member's own shuffle of the epoch."""
    steps = max(1, n // batch)
    b = min(batch, n)
    out = np.empty((steps, members, b), np.int64)
    for m in range(members):
        perm = np.random.default_rng([seed, m, epoch]).permutation(n)
        out[:, m] = perm[: steps * b].reshape(steps, b)
    return out


@dataclasses.dataclass
class _Schedule:
    max_lr: np.ndarray
    best: np.ndarray
    since_best: np.ndarray
    stopped: np.ndarray
    epoch_sum: np.ndarray
    epoch_steps: int

    def to_json(self) -> dict[str, Any]:
        return {
            k: (v.tolist() if isinstance(v, np.ndarray) else v)
            for k, v in dataclasses.asdict(self).items()
        }

    @staticmethod
    def from_json(d: dict[str, Any]) -> _Schedule:
        return _Schedule(
            max_lr=np.asarray(d["max_lr"], np.float64),
            best=np.asarray(d["best"], np.float64),
            since_best=np.asarray(d["since_best"], np.int64),
            stopped=np.asarray(d["stopped"], bool),
            epoch_sum=np.asarray(d["epoch_sum"], np.float64),
            epoch_steps=int(d["epoch_steps"]),
        )

    def end_epoch(self, cfg: TrainConfig) -> None:
        mean = self.epoch_sum / max(self.epoch_steps, 1)
        improved = mean < self.best
        self.best = np.where(improved, mean, self.best)
        self.since_best = np.where(improved, 0, self.since_best + 1)
        decay = (self.since_best > 0) & (self.since_best % cfg.stall_epochs == 0)
        self.max_lr = np.where(
            decay, np.maximum(self.max_lr / 5.0, cfg.min_lr), self.max_lr
        )
        self.stopped |= self.since_best >= cfg.stop_epochs
        self.epoch_sum = np.zeros_like(self.epoch_sum)
        self.epoch_steps = 0


def _save(run_dir: Path, models, opt_state, step, schedule, policy_cfg, cfg) -> None:
    header = {
        "kind": "train_state",
        "policy": policy_cfg.to_json(),
        "train": dataclasses.asdict(cfg),
        "ensemble": cfg.seeds,
        "step": step,
        "schedule": schedule.to_json(),
    }
    ckpt.save(run_dir / CHECKPOINT, header, (models, opt_state))


def _skeleton(policy_cfg: PolicyConfig, seeds: int):
    def build():
        norm = Normaliser.identity(
            policy_cfg.image_shape[2], policy_cfg.sensor_dim, policy_cfg.action
        )
        models = make_ensemble(policy_cfg, norm, seeds, 0)
        opt_state = eqx.filter_vmap(_optimiser.init)(eqx.filter(models, eqx.is_array))
        return models, opt_state

    return eqx.filter_eval_shape(build)


def load_train_state(path: str | Path):
    """(header, ensemble, optimiser state) from a training checkpoint."""
    header, payload = ckpt.read(path)
    if header.get("kind") != "train_state":
        raise ckpt.CheckpointError(f"{path} is not a training checkpoint.")
    try:
        policy_cfg = PolicyConfig.from_json(header["policy"])
    except (KeyError, TypeError, ValueError) as e:
        raise ckpt.CheckpointError(
            f"{path} has an invalid policy config: {e}"
        ) from None
    models, opt_state = ckpt.restore(payload, _skeleton(policy_cfg, header["ensemble"]))
    return header, models, opt_state


def load_policy(path: str | Path) -> tuple[AbstractPolicy, dict[str, Any]]:
    """The trained ensemble (index it with `member`) and the checkpoint's header."""
    header, models, _ = load_train_state(path)
    return models, header


def _truncate_metrics(path: Path, step: int) -> None:
    """Drop rows logged after the checkpoint we resume from; they will be redone."""
    if not path.exists():
        return
    rows = [r for r in path.read_text().splitlines() if r.strip()]
    kept = [r for r in rows if json.loads(r)["step"] <= step]
    path.write_text("".join(r + "\n" for r in kept))


def train(
    run_dir: str | Path,
    policy_cfg: PolicyConfig,
    cfg: TrainConfig,
    episodes: Sequence[Episode],
    *,
    resume: bool = False,
    init_from: str | Path | None = None,
    progress: bool = True,
) -> AbstractPolicy:
    """Train `cfg.seeds` members of `policy_cfg` on `episodes`; writes the checkpoint,
    `metrics.jsonl` and `config.json` under `run_dir` and returns the ensemble."""
    run_dir = Path(run_dir)
    run_dir.mkdir(parents=True, exist_ok=True)
    train_eps, test_eps = split_episodes(episodes, cfg.test_fraction, cfg.seed)
    base_windows = make_windows(train_eps, cfg.T)
    test_windows = make_windows(test_eps, cfg.T) if test_eps else None
    E = cfg.seeds

    step = 0
    if resume and (run_dir / CHECKPOINT).exists():
        header, models, opt_state = load_train_state(run_dir / CHECKPOINT)
        saved = PolicyConfig.from_json(header["policy"])
        if saved != policy_cfg or header["ensemble"] != E:
            raise ValueError(
                f"Cannot resume {run_dir}: its checkpoint has {header['ensemble']} "
                f"members of {saved}, this run asks for {E} of {policy_cfg}."
            )
        step = int(header["step"])
        schedule = _Schedule.from_json(header["schedule"])
        _truncate_metrics(run_dir / "metrics.jsonl", step)
    else:
        if init_from is not None:
            _, models, _ = load_train_state(init_from)
            got = jax.tree_util.tree_leaves(models)[0].shape[0]
            if got != E:
                raise ValueError(
                    f"Warm start from {init_from}: it has {got} members, "
                    f"this run trains {E}."
                )
        else:
            norm = Normaliser.fit(base_windows, policy_cfg.action)
            models = make_ensemble(policy_cfg, norm, E, cfg.seed)
        opt_state = eqx.filter_vmap(_optimiser.init)(eqx.filter(models, eqx.is_array))
        schedule = _Schedule(
            max_lr=np.full(E, cfg.min_lr * cfg.lr_ratio),
            best=np.full(E, np.inf),
            since_best=np.zeros(E, np.int64),
            stopped=np.zeros(E, bool),
            epoch_sum=np.zeros(E),
            epoch_steps=0,
        )
        ckpt.write_json_atomic(
            run_dir / "config.json",
            {"policy": policy_cfg.to_json(), "train": dataclasses.asdict(cfg)},
        )
        (run_dir / "metrics.jsonl").write_text("")

    n = len(base_windows)
    steps_per_epoch = max(1, n // cfg.batch_size)
    metrics = (run_dir / "metrics.jsonl").open("a")
    window_cache: dict[int, Windows] = {}

    def epoch_windows(epoch: int) -> Windows:
        if not cfg.p_drop:
            return base_windows
        if epoch not in window_cache:
            window_cache.clear()
            rng = np.random.default_rng([cfg.seed, 11, epoch])
            window_cache[epoch] = make_windows(
                train_eps, cfg.T, p_drop=cfg.p_drop, rng=rng
            )
        return window_cache[epoch]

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
        while step < cfg.max_steps and not schedule.stopped.all():
            epoch, within = divmod(step, steps_per_epoch)
            idx = _batches(n, cfg.batch_size, cfg.seed, E, epoch)[within]
            w = epoch_windows(epoch)
            lr = _lr(cfg, step, steps_per_epoch, schedule.max_lr)
            lr = np.where(schedule.stopped, 0.0, lr)
            models, opt_state, loss = _train_step(
                models,
                opt_state,
                jnp.asarray(lr, jnp.float32),
                cfg.penalty_weight,
                jnp.asarray(w.image[idx]),
                jnp.asarray(w.tau[idx]),
                jnp.asarray(w.x[idx]),
                jnp.asarray(w.u[idx]),
            )
            loss = np.asarray(loss, np.float64)
            if not np.all(np.isfinite(loss)):
                raise FloatingPointError(
                    f"Training loss became non-finite at step {step}: {loss.tolist()}."
                )
            step += 1
            schedule.epoch_sum += loss
            schedule.epoch_steps += 1
            if step % steps_per_epoch == 0:
                schedule.end_epoch(cfg)
            done = step >= cfg.max_steps or schedule.stopped.all()
            if step % cfg.eval_every == 0 or done:
                now = time.perf_counter()
                rate = (step - s_last) / max(now - t_last, 1e-9)
                t_last, s_last = now, step
                test = (
                    evaluate_loss(models, test_windows).tolist()
                    if test_windows is not None
                    else None
                )
                row = {
                    "step": step,
                    "epoch": step / steps_per_epoch,
                    "train_loss": loss.tolist(),
                    "test_loss": test,
                    "lr": lr.tolist(),
                    "steps_per_s": rate,
                }
                metrics.write(json.dumps(row) + "\n")
                metrics.flush()
                bar.update(task, rate=f"{rate:.1f}")
            if step % cfg.checkpoint_every == 0 or done:
                _save(run_dir, models, opt_state, step, schedule, policy_cfg, cfg)
            bar.update(
                task,
                completed=step,
                loss=f"{float(np.mean(loss)):.4g}",
                lr=f"{float(np.mean(lr)):.2g}",
            )
    metrics.close()
    return models
