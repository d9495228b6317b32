"""The report's figures: Throttled-BC and Dropped-BC against the paper, test
loss and closed-loop r_max along training."""

from __future__ import annotations

from collections.abc import Callable
from pathlib import Path
from typing import Any

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402

from infuser.core.config import (  # noqa: E402
    DELAY_SETTINGS,
    MODEL_NAMES,
    MODELS,
    SWEEP_MODES,
)
from infuser.experiment.presets import PROTOCOLS  # noqa: E402
from infuser.learn import runs  # noqa: E402
from infuser.report.paper import METRICS, PAPER  # noqa: E402


def save(fig: Any, title: str, path: Path) -> None:
    fig.suptitle(title)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def plot_throttled(env: str, res, path: Path) -> None:
    Ts = PROTOCOLS[env].Ts
    fig, axes = plt.subplots(1, 2, figsize=(9, 3.4))
    for ax, (key, label) in zip(axes, METRICS.items(), strict=True):
        for i, m in enumerate(MODELS):
            colour = f"C{i}"
            have = [T for T in Ts if T in res.get(m, {})]
            if have:
                mu = np.array([res[m][T][f"{key}_mean"] for T in have])
                sd = np.array([res[m][T][f"{key}_std"] for T in have])
                ax.errorbar(
                    have,
                    mu,
                    sd,
                    color=colour,
                    marker="o",
                    capsize=3,
                    label=f"{MODEL_NAMES[m]} (ours)",
                )
            if m in PAPER.get(env, {}).get(key, {}):
                pm = np.array([v[0] for v in PAPER[env][key][m]])
                ax.plot(
                    Ts,
                    pm,
                    color=colour,
                    ls="--",
                    alpha=0.5,
                    label=f"{MODEL_NAMES[m]} (paper)",
                )
        ax.set_xlabel("T (control steps per image)")
        ax.set_ylabel(label)
        ax.set_xticks(Ts)
    axes[0].legend(fontsize=6, ncol=2)
    save(fig, f"Throttled-BC, {env}", path)


def plot_dropped(env: str, res, path: Path) -> None:
    plot_sweep(
        res, SWEEP_MODES, "drop mode", "p_drop", "p_drop", f"Dropped-BC, {env}", path
    )


def plot_delayed(env: str, res, path: Path) -> None:
    plot_sweep(
        res,
        DELAY_SETTINGS,
        "images",
        "delay_ms",
        "image delay (ms)",
        f"Delayed-BC, {env}",
        path,
    )


def plot_dropped_paper(drops: dict[str, Any], titles: dict[str, str], path: Path):
    """The paper's Dropped-BC figure: one row per environment (`drops`: env ->
    its Dropped-BC points, in the paper's order), r_max and r_Σ, mean ± σ bands
    over seeds; `stale` solid as the paper runs it, `continue` dashed beside it, and
    `continue` on the fine-tune trained for it dotted.
    The paper draws its curves without numbers, so only ours are here."""
    fig, axes = plt.subplots(
        len(drops), 2, figsize=(9, 2.8 * len(drops)), squeeze=False
    )
    for r, (env, res) in enumerate(drops.items()):
        for c, (metric, label) in enumerate(METRICS.items()):
            ax = axes[r][c]
            for i, m in enumerate(MODELS):
                for mode, ls in zip(SWEEP_MODES, ("-", "--", ":"), strict=True):
                    rows = res.get(m, {}).get(mode)
                    if not rows:
                        continue
                    x = np.array([row["p_drop"] for row in rows])
                    vals = np.array(
                        [
                            [mm[f"{metric}_mean"] for mm in row["members"]]
                            for row in rows
                        ]
                    )
                    mu, sd = vals.mean(1), vals.std(1)
                    name = f"{MODEL_NAMES[m]} ({mode})"
                    ax.plot(x, mu, ls=ls, marker="o", ms=3, color=f"C{i}", label=name)
                    ax.fill_between(x, mu - sd, mu + sd, color=f"C{i}", alpha=0.15)
            if not res:
                ax.text(0.5, 0.5, "no run yet", ha="center", transform=ax.transAxes)
            ax.set_xlabel("p_drop")
            ax.set_ylabel(label)
            ax.set_title(titles[env], fontsize=9)
    drawn = [ax for ax in axes.flat if ax.get_legend_handles_labels()[0]]
    if drawn:
        drawn[0].legend(fontsize=6, ncol=2)
    save(fig, "Dropped-BC, each environment at its best preset", path)


