"""The online runtime: timestamped messages in, actions out, for a real control loop.

    ctrl = Controller(policy, control_dt=0.02, image_period=2)
    ctrl.image(t, pixels); ctrl.sensor(t, values); ...; u = ctrl.action(t)

`action(t)` uses only messages stamped at or before t. A new image restarts the
control interval at the next action (tau = 0 there). When an image is due (every
`image_period` control steps) and has not come, "stale" restarts the interval on the
last image as if it were new (the paper's policy), and "continue" keeps integrating
the latent from where it is, as a throttled interval would.
"""

from __future__ import annotations

from typing import Literal

import jax
import jax.numpy as jnp
import numpy as np

from .policies import (
    AbstractPolicy,
    OnlineState,
    online_restart,
    online_start,
    online_step,
)

DropMode = Literal["stale", "continue"]

_ORDER = (
    "{kind} message at t={t} is not after the previous {what} at t={prev}; "
    "timestamps must be strictly increasing."
)
_SHAPE = "{kind} message: expected shape {want}, got {got}."
_NAN = "sensor message at t={t} has NaN or inf values; it was rejected."


class Controller:
    def __init__(
        self,
        policy: AbstractPolicy,
        *,
        control_dt: float,
        image_period: int,
        drop_mode: DropMode = "stale",
    ):
        if drop_mode not in ("stale", "continue"):
            raise ValueError(
                f"drop_mode must be 'stale' or 'continue', got {drop_mode!r}."
            )
        if control_dt <= 0 or image_period < 1:
            raise ValueError(
                "control_dt must be > 0 and image_period >= 1, got "
                f"{control_dt} and {image_period}."
            )
        self.policy = policy
        # The weights are closed over, so they are compiled in as constants and a
        # call passes only the latent and the new samples: a fraction of the
        # dispatch cost of passing the whole module.
        self._start = jax.jit(lambda image, x0: online_start(policy, image, x0))
        self._restart = jax.jit(lambda z_s, x0: online_restart(policy, z_s, x0))
        self._step = jax.jit(lambda carry, tau, x: online_step(policy, carry, tau, x))
        self.control_dt = float(control_dt)
        self.image_period = int(image_period)
        self.drop_mode: DropMode = drop_mode
        # Timestamps closer than this count as the same instant (float round-off).
        self._eps = 1e-6 * self.control_dt
        self.reset()

    def reset(self) -> None:
        """Forget every message and latent (start of a new episode)."""
        self._carry: OnlineState | None = None
        self._pending: np.ndarray | None = None
        self._last_image_t = -np.inf
        self._last_sensor_t = -np.inf
        self._last_action_t = -np.inf
        self._last_x: np.ndarray | None = None
        self._buffer_t: list[float] = []
        self._buffer_x: list[np.ndarray] = []
        self._interval_t0 = 0.0

    def image(self, t: float, pixels) -> None:
        shape = tuple(self.policy.config.image_shape)
        pixels = np.asarray(pixels)
        if pixels.shape != shape:
            raise ValueError(_SHAPE.format(kind="image", want=shape, got=pixels.shape))
        if not t > self._last_image_t:
            raise ValueError(
                _ORDER.format(kind="image", t=t, what="image", prev=self._last_image_t)
            )
        self._last_image_t = float(t)
        self._pending = pixels

    def sensor(self, t: float, values) -> None:
        n = self.policy.config.sensor_dim
        values = np.asarray(values, np.float32)
        if values.shape != (n,):
            raise ValueError(_SHAPE.format(kind="sensor", want=(n,), got=values.shape))
        for prev, what in (
            (self._last_sensor_t, "sensor"),
            (self._last_action_t, "action"),
        ):
            if not t > prev:
                raise ValueError(
                    _ORDER.format(kind="sensor", t=t, what=what, prev=prev)
                )
        if not np.all(np.isfinite(values)):
            raise ValueError(_NAN.format(t=t))
        self._last_sensor_t = float(t)
        self._buffer_t.append(float(t))
        self._buffer_x.append(values)

    def _latest_x(self) -> np.ndarray:
        if self._buffer_x:
            return self._buffer_x[-1]
        assert self._last_x is not None
        return self._last_x

    def _begin(self, t: float, pixels: np.ndarray | None) -> np.ndarray:
        x0 = jnp.asarray(self._latest_x())
        if pixels is not None:
            self._carry, raw = self._start(jnp.asarray(pixels), x0)
        else:
            assert self._carry is not None
            self._carry, raw = self._restart(self._carry.z_s, x0)
        self._interval_t0 = t
        return np.asarray(raw)

    def _advance(self, t: float) -> np.ndarray:
        assert self._carry is not None
        ts = list(self._buffer_t)
        xs = list(self._buffer_x)
        if not ts or ts[-1] < t - self._eps:
            # Zero-order hold up to now: the last value is the best causal estimate.
            ts.append(t)
            xs.append(self._latest_x())
        tau = (np.asarray(ts, np.float64) - self._interval_t0) / self.control_dt
        self._carry, raw = self._step(
            self._carry,
            jnp.asarray(tau, jnp.float32),
            jnp.asarray(np.stack(xs)),
        )
        return np.asarray(raw)

    def raw_action(self, t: float) -> np.ndarray:
        """The raw policy output at time t (normalised; binary dims as logits)."""
        t = float(t)
        if not t > self._last_action_t:
            raise ValueError(
                _ORDER.format(
                    kind="action", t=t, what="action", prev=self._last_action_t
                )
            )
        if self._carry is None and self._pending is None:
            raise ValueError(
                "action() before any image: the policy needs one to start."
            )
        if self._last_x is None and not self._buffer_x:
            raise ValueError("action() before any sensor message.")
        if self._buffer_t and self._buffer_t[-1] > t + self._eps:
            raise ValueError(
                f"action at t={t} but a sensor sample at t={self._buffer_t[-1]} is "
                "already buffered; ask for actions in time order."
            )
        due = self._carry is not None and (t - self._interval_t0) >= (
            self.image_period * self.control_dt - self._eps
        )
        if self._pending is not None and self._last_image_t <= t + self._eps:
            raw = self._begin(t, self._pending)
            self._pending = None
        elif due and self.drop_mode == "stale":
            raw = self._begin(t, None)
        else:
            raw = self._advance(t)
        self._last_x = self._latest_x()
        self._buffer_t.clear()
        self._buffer_x.clear()
        self._last_action_t = t
        return raw

    def action(self, t: float) -> np.ndarray:
        """u(t) in the environment's units (binary dimensions as 0/1)."""
        return self.policy.norm.action(self.raw_action(t), self.policy.config.action)
