"""The learning-rate schedule and the stall/stop rule."""

from __future__ import annotations

import dataclasses
from typing import Any

import numpy as np

from infuser.learn.config import TrainConfig

ANNEAL_FLOOR = 0.02


def _anneal(cfg: TrainConfig, step: int, seconds: float) -> float:
    if cfg.anneal == 0:
        return 1.0
    progress = step / (cfg.total_steps or cfg.max_steps)
    if cfg.max_seconds is not None:
        progress = max(progress, seconds / cfg.max_seconds)
    into = min(1.0, (progress - (1.0 - cfg.anneal)) / cfg.anneal)
    if into <= 0:
        return 1.0
    return ANNEAL_FLOOR + (1.0 - ANNEAL_FLOOR) * 0.5 * (1.0 + np.cos(np.pi * into))


def _lr(
    cfg: TrainConfig,
    step: int,
    steps_per_epoch: int,
    max_lr: np.ndarray,
    seconds: float = 0.0,
):
    scale = _anneal(cfg, step, seconds)
    if cfg.constant_lr:
        return np.full_like(max_lr, cfg.min_lr * scale)
    cycle = cfg.cycle_epochs * steps_per_epoch
    pos = (step % cycle) / cycle
    tri = 1.0 - abs(2.0 * pos - 1.0)
    return (cfg.min_lr + (max_lr - cfg.min_lr) * tri) * scale


@dataclasses.dataclass
class _Schedule:
    max_lr: np.ndarray
    best: np.ndarray
    since_best: np.ndarray
    stopped: np.ndarray
    epoch_sum: np.ndarray
    epoch_steps: int
    seconds: float = 0.0  # training wall time over every invocation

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
            seconds=float(d.get("seconds", 0.0)),
        )

    def observe(self, loss: np.ndarray, stall: int, stop: int, min_lr: float) -> None:
        """One reading of the watched loss: a member that has not improved on its
        best for `stall` readings has its max rate cut by 5, and stops after
        `stop`."""
        improved = loss < self.best
        self.best = np.where(improved, loss, self.best)
        self.since_best = np.where(improved, 0, self.since_best + 1)
        decay = (self.since_best > 0) & (self.since_best % stall == 0)
        self.max_lr = np.where(
            decay, np.maximum(self.max_lr / 5.0, min_lr), self.max_lr
        )
        self.stopped |= self.since_best >= stop

    def end_epoch(self, cfg: TrainConfig) -> None:
        if cfg.stop_on == "train":
            mean = self.epoch_sum / max(self.epoch_steps, 1)
            self.observe(mean, cfg.stall_epochs, cfg.stop_epochs, cfg.min_lr)
        self.epoch_sum = np.zeros_like(self.epoch_sum)
        self.epoch_steps = 0


def _in_evaluations(epochs: int, steps_per_epoch: int, eval_every: int) -> int:
    """A span of epochs as a count of held-out evaluations (at least one)."""
    return max(1, round(epochs * steps_per_epoch / eval_every))


def _why_stopped(cfg: TrainConfig, schedule: _Schedule, step: int) -> str | None:
    if schedule.stopped.all():
        return (
            f"every member's {cfg.stop_on} loss went {cfg.stop_epochs} epochs "
            f"without a new best (step {step})"
        )
    if cfg.max_seconds is not None and schedule.seconds >= cfg.max_seconds:
        return f"wall-clock budget of {cfg.max_seconds:.0f} s spent (step {step})"
    return None


def stop_reason(header: dict[str, Any]) -> str | None:
    """Why a run stopped before its step limit, from its checkpoint header; None
    while it has not."""
    return header.get("stop")
