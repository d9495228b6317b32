"""A synthetic multi-rate task: steer a damped 2-D oscillator onto a goal.

The goal is visible only in the low-rate image (a green dot; the mass is the red
dot), while the mass's position and velocity arrive at the high rate. The expert is
analytic: it cancels the spring and damper and applies a critically damped PD law
towards the goal, using the privileged goal position.
"""

from __future__ import annotations

import dataclasses
from typing import Any, ClassVar

import numpy as np

from infuser.core.actions import ActionSpec
from infuser.sim.envs.multirate import MultiRateConfig, MultiRateEnv


@dataclasses.dataclass(frozen=True)
class OscillatorConfig(MultiRateConfig):
    image_size: int = 16
    max_steps: int = 60
    N: int = 10  # high-rate samples per control step
    control_dt: float = 0.05
    omega: float = 2.0  # natural frequency (rad/s)
    zeta: float = 0.1
    gain: float = 8.0  # acceleration per unit of action
    kp: float = 16.0
    kd: float = 8.0
    OBSERVED: ClassVar[tuple[str, ...]] = (*MultiRateConfig.OBSERVED, "N")

    def __post_init__(self) -> None:
        super().__post_init__()
        if self.N < 1:
            raise ValueError(f"OscillatorConfig needs N >= 1, got N={self.N}.")

    @property
    def samples_per_step(self) -> int:
        return self.N


def _blob(size: int, pos: np.ndarray) -> np.ndarray:
    centre = (pos + 1.0) / 2.0 * (size - 1)
    grid = np.arange(size)
    sigma = size / 16.0
    gy = np.exp(-((grid - centre[1]) ** 2) / (2 * sigma**2))
    gx = np.exp(-((grid - centre[0]) ** 2) / (2 * sigma**2))
    return np.outer(gy, gx)


class OscillatorEnv(MultiRateEnv):
    """The high-rate sample is the mass's position and velocity (n = 4); the
    reward is minus its distance to the goal."""

    metadata = {"render_modes": ["rgb_array"], "render_fps": 20}
    action_spec = ActionSpec(continuous=2)
    config: OscillatorConfig

    def __init__(self, config: OscillatorConfig = OscillatorConfig()):
        super().__init__(config, 4)
        self._p = np.zeros(2)
        self._v = np.zeros(2)
        self._goal = np.zeros(2)

    def _draw(self) -> np.ndarray:
        s = self.config.image_size
        img = np.zeros((s, s, 3))
        img[..., 0] = _blob(s, self._p)
        img[..., 1] = _blob(s, self._goal)
        return (np.clip(img, 0.0, 1.0) * 255).astype(np.uint8)

    def privileged(self) -> dict[str, Any]:
        return {
            "position": self._p.copy(),
            "velocity": self._v.copy(),
            "goal": self._goal.copy(),
        }

    def channels(self) -> tuple[tuple[str, str], ...]:
        return (
            ("position x", "position x"),
            ("position y", "position y"),
            ("velocity x", "velocity x (per s)"),
            ("velocity y", "velocity y (per s)"),
        )

    def _sample(self, out: np.ndarray) -> None:
        out[:2] = self._p
        out[2:] = self._v

    def _reset_task(self) -> None:
        self._p = self._rng.uniform(-0.8, 0.8, 2)
        self._v = np.zeros(2)
        self._goal = self._rng.uniform(-0.6, 0.6, 2)

    def _accel(self, p, v, u):
        c = self.config
        return -(c.omega**2) * p - 2 * c.zeta * c.omega * v + c.gain * u

    def _advance(self, action: np.ndarray, xs: np.ndarray) -> None:
        c = self.config
        u = np.clip(action, -1.0, 1.0)
        h = c.sample_dt
        for m in range(c.N):
            # RK4 on the linear oscillator with the action held over the step.
            p, v = self._p, self._v
            k1p, k1v = v, self._accel(p, v, u)
            k2p, k2v = v + h / 2 * k1v, self._accel(p + h / 2 * k1p, v + h / 2 * k1v, u)
            k3p, k3v = v + h / 2 * k2v, self._accel(p + h / 2 * k2p, v + h / 2 * k2v, u)
            k4p, k4v = v + h * k3v, self._accel(p + h * k3p, v + h * k3v, u)
            self._p = p + h / 6 * (k1p + 2 * k2p + 2 * k3p + k4p)
            self._v = v + h / 6 * (k1v + 2 * k2v + 2 * k3v + k4v)
            self._sample(xs[m])

    def _reward(self) -> tuple[float, bool]:
        return -float(np.linalg.norm(self._p - self._goal)), False

    def expert(self, info: dict[str, Any]) -> np.ndarray:
        c = self.config
        priv = info["privileged"]
        p, v, g = priv["position"], priv["velocity"], priv["goal"]
        cancel = c.omega**2 * p + 2 * c.zeta * c.omega * v
        u = (cancel + c.kp * (g - p) - c.kd * v) / c.gain
        return np.clip(u, -1.0, 1.0).astype(np.float32)
