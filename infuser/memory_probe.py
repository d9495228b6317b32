"""What a policy's memory across intervals holds, measured on closed-loop rollouts.

Two figures. The ablation: the same rollouts with every interval started from an
empty memory (as an episode's first is); if r_max does not fall, the policy does
not use its memory. The probe: a cross-validated ridge regression from the
memory an interval starts with to the episode's hidden parameters (vBiC's ball
mass and string length, which no single interval shows). Its held-out R² says how
much of them the memory has gathered by that interval: 1 is all, 0 no more than
their mean.
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any

import numpy as np
from jaxtyping import Float

# The privileged parameters an environment draws per episode and shows in no
# single interval.
HIDDEN = {"vbic": ("ball_mass", "string_length")}

# The probe's penalty, per training row, on standardised memory.
RIDGE = 1e-2


def probe_r2(
    memory: Float[np.ndarray, "E m"],
    targets: Float[np.ndarray, "E p"],
    *,
    folds: int = 5,
    ridge: float = RIDGE,
) -> Float[np.ndarray, " p"]:
    """Held-out R² of each target column under a ridge regression from `memory`
    (one row per episode), over `folds` contiguous folds of the episodes. The
    features are standardised on each training fold (a constant one is left at
    zero) and the penalty is `ridge` times the number of training rows."""
    memory = np.asarray(memory, np.float64)
    targets = np.asarray(targets, np.float64)
    if memory.ndim != 2 or targets.ndim != 2 or len(memory) != len(targets):
        raise ValueError(
            f"probe_r2 takes memory [E, m] and targets [E, p] with the same E; got "
            f"{memory.shape} and {targets.shape}."
        )
    if not 2 <= folds <= len(memory):
        raise ValueError(
            f"folds must be in [2, {len(memory)}] for {len(memory)} episodes; got "
            f"{folds}."
        )
    if not (np.isfinite(memory).all() and np.isfinite(targets).all()):
        raise ValueError("probe_r2 takes finite memory and targets.")
    predicted = np.empty_like(targets)
    for test in np.array_split(np.arange(len(memory)), folds):
        train = np.setdiff1d(np.arange(len(memory)), test)
        mu, sd = memory[train].mean(0), memory[train].std(0)
        sd = np.where(sd > 1e-12, sd, np.inf)
        X = (memory[train] - mu) / sd
        y_mu = targets[train].mean(0)
        A = X.T @ X + ridge * len(train) * np.eye(X.shape[1])
        w = np.linalg.solve(A, X.T @ (targets[train] - y_mu))
        predicted[test] = ((memory[test] - mu) / sd) @ w + y_mu
    residual = ((targets - predicted) ** 2).sum(0)
    total = ((targets - targets.mean(0)) ** 2).sum(0)
    return 1.0 - residual / np.where(total > 0, total, np.nan)


def interval_memories(
    frames: Sequence[Sequence[dict[str, Any]]], T: int, intervals: Sequence[int]
) -> dict[int, tuple[np.ndarray, np.ndarray]]:
    """For each interval index j: the rollouts that reached it (their indices) and
    the memory each started interval j from (its frame at control step j * T)."""
    out = {}
    for j in intervals:
        which = [b for b, f in enumerate(frames) if len(f) > j * T]
        if which:
            out[j] = (
                np.asarray(which),
                np.stack([frames[b][j * T]["memory"] for b in which]),
            )
    return out
