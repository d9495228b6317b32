"""What a policy's memory across intervals holds, measured on closed-loop rollouts.

Two figures. The ablation: the same rollouts with every interval started from an
empty memory (as an episode's first is); if r_max does not fall, the policy does
not use its memory. The probe: a cross-validated ridge regression from the
memory an interval starts with to the episode's hidden parameters (vBiC's ball
mass and string length, which no single interval shows). Its held-out R² says how
much of them the memory has gathered by that interval: 1 is all, 0 no more than
their mean. And where the policy fails: its success within each quantile range of
every hidden parameter, which says whether failures gather where the memory has
least to go on (a light ball pulls least on the force-torque sensor).
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any

import numpy as np
from jaxtyping import Bool, Float

# The penalties the probe chooses from, per training row, on standardised memory:
# 16 or 128 numbers on about 100 episodes overfit under a fixed small one, and
# the inner cross-validation picks the one that predicts best on rows it has not
# fitted, per target.
RIDGES = (1e-4, 1e-3, 1e-2, 1e-1, 1.0, 10.0, 100.0)
FOLDS = 5


def probe_r2(
    memory: Float[np.ndarray, "E m"],
    targets: Float[np.ndarray, "E p"],
    *,
    folds: int = FOLDS,
    ridge: float | None = None,
) -> Float[np.ndarray, " p"]:
    """Held-out R² of each target column under a ridge regression from `memory`
    (one row per episode), over `folds` contiguous folds of the episodes. The
    features are standardised on each training fold (a constant one is left at
    zero) and the penalty is `ridge` times the number of training rows; None:
    chosen from `RIDGES` for each target by a `folds`-fold cross-validation within
    each training fold, so the held-out fold never informs its own penalty."""
    memory = np.asarray(memory, np.float64)
    targets = np.asarray(targets, np.float64)
    if memory.ndim != 2 or targets.ndim != 2 or len(memory) != len(targets):
        raise ValueError(
            f"probe_r2 takes memory [E, m] and targets [E, p] with the same E; got "
            f"{memory.shape} and {targets.shape}."
        )
    # The inner cross-validation splits each training fold `folds` ways again.
    least = folds if ridge is not None else folds * folds
    if folds < 2 or least > len(memory):
        raise ValueError(
            f"folds must be at least 2, and {len(memory)} episodes must number at "
            f"least folds (folds squared with the penalty chosen by inner "
            f"cross-validation); got {folds}."
        )
    if not (np.isfinite(memory).all() and np.isfinite(targets).all()):
        raise ValueError("probe_r2 takes finite memory and targets.")
    if ridge is None:
        predicted = np.empty_like(targets)
        for train, test in _folds(len(memory), folds):
            X, Y = memory[train], targets[train]
            sse = np.stack(
                [((Y - _cross_predict(X, Y, folds, r)) ** 2).sum(0) for r in RIDGES]
            )
            best = np.asarray(RIDGES)[np.argmin(sse, 0)]
            # One fit per penalty chosen, for the targets that chose it.
            for r in np.unique(best):
                cols = best == r
                predicted[np.ix_(test, cols)] = _ridge_predict(
                    X, Y[:, cols], memory[test], float(r)
                )
    else:
        predicted = _cross_predict(memory, targets, folds, ridge)
    residual = ((targets - predicted) ** 2).sum(0)
    total = ((targets - targets.mean(0)) ** 2).sum(0)
    return 1.0 - residual / np.where(total > 0, total, np.nan)


def _folds(n: int, folds: int) -> list[tuple[np.ndarray, np.ndarray]]:
    rows = np.arange(n)
    return [(np.setdiff1d(rows, test), test) for test in np.array_split(rows, folds)]


def _cross_predict(
    memory: np.ndarray, targets: np.ndarray, folds: int, ridge: float
) -> np.ndarray:
    predicted = np.empty_like(targets)
    for train, test in _folds(len(memory), folds):
        predicted[test] = _ridge_predict(
            memory[train], targets[train], memory[test], ridge
        )
    return predicted


def _ridge_predict(
    memory: np.ndarray, targets: np.ndarray, query: np.ndarray, ridge: float
) -> np.ndarray:
    mu, sd = memory.mean(0), memory.std(0)
    sd = np.where(sd > 1e-12, sd, np.inf)
    X = (memory - mu) / sd
    y_mu = targets.mean(0)
    A = X.T @ X + ridge * len(memory) * np.eye(X.shape[1])
    w = np.linalg.solve(A, X.T @ (targets - y_mu))
    return ((query - mu) / sd) @ w + y_mu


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


def success_by_quantile(
    values: Float[np.ndarray, " E"], success: Bool[np.ndarray, " E"], bins: int = 4
) -> list[dict[str, float]]:
    """The share of successes in each of `bins` runs of the episodes sorted by
    `values`, of equal count (the first runs one longer where `bins` does not
    divide the episodes): [{"low", "high", "episodes", "success"}], low and high
    the run's least and greatest value."""
    values = np.asarray(values, np.float64)
    ok = np.asarray(success, bool)
    if values.ndim != 1 or ok.shape != values.shape:
        raise ValueError(
            f"success_by_quantile takes values [E] and success [E]; got "
            f"{values.shape} and {ok.shape}."
        )
    if bins < 1 or len(values) < bins:
        raise ValueError(
            f"success_by_quantile needs 1 <= bins <= episodes; got {bins} bins "
            f"for {len(values)} episodes."
        )
    if not np.isfinite(values).all():
        raise ValueError("success_by_quantile takes finite values.")
    order = np.argsort(values, kind="stable")
    out = []
    for part in np.array_split(order, bins):
        out.append(
            {
                "low": float(values[part].min()),
                "high": float(values[part].max()),
                "episodes": len(part),
                "success": float(ok[part].mean()),
            }
        )
    return out