def plot_sweep(res, modes, mode_name, key, x_label, title, path: Path) -> None:
    """r_max and r_sum (mean ± σ over seeds) of each model along a sweep over
    `key`, one row of panels per mode that ran."""
    modes = [m for m in modes if any(m in d for d in res.values())] or list(modes[:1])
    fig, axes = plt.subplots(len(modes), 2, figsize=(9, 3 * len(modes)), squeeze=False)
    for r, mode in enumerate(modes):
        for c, (metric, label) in enumerate(METRICS.items()):
            ax = axes[r][c]
            for i, m in enumerate(MODELS):
                rows = res.get(m, {}).get(mode)
                if not rows:
                    continue
                x = np.array([row[key] for row in rows])
                vals = np.array(
                    [[mm[f"{metric}_mean"] for mm in row["members"]] for row in rows]
                )
                mu, sd = vals.mean(1), vals.std(1)
                ax.plot(x, mu, marker="o", color=f"C{i}", label=MODEL_NAMES[m])
                ax.fill_between(x, mu - sd, mu + sd, color=f"C{i}", alpha=0.2)
            ax.set_xlabel(x_label)
            ax.set_ylabel(label)
            ax.set_title(f"{mode_name} {mode}", fontsize=9)
    axes[0][0].legend(fontsize=7)
    save(fig, title, path)


def plot_loss(env: str, grid: Path, path: Path) -> bool:
    def series(m: str, T: int) -> tuple[np.ndarray, np.ndarray] | None:
        rows = runs.read_jsonl(runs.throttled(grid, m, T) / runs.METRICS)
        rows = [r for r in rows if r.get("test_loss")]
        if not rows:
            return None
        return np.array([r["step"] for r in rows]), np.array(
            [r["test_loss"] for r in rows]
        )

    return _per_T(
        env,
        series,
        path,
        title=f"Throttled-BC test loss, {env}",
        xlabel="training step",
        ylabel="test loss (mean over seeds)",
        learning=False,
    )


def plot_learning(env: str, grid: Path, steps_t0: int, path: Path) -> bool:
    """Closed-loop r_max along training: the T0 run, then each fine-tune placed
    after the T0 steps it starts from, so training length is on the x axis."""
    T0 = PROTOCOLS[env].Ts[0]

    def series(m: str, T: int) -> tuple[np.ndarray, np.ndarray] | None:
        rows = runs.read_jsonl(runs.throttled(grid, m, T) / runs.EVALS)
        if not rows:
            return None
        rows = sorted(rows, key=lambda r: r["step"])
        offset = 0 if T == T0 else steps_t0
        return np.array([r["step"] + offset for r in rows]), np.array(
            [[mm["r_max_mean"] for mm in r["members"]] for r in rows]
        )

    return _per_T(
        env,
        series,
        path,
        title=f"Throttled-BC closed-loop r_max along training, {env}",
        xlabel="training steps (T0 + fine-tune)",
        ylabel="r_max (mean ± σ over seeds)",
        learning=True,
    )


def _per_T(
    env: str,
    series: Callable[[str, int], tuple[np.ndarray, np.ndarray] | None],
    path: Path,
    *,
    title: str,
    xlabel: str,
    ylabel: str,
    learning: bool,
) -> bool:
    """A panel per T and a line per model of `series` (steps, a value per seed at
    each): the test loss's seed mean on a log scale, or r_max's mean with its
    band of one sigma (`learning`). Whether any line was drawn."""
    Ts = PROTOCOLS[env].Ts
    fig, axes = plt.subplots(
        1, len(Ts), figsize=(3.2 * len(Ts), 3), squeeze=False, sharey=learning
    )
    drew = False
    for ax, T in zip(axes[0], Ts, strict=True):
        for i, m in enumerate(MODELS):
            got = series(m, T)
            if got is None:
                continue
            steps, vals = got
            mu = vals.mean(1)
            if learning:
                sd = vals.std(1)
                ax.plot(steps, mu, marker=".", color=f"C{i}", label=MODEL_NAMES[m])
                ax.fill_between(steps, mu - sd, mu + sd, color=f"C{i}", alpha=0.15)
            else:
                ax.plot(steps, mu, color=f"C{i}", label=MODEL_NAMES[m])
            drew = True
        ax.set_title(f"T = {T}", fontsize=9)
        ax.set_xlabel(xlabel)
        if not learning:
            ax.set_yscale("log")
    axes[0][0].set_ylabel(ylabel)
    if drew:
        axes[0][0].legend(fontsize=7)
    save(fig, title, path)
    return drew
