"""The online runtime: timestamped messages in, actions out, for a real control loop.

    ctrl = Controller(policy, control_dt=0.02, image_period=2)
    ctrl.image(t, pixels); ctrl.sensor(t, values); ...; u = ctrl.action(t)

`action(t)` uses only messages stamped at or before t. A new image starts the
control interval at its own stamp (tau = 0 there): at the action of the same time,
or, taken before the action that first sees it, caught up (below). When an image is
due (every `image_period` control steps) and has not come, "stale" restarts the
interval on the last image as if it were new (the paper's policy), and "continue"
keeps integrating the latent from where it is, as a throttled interval would. With a
policy trained with memory (`PolicyConfig.memory`), every restart after the first
also takes what the interval before passes on; `reset` forgets it.

Late sensor samples (sensor latency) cannot change the path already integrated,
so they are not refused: it is counted (`late_samples`), and if it is newer than every
sample seen so far it becomes the held value: the start of the zero-order hold at
the next action when no newer sample has come, and x0 of the next interval. A late
sample older than one already seen is superseded and only counted
(`superseded_samples`). A sample stamped after the last action but not after the
previous sample is out of order within the open interval and is refused.

Late images. An image's stamp is when it was taken, and it may arrive (or its
embedding be ready, `embed` then `embedded_image`, which a server runs off the
action path) after that stamp, even after actions later than it. Until then actions
come from the interval in progress. At the next action after it arrives, the new
interval starts at the image's own stamp, from the sample held then and the memory
the interval had at that action, and catches up over the samples received since,
stepping to each action time already answered, as if it had come in time. An image
older than the kept history (from the image in use's stamp) is refused. `image_t`
says which image the latest action's interval started from.

Every message is checked before it touches any state: a refused one changes nothing.
"""

from __future__ import annotations

import jax
import numpy as np

from infuser.core.config import DROP_MODES, DropMode
from infuser.core.policies import AbstractPolicy
from infuser.deploy.programs import Carry, Programs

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
    # By dtype kind: signed, unsigned, float (np.issubdtype costs more than the
    # rest of a sample's handling).
    k = a.dtype.kind
    if k not in "iuf":
        raise ValueError(
            f"{kind} message at t={t}: values should be integers or floats, got "
            f"dtype {a.dtype}."
        )
    if k == "f" and not np.isfinite(a).all():
        raise ValueError(_NAN.format(kind=kind, t=t))


