"""What every environment here shares: the multi-rate observation, time, the
image schedule with its drops and the reset history (`MultiRateEnv`), and the
config fields behind them (`MultiRateConfig`). A task keeps only its physics,
reward and privileged state, the way dm_control splits Physics and Task.

The observation:

- `image` (H, W, 3) uint8: the latest delivered frame, `image_new` 1 if it arrived
  this step, `image_t` (1,) its timestamp;
- `x` (N, n) float32 and `x_t` (N,): the high-rate samples since the previous step
  with their timestamps.
"""

from __future__ import annotations

import dataclasses
from typing import Any, ClassVar

import gymnasium as gym
import mujoco
import numpy as np

from infuser.core.actions import ActionSpec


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


@dataclasses.dataclass(frozen=True)
class MultiRateConfig:
    """The fields every task's config shares. A task's config subclasses this
    (redeclaring a field to change its default) and says how long a control step
    is and how many high-rate samples it holds."""

    T: int = 2  # control steps between images
    p_drop: float = 0.0  # the probability that a scheduled image is dropped
    image_size: int = 64
    max_steps: int = 100
    jitter: float = 0.0  # timestamp jitter, as a fraction of the sample spacing
    # False: no image renders (the first frame stays black); the reward may still
    # render.
    render: bool = True
    # The fields that shape what a policy observes: a checkpoint runs only where
    # they are as its data were collected (infuser.experiment.provenance).
    OBSERVED: ClassVar[tuple[str, ...]] = ("image_size",)

    def __post_init__(self) -> None:
        c, name = self, type(self).__name__
        if c.T < 1 or c.image_size < 8 or c.max_steps < 1:
            raise ValueError(
                f"{name} needs T >= 1, image_size >= 8, max_steps >= 1; got "
                f"T={c.T}, image_size={c.image_size}, max_steps={c.max_steps}."
            )
        if not 0.0 <= c.p_drop < 1.0:
            raise ValueError(f"p_drop must be in [0, 1), got {c.p_drop}.")
        if not 0.0 <= c.jitter < 0.5:
            raise ValueError(f"jitter must be in [0, 0.5), got {c.jitter}.")

    @property
    def control_dt(self) -> float:
        raise NotImplementedError

    @property
    def samples_per_step(self) -> int:
        raise NotImplementedError

    @property
    def sample_dt(self) -> float:
        """The spacing of the high-rate samples."""
        return self.control_dt / self.samples_per_step


class MultiRateEnv(gym.Env):
    """A gymnasium environment with a low-rate image stream and a high-rate sensor
    stream. It owns time, the image schedule (every T control steps, each dropped
    with probability p_drop), the reset history (the first sample repeated, ending
    at t = 0, so every observation has the same shape) and the observation. A task
    subclass provides `_reset_task`, `_sample`, `_advance`, `_reward`, `_draw`,
    `privileged` and `channels`, and may refine `_action`. Privileged state lives in
    `info["privileged"]`, never in the observation."""

    action_spec: ClassVar[ActionSpec]

    def __init__(self, config: MultiRateConfig, sensor_dim: int):
        self.config = config
        self.sensor_dim = sensor_dim
        self.action_dim = self.action_spec.out_dim
        s = config.image_size
        self.observation_space = observation_space(
            s, config.samples_per_step, sensor_dim
        )
        self.action_space = gym.spaces.Box(-1.0, 1.0, (self.action_dim,), np.float32)
        self._rng = np.random.default_rng()
        self._step = 0
        self._image = np.zeros((s, s, 3), np.uint8)
        self._image_t = 0.0

    def channels(self) -> tuple[tuple[str, str], ...]:
        """Each high-rate channel as (group, name with its unit), for plots; a
        group's channels share a colour and a legend entry."""
        raise NotImplementedError

    @property
    def time(self) -> float:
        return self._step * self.config.control_dt

    # -- the task's part ---------------------------------------------------------

    def _reset_task(self) -> None:
        """Draw a new initial state from `self._rng`."""
        raise NotImplementedError

    def _sample(self, out: np.ndarray) -> None:
        """Write the high-rate sample of the present state into `out` (n,)."""
        raise NotImplementedError

    def _advance(self, action: np.ndarray, xs: np.ndarray) -> None:
        """Apply `action` for one control step, filling `xs` (N, n) with the
        samples taken along it."""
        raise NotImplementedError

    def _reward(self) -> tuple[float, bool]:
        """The reward of the step just taken, and whether the episode ended."""
        raise NotImplementedError

    def _draw(self) -> np.ndarray:
        """The camera's frame of the present state, (H, W, 3) uint8."""
        raise NotImplementedError

    def privileged(self) -> dict[str, Any]:
        raise NotImplementedError

    def _action(self, action: Any) -> np.ndarray:
        """The action as the task applies it; refuses a wrong shape or a non-finite
        value (a task may clip it further)."""
        a = np.asarray(action, np.float64)
        if a.size != self.action_dim:
            raise ValueError(
                f"action must have shape ({self.action_dim},), got shape {a.shape}."
            )
        a = a.reshape(self.action_dim)
        if not np.all(np.isfinite(a)):
            raise ValueError(f"action must be finite, got {action!r}.")
        return a

    # -- the shared part -----------------------------------------------------------

    def _render(self) -> np.ndarray:
        return self._draw() if self.config.render else self._image

    def _obs(self, new: bool, xs: np.ndarray, ts: np.ndarray) -> dict[str, Any]:
        return observation(self._image, new, self._image_t, xs, ts)

    def _info(self) -> dict[str, Any]:
        return {"privileged": self.privileged(), "step": self._step}

    def reset(self, *, seed: int | None = None, options: dict | None = None):
        super().reset(seed=seed)
        if seed is not None:
            self._rng = np.random.default_rng(seed)
        self._reset_task()
        self._step = 0
        c = self.config
        M = c.samples_per_step
        xs = np.empty((M, self.sensor_dim), np.float32)
        self._sample(xs[0])
        xs[1:] = xs[0]
        self._image = self._render()
        self._image_t = 0.0
        ts = (np.arange(M) - (M - 1)) * c.sample_dt
        return self._obs(True, xs, ts), self._info()

    def step(self, action):
        a = self._action(action)
        c = self.config
        M = c.samples_per_step
        xs = np.empty((M, self.sensor_dim), np.float32)
        # Before the physics: jittered stamps draw from the same generator as the
        # drops, in this order.
        ts = sample_times(self._step * M, M, c.sample_dt, c.jitter, self._rng)
        self._advance(a, xs)
        self._step += 1
        reward, terminated = self._reward()
        truncated = not terminated and self._step >= c.max_steps
        new = False
        if self._step % c.T == 0 and self._rng.random() >= c.p_drop:
            self._image = self._render()
            self._image_t = self.time
            new = True
        return self._obs(new, xs, ts), reward, terminated, truncated, self._info()

    def render(self):
        return self._render()
