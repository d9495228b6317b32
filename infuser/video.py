"""Rollout videos: the image the policy holds beside its high-rate stream, with
image arrivals marked."""

from __future__ import annotations

from pathlib import Path
from typing import Any

import imageio.v2 as imageio
import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402


def write_video(
    path: str | Path, rollouts: list[list[dict[str, Any]]], control_dt: float
) -> Path:
    """One GIF, one row per rollout: the held image (red frame on arrival) and the
    high-rate samples so far, with a dashed line at every image arrival."""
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
            ax_x.plot(t, x, lw=0.8)
            for j, s in enumerate(seen):
                if s["image_new"]:
                    ax_x.axvline(j * control_dt, color="red", ls="--", lw=0.6)
            ax_x.set_xlim(0, length * control_dt)
            ax_x.set_xlabel("t (s)")
            ax_x.tick_params(labelsize=7)
        fig.tight_layout()
        fig.canvas.draw()
        rgba = fig.canvas.buffer_rgba()  # type: ignore[attr-defined]
        frames.append(np.asarray(rgba)[..., :3].copy())
    plt.close(fig)
    imageio.mimsave(path, frames, duration=control_dt * 1000 * 2, loop=0)
    return path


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
    from . import seeds as seed_ranges
    from .envs import make
    from .evaluate import evaluate_checkpoint

    [(_, frames)] = evaluate_checkpoint(
        checkpoint,
        env,
        env_config,
        seed_ranges.seeds(seed_ranges.VIDEO, rollouts),
        members=[0],
        record=rollouts,
    )
    return write_video(path, frames, make(env, **env_config).config.control_dt)
