"""Rollout videos: the image the policy holds beside its high-rate stream, with
image arrivals marked."""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path
from typing import Any

import imageio.v2 as imageio
import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402


def write_video(
    path: str | Path,
    rollouts: list[list[dict[str, Any]]],
    control_dt: float,
    channels: Sequence[tuple[str, str]] = (),
) -> Path:
    """One GIF, one row per rollout: the held image (red frame on arrival) and the
    high-rate samples so far, with a dashed line at every image arrival.
    `channels`: each channel's (group, name with unit), as the environment's
    `channels()` gives them; a group's channels share a colour and a legend
    entry."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    rows = len(rollouts)
    length = max(len(r) for r in rollouts)
    fig, axes = plt.subplots(
        rows,
        2,
        figsize=(6, 2.4 * rows),
        squeeze=False,
        gridspec_kw={"width_ratios": [1, 2]},
    )
    frames: list[Any] = []
    for k in range(length):
        for r, roll in enumerate(rollouts):
            ax_img, ax_x = axes[r]
            ax_img.clear()
            ax_x.clear()
            step = roll[min(k, len(roll) - 1)]
            ax_img.imshow(step["image"], interpolation="nearest")
            ax_img.set_xticks([])
            ax_img.set_yticks([])
            color = "red" if step["image_new"] and k < len(roll) else "0.6"
            for spine in ax_img.spines.values():
                spine.set_edgecolor(color)
                spine.set_linewidth(3)
            seen = roll[: min(k, len(roll) - 1) + 1]
            t = np.concatenate([s["x_t"] for s in seen])
            x = np.concatenate([s["x"] for s in seen])
            _plot_channels(ax_x, t, x, channels)
            for j, s in enumerate(seen):
                if s["image_new"]:
                    ax_x.axvline(j * control_dt, color="red", ls="--", lw=0.6)
            ax_x.set_xlim(0, length * control_dt)
            ax_x.set_xlabel("t (s); red dashes: an image arrives", fontsize=7)
            ax_x.tick_params(labelsize=7)
            if r == 0 and channels:
                ax_x.legend(fontsize=5, loc="upper left", ncol=2, framealpha=0.6)
        fig.tight_layout()
        fig.canvas.draw()
        rgba = fig.canvas.buffer_rgba()  # type: ignore[attr-defined]
        frames.append(np.asarray(rgba)[..., :3].copy())
    plt.close(fig)
    imageio.mimsave(path, frames, duration=control_dt * 1000 * 2, loop=0)
    return path


def _plot_channels(
    ax: Any, t: np.ndarray, x: np.ndarray, channels: Sequence[tuple[str, str]]
) -> None:
    if not channels:
        ax.plot(t, x, lw=0.8)
        return
    groups = list(dict.fromkeys(g for g, _ in channels))
    colours = plt.get_cmap("tab10" if len(groups) <= 10 else "tab20")
    for i, (group, name) in enumerate(channels):
        first = channels.index(next(c for c in channels if c[0] == group)) == i
        alone = sum(g == group for g, _ in channels) == 1
        label = (name if alone else group) if first else None
        ax.plot(t, x[:, i], lw=0.8, color=colours(groups.index(group)), label=label)


def write_frames(path: str | Path, frames: list[tuple[str, np.ndarray]]) -> Path:
    """One PNG of titled frames side by side."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fig, axes = plt.subplots(1, len(frames), figsize=(3 * len(frames), 3.3))
    for ax, (title, image) in zip(np.atleast_1d(axes), frames, strict=True):
        ax.imshow(image)
        ax.set_title(title, fontsize=9)
        ax.axis("off")
    fig.tight_layout()
    fig.savefig(path, dpi=100)
    plt.close(fig)
    return path


def checkpoint_gif(
    path: str | Path,
    checkpoint: str | Path,
    env: str,
    env_config: dict[str, Any],
    rollouts: int,
) -> Path:
    """Roll out the first member of a checkpoint on the video seeds and write the
    GIF: evaluation and video in one call, for reports and the CLI."""
    from infuser.sim import seeds as seed_ranges
    from infuser.sim.envs import make
    from infuser.sim.evaluate import evaluate_checkpoint

    [(_, frames)] = evaluate_checkpoint(
        checkpoint,
        env,
        env_config,
        seed_ranges.seeds(seed_ranges.VIDEO, rollouts),
        members=[0],
        record=rollouts,
    )
    probe = make(env, **{**env_config, "render": False})
    return write_video(path, frames, probe.config.control_dt, probe.channels())
