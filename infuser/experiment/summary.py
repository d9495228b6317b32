"""What a grid's figures are made of: the final evaluation's summary, the
model and drop-mode names a command takes, and the machine a result ran on."""

from __future__ import annotations

import os
import platform
from collections.abc import Sequence
from typing import Any

import numpy as np

from infuser.core.config import MODELS, SWEEP_MODES


def final_summary(members: list[dict[str, float]]) -> dict[str, Any]:
    """Per seed: r_max and r_sum over its rollouts with their standard errors;
    across seeds: the mean, sigma, and the standard error of the mean (from the
    seeds' own standard errors)."""
    out: dict[str, Any] = {
        "rollouts_per_seed": int(members[0]["rollouts"]),
        "success": [m["success"] for m in members],
    }
    for k in ("r_max", "r_sum"):
        means = np.array([m[f"{k}_mean"] for m in members])
        se = np.array([m[f"{k}_std"] / np.sqrt(m["rollouts"]) for m in members])
        out[f"{k}_per_seed"] = means.tolist()
        out[f"{k}_se_per_seed"] = se.tolist()
        out[f"{k}_mean"] = float(means.mean())
        out[f"{k}_std"] = float(means.std())
        out[f"{k}_se"] = float(np.sqrt(np.sum(se**2)) / len(se))
    return out


def parse_models(text: str) -> list[str]:
    models = [m.strip() for m in text.split(",") if m.strip()]
    _check_models(models)
    return models


def check_drop_modes(modes: Sequence[str]) -> None:
    bad = [m for m in modes if m not in SWEEP_MODES]
    if bad or not modes:
        raise ValueError(
            f"Unknown drop modes {bad or list(modes)}; expected some of "
            f"{', '.join(SWEEP_MODES)}."
        )


def _check_models(models: list[str]) -> None:
    bad = [m for m in models if m not in MODELS]
    if bad or not models:
        raise ValueError(f"Unknown models {bad}; expected some of {', '.join(MODELS)}.")


def machine() -> str:
    return f"{platform.machine()}, {platform.system()}, {_cores()} cores"


def _cores() -> int:
    return len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else 1
