"""The online runtime: timestamped messages in, actions out, for a real control loop.

    ctrl = Controller(policy, control_dt=0.02, image_period=2)
    ctrl.image(t, pixels); ctrl.sensor(t, values); ...; u = ctrl.action(t)

`action(t)` uses only messages stamped at or before t. A new image restarts the
control interval at the next action (tau = 0 there). When an image is due (every
`image_period` control steps) and has not come, "stale" restarts the interval on the
last image as if it were new (the paper's policy), and "continue" keeps integrating
the latent from where it is, as a throttled interval would. With a policy trained
with memory (`PolicyConfig.memory`), every restart after the first also takes what
the interval before passes on; `reset` forgets it.

Late sensor samples. On a real loop a sample can arrive after an action later than
its stamp (sensor latency). Such a sample cannot change the path already integrated,
so it is not refused: it is counted (`late_samples`), and if it is newer than every
sample seen so far it becomes the held value: the start of the zero-order hold at
the next action when no newer sample has come, and x0 of the next interval. A late
sample older than one already seen is superseded and only counted
(`superseded_samples`). A sample stamped after the last action but not after the
previous sample is out of order within the open interval and is refused.

Every message is checked before it touches any state, so a refused message changes
nothing: timestamps must be finite, pixels and values finite, shapes the policy's.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np

from infuser.core.config import DROP_MODES, DropMode
from infuser.core.policies import (
    AbstractPolicy,
    OnlineState,
    embed,
    online_memory,
    online_restart,
    online_start,
    online_step,
)

_ORDER = (
    "{kind} message at t={t} is not after the previous {what} at t={prev}; "
    "timestamps must be strictly increasing."
)
_SHAPE = "{kind} message: expected shape {want}, got {got}."
_NAN = "{kind} message at t={t} has NaN or inf values; it was rejected."


def _stamp(kind: str, t) -> float:
    try:
        t = float(t)
    except (TypeError, ValueError):
        raise ValueError(
            f"{kind} message: the timestamp should be a number, got {t!r}."
        ) from None
    if not np.isfinite(t):
        raise ValueError(
            f"{kind} message at t={t}: timestamps must be finite; it was rejected."
        )
    return t


def _check_values(kind: str, t: float, a: np.ndarray) -> None:
    if a.dtype == np.bool_ or not (
        np.issubdtype(a.dtype, np.integer) or np.issubdtype(a.dtype, np.floating)
    ):
        raise ValueError(
            f"{kind} message at t={t}: values should be integers or floats, got "
            f"dtype {a.dtype}."
        )
    if np.issubdtype(a.dtype, np.floating) and not np.all(np.isfinite(a)):
        raise ValueError(_NAN.format(kind=kind, t=t))


class Controller:
    def __init__(
        self,
        policy: AbstractPolicy,
        *,
        control_dt: float,
        image_period: int,
        drop_mode: DropMode = "stale",
    ):
        if drop_mode not in DROP_MODES:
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
        # A later interval begins with the memory the one before passes on (the
        # hybrid reset with memory; nothing without PolicyConfig.memory).
        self._next_image = jax.jit(
            lambda carry, image, x0: online_restart(
                policy, embed(policy, image), x0, online_memory(policy, carry)
            )
        )
        self._restart = jax.jit(
            lambda carry, x0: online_restart(
                policy, carry.z_s, x0, online_memory(policy, carry)
            )
        )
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
        self.late_samples = 0
        self.superseded_samples = 0

    def image(self, t: float, pixels) -> None:
        t = _stamp("image", t)
        shape = tuple(self.policy.config.image_shape)
        pixels = np.asarray(pixels)
        if pixels.shape != shape:
            raise ValueError(_SHAPE.format(kind="image", want=shape, got=pixels.shape))
        _check_values("image", t, pixels)
        if not t > self._last_image_t:
            raise ValueError(
                _ORDER.format(kind="image", t=t, what="image", prev=self._last_image_t)
            )
        self._last_image_t = t
        self._pending = pixels

    def sensor(self, t: float, values) -> None:
        t = _stamp("sensor", t)
        n = self.policy.config.sensor_dim
        raw = np.asarray(values)
        if raw.shape != (n,):
            raise ValueError(_SHAPE.format(kind="sensor", want=(n,), got=raw.shape))
        _check_values("sensor", t, raw)
        values = raw.astype(np.float32)
        _check_values("sensor", t, values)  # beyond float32's range
        if t <= self._last_action_t:
            self.late_samples += 1
            if t > self._last_sensor_t:
                # Newest known value: held from now on (see the module docstring).
                self._last_sensor_t = t
                self._last_x = values
            else:
                self.superseded_samples += 1
            return
        if not t > self._last_sensor_t:
            raise ValueError(
                _ORDER.format(
                    kind="sensor", t=t, what="sensor", prev=self._last_sensor_t
                )
            )
        self._last_sensor_t = t
        self._buffer_t.append(t)
        self._buffer_x.append(values)

    def _latest_x(self) -> np.ndarray:
        if self._buffer_x:
            return self._buffer_x[-1]
        assert self._last_x is not None
        return self._last_x

    def _begin(self, t: float, pixels: np.ndarray | None) -> np.ndarray:
        x0 = jnp.asarray(self._latest_x())
        if pixels is None:
            assert self._carry is not None
            self._carry, raw = self._restart(self._carry, x0)
        elif self._carry is None:
            self._carry, raw = self._start(jnp.asarray(pixels), x0)
        else:
            self._carry, raw = self._next_image(self._carry, jnp.asarray(pixels), x0)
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
        t = _stamp("action", t)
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
        if self._carry is None and self._last_image_t > t + self._eps:
            raise ValueError(
                f"action at t={t} before the first usable image: the only image is "
                f"stamped t={self._last_image_t}, and an action may use only "
                "messages stamped at or before its time."
            )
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
