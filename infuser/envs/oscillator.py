"""A synthetic multi-rate task: steer a damped 2-D oscillator onto a goal.

The goal is visible only in the low-rate image (a green dot; the mass is the red
dot), while the mass's position and velocity arrive at the high rate. The expert is
analytic: it cancels the spring and damper and applies a critically damped PD law
towards the goal, using the privileged goal position.
"""

from __future__ import annotations

import dataclasses
from typing import Any

import gymnasium as gym
import numpy as np

from ..actions import ActionSpec
from .multirate import observation, observation_space


@dataclasses.dataclass(frozen=True)
class OscillatorConfig:
    image_size: int = 16
    T: int = 2  # control steps between images
    p_drop: float = 0.0
    N: int = 10  # high-rate samples per control step
    control_dt: float = 0.05
    max_steps: int = 60
    omega: float = 2.0  # natural frequency (rad/s)
    zeta: float = 0.1
    gain: float = 8.0  # acceleration per unit of action
    kp: float = 16.0
    kd: float = 8.0

    def __post_init__(self) -> None:
        if self.T < 1 or self.N < 1 or self.max_steps < 1 or self.image_size < 4:
            raise ValueError(
                "OscillatorConfig needs T, N, max_steps >= 1 and image_size >= 4, "
                f"got T={self.T}, N={self.N}, max_steps={self.max_steps}, "
                f"image_size={self.image_size}."
            )
        if not 0.0 <= self.p_drop < 1.0:
            raise ValueError(f"p_drop must be in [0, 1), got {self.p_drop}.")


def _blob(size: int, pos: np.ndarray) -> np.ndarray:
    centre = (pos + 1.0) / 2.0 * (size - 1)
    grid = np.arange(size)
    sigma = size / 16.0
    gy = np.exp(-((grid - centre[1]) ** 2) / (2 * sigma**2))
    gx = np.exp(-((grid - centre[0]) ** 2) / (2 * sigma**2))
    return np.outer(gy, gx)


class OscillatorEnv(gym.Env):
    """Observations hold the latest image (with a flag saying whether it is new and
    its timestamp) and the N high-rate samples since the previous step with their
    timestamps (at reset: N samples of history at rest, ending at t = 0).
    Privileged state goes in `info["privileged"]`."""

    metadata = {"render_modes": ["rgb_array"], "render_fps": 20}
    action_spec = ActionSpec(continuous=2)
    sensor_dim = 4
    action_dim = 2

    def __init__(self, config: OscillatorConfig = OscillatorConfig()):
        self.config = config
        self.observation_space = observation_space(config.image_size, config.N, 4)
        self.action_space = gym.spaces.Box(-1.0, 1.0, (2,), np.float32)
        self._rng = np.random.default_rng()
        self._p = np.zeros(2)
        self._v = np.zeros(2)
        self._goal = np.zeros(2)
        self._step = 0
        self._image = np.zeros((config.image_size, config.image_size, 3), np.uint8)
        self._image_t = 0.0

    @property
    def time(self) -> float:
        return self._step * self.config.control_dt

    def _render(self) -> np.ndarray:
        s = self.config.image_size
        img = np.zeros((s, s, 3))
        img[..., 0] = _blob(s, self._p)
        img[..., 1] = _blob(s, self._goal)
        return (np.clip(img, 0.0, 1.0) * 255).astype(np.uint8)

    def _info(self) -> dict[str, Any]:
        priv = {
            "position": self._p.copy(),
            "velocity": self._v.copy(),
            "goal": self._goal.copy(),
        }
        return {"privileged": priv, "step": self._step}

    def _obs(self, new_image: bool, xs: np.ndarray, ts: np.ndarray) -> dict[str, Any]:
        return observation(self._image, new_image, self._image_t, xs, ts)

    def reset(self, *, seed: int | None = None, options: dict | None = None):
        super().reset(seed=seed)
        if seed is not None:
            self._rng = np.random.default_rng(seed)
        self._p = self._rng.uniform(-0.8, 0.8, 2)
        self._v = np.zeros(2)
        self._goal = self._rng.uniform(-0.6, 0.6, 2)
        self._step = 0
        self._image = self._render()
        self._image_t = 0.0
        N = self.config.N
        x0 = np.repeat(np.concatenate([self._p, self._v])[None], N, axis=0)
        ts = (np.arange(N) - (N - 1)) * self.config.control_dt / N
        return self._obs(True, x0, ts), self._info()

    def _accel(self, p, v, u):
        c = self.config
        return -(c.omega**2) * p - 2 * c.zeta * c.omega * v + c.gain * u

    def step(self, action) -> tuple[dict[str, Any], float, bool, bool, dict]:
        c = self.config
        u = np.clip(np.asarray(action, np.float64).reshape(2), -1.0, 1.0)
        h = c.control_dt / c.N
        xs, ts = [], []
        for m in range(c.N):
            # RK4 on the linear oscillator with the action held over the step.
            p, v = self._p, self._v
            k1p, k1v = v, self._accel(p, v, u)
            k2p, k2v = v + h / 2 * k1v, self._accel(p + h / 2 * k1p, v + h / 2 * k1v, u)
            k3p, k3v = v + h / 2 * k2v, self._accel(p + h / 2 * k2p, v + h / 2 * k2v, u)
            k4p, k4v = v + h * k3v, self._accel(p + h * k3p, v + h * k3v, u)
            self._p = p + h / 6 * (k1p + 2 * k2p + 2 * k3p + k4p)
            self._v = v + h / 6 * (k1v + 2 * k2v + 2 * k3v + k4v)
            xs.append(np.concatenate([self._p, self._v]))
            ts.append(self.time + (m + 1) * h)
        self._step += 1
        new_image = False
        if self._step % c.T == 0 and self._rng.random() >= c.p_drop:
            self._image = self._render()
            self._image_t = self.time
            new_image = True
        reward = -float(np.linalg.norm(self._p - self._goal))
        truncated = self._step >= c.max_steps
        obs = self._obs(new_image, np.stack(xs), np.asarray(ts))
        return obs, reward, False, truncated, self._info()

    def expert(self, info: dict[str, Any]) -> np.ndarray:
        c = self.config
        priv = info["privileged"]
        p, v, g = priv["position"], priv["velocity"], priv["goal"]
        cancel = c.omega**2 * p + 2 * c.zeta * c.omega * v
        u = (cancel + c.kp * (g - p) - c.kd * v) / c.gain
        return np.clip(u, -1.0, 1.0).astype(np.float32)