class Controller:
    def __init__(
        self,
        policy: AbstractPolicy,
        *,
        control_dt: float,
        image_period: int,
        drop_mode: DropMode = "stale",
        history: int = 100_000,
        programs: Programs | None = None,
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
        # Compiled once per policy: controllers sharing `programs` (a server's
        # sessions) never compile again.
        self.programs = programs if programs is not None else Programs(policy)
        p = self.programs
        self._start, self._next_image, self._restart = p.start, p.next_image, p.restart
        self._step, self._embed = p.step, p.embed
        self._start_embedded, self._next_embedded = p.start_embedded, p.next_embedded
        self.control_dt = float(control_dt)
        self.image_period = int(image_period)
        self.drop_mode: DropMode = drop_mode
        self.history = int(history)
        self._sensor_dim = policy.config.sensor_dim
        self._image_shape = tuple(policy.config.image_shape)
        # Timestamps closer than this count as the same instant (float round-off).
        self._eps = 1e-6 * self.control_dt
        self.reset()

    def reset(self) -> None:
        """Forget every message and latent (start of a new episode)."""
        self._carry: Carry | None = None
        self._pending: np.ndarray | None = None
        self._pending_z: jax.Array | None = None
        self._last_image_t = -np.inf
        self.image_t = -np.inf  # the stamp of the image the interval started from
        # Since the current image's stamp: every accepted sample, and every action
        # time with the carry after it, for a late image to catch up over.
        self._seen_t: list[float] = []
        self._seen_x: list[np.ndarray] = []
        self._acted: list[tuple[float, Carry]] = []
        self._kept_since = -np.inf  # samples and actions all kept from here
        self._last_sensor_t = -np.inf
        self._last_action_t = -np.inf
        self._last_x: np.ndarray | None = None
        self._buffer_t: list[float] = []
        self._buffer_x: list[np.ndarray] = []
        self._interval_t0 = 0.0
        self.late_samples = 0
        self.superseded_samples = 0

    @property
    def eps(self) -> float:
        """Stamps closer than this are the same instant."""
        return self._eps

    @property
    def started(self) -> bool:
        """Whether an interval is in progress (an action has been answered since
        the last reset)."""
        return self._carry is not None

    def image(self, t: float, pixels) -> None:
        pixels = self.check_image(t, pixels)
        self._last_image_t = float(t)
        self._pending, self._pending_z = pixels, None

    def check_image(self, t: float, pixels) -> np.ndarray:
        """The image as `embed` takes it, or the error `image` would raise; reads
        the state, changes nothing."""
        t = _stamp("image", t)
        shape = self._image_shape
        pixels = np.asarray(pixels)
        if pixels.shape != shape:
            raise ValueError(_SHAPE.format(kind="image", want=shape, got=pixels.shape))
        _check_values("image", t, pixels)
        self._check_image_stamp(t)
        return pixels

    def embed(self, pixels: np.ndarray) -> jax.Array:
        """The image's embedding z_s, for `embedded_image`: the costly part of an
        image, which a server runs beside the action path. Reads no state; the
        pixels are checked by `check_image` first."""
        return self._embed(pixels)

    def embedded_image(self, t: float, z_s: jax.Array) -> None:
        """An image stamped t (when it was taken), already through `embed`."""
        t = _stamp("image", t)
        self._check_image_stamp(t)
        self._last_image_t = t
        self._pending, self._pending_z = None, z_s

    def _check_image_stamp(self, t: float) -> None:
        if not t > self._last_image_t:
            raise ValueError(
                _ORDER.format(kind="image", t=t, what="image", prev=self._last_image_t)
            )
        if t < self._kept_since - self._eps:
            raise ValueError(
                f"image message at t={t}: older than the kept history (from "
                f"t={self._kept_since}); it was rejected."
            )

    def sensor(self, t: float, values) -> None:
        t = _stamp("sensor", t)
        n = self._sensor_dim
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
        self._seen_t.append(t)
        self._seen_x.append(values)
        if len(self._seen_t) > self.history:
            del self._seen_t[0], self._seen_x[0]
            self._kept_since = max(self._kept_since, self._seen_t[0])

    def _latest_x(self) -> np.ndarray:
        if self._buffer_x:
            return self._buffer_x[-1]
        assert self._last_x is not None
        return self._last_x

    def _begin(
        self,
        t: float,
        pixels: np.ndarray | None,
        z_s: jax.Array | None = None,
        x0: np.ndarray | None = None,
        carry: Carry | None = None,
    ) -> np.ndarray:
        """A new interval at t: on `pixels`, on an embedded image `z_s`, or (both
        None) on the last image again; from sample `x0` (default: the latest) and
        the memory of `carry` (default: the current interval's)."""
        x = self._latest_x() if x0 is None else x0
        carry = self._carry if carry is None else carry
        if pixels is None and z_s is None:
            assert carry is not None
            self._carry, raw = self._restart(carry, x)
        elif z_s is not None:
            self._carry, raw = (
                self._start_embedded(z_s, x)
                if carry is None
                else self._next_embedded(carry, z_s, x)
            )
        elif carry is None:
            self._carry, raw = self._start(pixels, x)
        else:
            self._carry, raw = self._next_image(carry, pixels, x)
        self._interval_t0 = t
        return np.asarray(raw)

    def _catch_up(self, t_img: float, z_s: jax.Array | None, pixels) -> None:
        """Start the interval at a late image's stamp and step it to every action
        time answered since, over the samples received (see the module docstring).
        The memory is the one passed on at the last action before the stamp, as
        an image in time would have taken it."""
        eps = self._eps
        before = [(a, c) for a, c in self._acted if a < t_img - eps]
        later = [a for a, _ in self._acted if a > t_img + eps]
        samples = list(zip(self._seen_t, self._seen_x, strict=True))
        held = [x for u, x in samples if u <= t_img + eps]
        x0 = held[-1] if held else self._latest_x()
        self._begin(t_img, pixels, z_s, x0=x0, carry=before[-1][1] if before else None)
        assert self._carry is not None
        acted = [*before, (t_img, self._carry)]
        prev = t_img
        for a in later:
            xs = [(u, x) for u, x in samples if prev + eps < u <= a + eps]
            if xs:
                x0 = xs[-1][1]
            self._step_over([u for u, _ in xs], [x for _, x in xs], a, x0)
            acted.append((a, self._carry))
            prev = a
        self._acted = acted

    def _advance(self, t: float) -> np.ndarray:
        return self._step_over(
            list(self._buffer_t), list(self._buffer_x), t, self._latest_x()
        )

    def _step_over(
        self, ts: list[float], xs: list[np.ndarray], t: float, fallback: np.ndarray
    ) -> np.ndarray:
        assert self._carry is not None
        if not ts or ts[-1] < t - self._eps:
            # Zero-order hold up to now: the last value is the best causal estimate.
            ts.append(t)
            xs.append(fallback)
        tau = (np.asarray(ts, np.float64) - self._interval_t0) / self.control_dt
        # Host arrays straight into the compiled step: a jnp.asarray of each
        # would cost a dispatch of its own on the action's path.
        self._carry, raw = self._step(self._carry, tau.astype(np.float32), np.stack(xs))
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
        pending = self._pending is not None or self._pending_z is not None
        if self._carry is None and not pending:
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
        t_img = self._last_image_t
        if pending and self._carry is not None and t_img < t - self._eps:
            # Taken before this action: start at its stamp, catch up, go on.
            self._take_late()
            after = [
                (u, x)
                for u, x in zip(self._buffer_t, self._buffer_x, strict=True)
                if u > t_img + self._eps
            ]
            raw = self._step_over(
                [u for u, _ in after], [x for _, x in after], t, self._latest_x()
            )
        elif pending and self._last_image_t <= t + self._eps:
            raw = self._begin(t, self._pending, self._pending_z)
            self._pending = self._pending_z = None
            self._start_history(t_img)
        elif due and self.drop_mode == "stale":
            raw = self._begin(t, None)
        else:
            raw = self._advance(t)
        self._last_x = self._latest_x()
        self._buffer_t.clear()
        self._buffer_x.clear()
        self._last_action_t = t
        assert self._carry is not None
        self._acted.append((t, self._carry))
        if len(self._acted) > self.history:
            del self._acted[0]
            self._kept_since = max(self._kept_since, self._acted[0][0])
        return raw

    def catch_up(self) -> bool:
        """Take a late image now rather than at the next action: start its
        interval at its stamp and step it to every action already answered, so
        that the next action steps only over the samples since the last one, as
        any other does. A server calls it once an embedding is ready. Returns
        whether there was such an image (one stamped at or before the last
        action); the actions that follow are the same either way."""
        late = (
            (self._pending is not None or self._pending_z is not None)
            and self._carry is not None
            and self._last_image_t <= self._last_action_t + self._eps
        )
        if late:
            self._take_late()
        return late

    def _take_late(self) -> None:
        t_img = self._last_image_t
        self._catch_up(t_img, self._pending_z, self._pending)
        self._pending = self._pending_z = None
        self._start_history(t_img)

    def _start_history(self, t_img: float) -> None:
        """Keep only what a later image could need: from this image's stamp on."""
        self.image_t = t_img
        keep = [i for i, u in enumerate(self._seen_t) if u >= t_img - self._eps]
        first = keep[0] if keep else len(self._seen_t)
        # The sample held at the stamp stays: it is a later image's x0 if that
        # image is taken before any newer sample.
        first = max(first - 1, 0)
        del self._seen_t[:first], self._seen_x[:first]
        self._acted = [(a, c) for a, c in self._acted if a >= t_img - self._eps]
        self._kept_since = t_img

    def action(self, t: float) -> np.ndarray:
        """u(t) in the environment's units (binary dimensions as 0/1)."""
        return self.programs.action(self.raw_action(t))
