"""The multi-rate observation every environment here emits.

- `image` (H, W, 3) uint8: the latest delivered frame, `image_new` 1 if it arrived
  this step, `image_t` (1,) its timestamp;
- `x` (N, n) float32 and `x_t` (N,): the high-rate samples since the previous step
  with their timestamps.
"""

from __future__ import annotations

from typing import Any

import gymnasium as gym
import mujoco
import numpy as np


class PhysicsError(RuntimeError):
    """The simulation went unstable: MuJoCo found NaN, inf or huge values in the
    state or its acceleration (and reset the state, which would otherwise pass
    silently), or the state is not finite."""


_UNSTABLE = (
    mujoco.mjtWarning.mjWARN_BADQPOS,
    mujoco.mjtWarning.mjWARN_BADQVEL,
    mujoco.mjtWarning.mjWARN_BADQACC,
)


def instabilities(data: mujoco.MjData) -> int:
    """How many times MuJoCo has flagged this data as unstable since its reset."""
    return sum(int(data.warning[w].number) for w in _UNSTABLE)


def check_stable(data: mujoco.MjData, before: int) -> None:
    """Raise PhysicsError if MuJoCo flagged instability since `before` (a count
    from `instabilities`) or the state is not finite."""
    if instabilities(data) > before or not (
        np.all(np.isfinite(data.qpos)) and np.all(np.isfinite(data.qvel))
    ):
        raise PhysicsError(
            f"the simulation went unstable at t={data.time:.4f} s (NaN, inf or huge "
            "values in the state or its acceleration)"
        )


def observation_space(image_size: int, N: int, n: int) -> gym.spaces.Dict:
    s = image_size
    return gym.spaces.Dict(
        {
            "image": gym.spaces.Box(0, 255, (s, s, 3), np.uint8),
            "image_new": gym.spaces.Discrete(2),
            "image_t": gym.spaces.Box(-np.inf, np.inf, (1,), np.float64),
            "x": gym.spaces.Box(-np.inf, np.inf, (N, n), np.float32),
            "x_t": gym.spaces.Box(-np.inf, np.inf, (N,), np.float64),
        }
    )


def observation(
    image: np.ndarray, new: bool, image_t: float, xs: np.ndarray, ts: np.ndarray
) -> dict[str, Any]:
    """A fresh observation dict (the image is copied: callers keep what they get)."""
    return {
        "image": image.copy(),
        "image_new": int(new),
        "image_t": np.array([image_t]),
        "x": np.asarray(xs, np.float32),
        "x_t": np.asarray(ts, np.float64),
    }


def sample_times(
    k0: int, N: int, h: float, jitter: float, rng: np.random.Generator
) -> np.ndarray:
    """Timestamps of physics steps k0+1..k0+N (h apart), jittered by up to
    `jitter * h` if asked."""
    t = (k0 + 1 + np.arange(N)) * h
    if jitter:
        end = t[-1]
        t = t + rng.uniform(-1, 1, t.shape) * jitter * h
        # The step's last sample is what its action sees: never stamp it later.
        t[-1] = min(t[-1], end)
    return t


def check_config(config) -> None:
    """The fields every multi-rate environment config shares, checked alike."""
    c, name = config, type(config).__name__
    if c.T < 1 or c.image_size < 8 or c.max_steps < 1:
        raise ValueError(
            f"{name} needs T >= 1, image_size >= 8, max_steps >= 1; got "
            f"T={c.T}, image_size={c.image_size}, max_steps={c.max_steps}."
        )
    if not 0.0 <= c.p_drop < 1.0:
        raise ValueError(f"p_drop must be in [0, 1), got {c.p_drop}.")
    if not 0.0 <= c.jitter < 0.5:
        raise ValueError(f"jitter must be in [0, 0.5), got {c.jitter}.")
