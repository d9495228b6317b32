"""The online controller against a reference, under any order of good and bad
messages (hypothesis stateful testing).

The reference is independent of the online code: it segments the stream into
intervals by the documented rules (a delivered image restarts the interval at its
stamp: at the action of that time, or, stamped at an action already answered,
there, caught up; a due image that has not come restarts
it on the old image in "stale" mode and does not in "continue" mode), then runs
the batched `flow` of the same policy over each interval's samples.
"""

import equinox as eqx
import jax
import numpy as np
import pytest
from hypothesis import HealthCheck, settings
from hypothesis import strategies as st
from hypothesis.stateful import (
    RuleBasedStateMachine,
    invariant,
    precondition,
    rule,
)

from infuser.core.policies import flow
from infuser.deploy.controller import Controller

from .helpers import tiny_policy

DT = 0.02
PERIOD = 2
MAX_ACTIONS = 9
POLICY = tiny_policy("infuser", jax.random.PRNGKey(7))
N = POLICY.config.samples_per_step
SHAPE = tuple(POLICY.config.image_shape)
_flow = eqx.filter_jit(flow)

values = st.lists(st.floats(-3, 3, width=32), min_size=3, max_size=3).map(
    lambda v: np.asarray(v, np.float32)
)


def _snapshot(ctrl: Controller) -> dict:
    """Everything a message could change, as plain comparable values."""
    out = {}
    for k, v in vars(ctrl).items():
        if k == "policy" or callable(v):
            continue
        if k == "_carry":
            v = None if v is None else [np.asarray(a) for a in jax.tree.leaves(v)]
        elif k == "_acted":
            v = [[a, *(np.asarray(c) for c in jax.tree.leaves(s))] for a, s in v]
        elif isinstance(v, list):
            v = [np.asarray(a) for a in v]
        out[k] = v
    return out


def _same(a, b) -> bool:
    if isinstance(a, dict):
        return a.keys() == b.keys() and all(_same(a[k], b[k]) for k in a)
    if isinstance(a, list):
        return len(a) == len(b) and all(_same(x, y) for x, y in zip(a, b, strict=True))
    if a is None or b is None:
        return a is b
    a, b = np.asarray(a), np.asarray(b)
    return np.array_equal(a, b, equal_nan=a.dtype.kind == "f")


class ControllerMachine(RuleBasedStateMachine):
    drop_mode = "stale"

    def __init__(self):
        super().__init__()
        self.ctrl = Controller(
            POLICY, control_dt=DT, image_period=PERIOD, drop_mode=self.drop_mode
        )
        self.actions = 0  # actions taken; the next is at t = actions * DT
        self.k = 0  # next grid sample: sample k is stamped k * DT / N
        self.x: list[np.ndarray] = []
        self.pending: tuple[float, np.ndarray] | None = None
        self.interval: tuple[int, np.ndarray] | None = None  # (start step, image)
        self.last_image_t = -np.inf

    # -- good messages -------------------------------------------------------

    @precondition(lambda m: m.actions < MAX_ACTIONS and m.k <= m.actions * N)
    @rule(v=values)
    def sample(self, v):
        self.ctrl.sensor(self.k * DT / N, v)
        self.x.append(v)
        self.k += 1

    @precondition(lambda m: m.actions < MAX_ACTIONS)
    @rule(offset=st.sampled_from([-1, 0, 1]), seed=st.integers(0, 2**16))
    def image(self, offset, seed):
        """An image stamped at the previous action (late), at the next (on time) or
        after it (early)."""
        t = (self.actions + offset) * DT
        if not t > self.last_image_t:
            return  # a repeated stamp is a bad message, tried in `bad`
        pixels = np.random.default_rng(seed).integers(0, 256, SHAPE, np.uint8)
        self.ctrl.image(t, pixels)
        self.pending, self.last_image_t = (t, pixels), t

    def _usable(self) -> bool:
        t = self.actions * DT
        return self.interval is not None or (
            self.pending is not None and self.pending[0] <= t + 1e-9
        )

    @precondition(lambda m: m.actions < MAX_ACTIONS and m._usable())
    @rule(v=st.lists(values, min_size=N, max_size=N))
    def action(self, v):
        """The rest of the step's samples (the last at the action's time), then the
        action."""
        for value in v[: self.actions * N + 1 - self.k]:
            self.sample(value)
        j = self.actions
        t = j * DT
        if self.pending is not None and self.pending[0] <= t + 1e-9:
            stamp = round(self.pending[0] / DT)
            late = self.interval is not None and stamp <= j - 1
            self.interval, self.pending = (stamp if late else j, self.pending[1]), None
        elif self.drop_mode == "stale" and j - self.interval[0] >= PERIOD:
            self.interval = (j, self.interval[1])
        start, image = self.interval
        L = j - start + 1
        tau = np.arange((L - 1) * N + 1, dtype=np.float32) / N
        xs = np.stack(self.x[start * N : j * N + 1])
        want = np.asarray(_flow(POLICY, image, tau, xs)[0][-1])
        got = self.ctrl.raw_action(t)
        np.testing.assert_allclose(got, want, rtol=1e-4, atol=1e-4)
        self.actions += 1

    @precondition(lambda m: m.actions >= 1)
    @rule(back=st.floats(0.0, 3.0), v=values)
    def late_sample(self, back, v):
        """Stamped at or before the last action, after it was taken: counted and,
        as the sample at the action's own time was seen, superseded."""
        before = _snapshot(self.ctrl)
        self.ctrl.sensor((self.actions - 1) * DT - back * DT / N, v)
        after = _snapshot(self.ctrl)
        assert after["late_samples"] == before["late_samples"] + 1
        assert after["superseded_samples"] == before["superseded_samples"] + 1
        for k in ("late_samples", "superseded_samples"):
            before.pop(k), after.pop(k)
        assert _same(before, after)

    # -- bad messages --------------------------------------------------------

    @rule(
        which=st.sampled_from(
            [
                "sensor nan value",
                "sensor inf value",
                "sensor nan stamp",
                "sensor inf stamp",
                "sensor -inf stamp",
                "sensor shape",
                "sensor dtype",
                "sensor out of order",
                "image nan pixels",
                "image shape",
                "image dtype",
                "image nan stamp",
                "image inf stamp",
                "image repeated stamp",
                "action nan stamp",
                "action inf stamp",
                "action repeated",
                "action before an image",
            ]
        )
    )
    def bad(self, which):
        c, zeros = self.ctrl, np.zeros(3, np.float32)
        t_next = self.k * DT / N
        good_image = np.zeros(SHAPE, np.uint8)
        nan_image = np.zeros(SHAPE, np.float32)
        nan_image[1, 2, 0] = np.nan
        last_sample = (self.k - 1) * DT / N
        last_action = (self.actions - 1) * DT
        send = {
            "sensor nan value": lambda: c.sensor(t_next, zeros + np.nan),
            "sensor inf value": lambda: c.sensor(t_next, zeros - np.inf),
            "sensor nan stamp": lambda: c.sensor(np.nan, zeros),
            "sensor inf stamp": lambda: c.sensor(np.inf, zeros),
            "sensor -inf stamp": lambda: c.sensor(-np.inf, zeros),
            "sensor shape": lambda: c.sensor(t_next, np.zeros(4)),
            "sensor dtype": lambda: c.sensor(t_next, np.array(["a", "b", "c"])),
            "image nan pixels": lambda: c.image(self.last_image_t + DT, nan_image),
            "image shape": lambda: c.image(self.last_image_t + DT, good_image[1:]),
            "image dtype": lambda: c.image(
                self.last_image_t + DT, good_image.astype(bool)
            ),
            "image nan stamp": lambda: c.image(np.nan, good_image),
            "image inf stamp": lambda: c.image(np.inf, good_image),
            "action nan stamp": lambda: c.raw_action(np.nan),
            "action inf stamp": lambda: c.raw_action(np.inf),
        }
        # Out of order only where a later message is on record.
        if self.k >= 1 and last_sample > last_action:
            send["sensor out of order"] = lambda: c.sensor(last_sample, zeros)
        if np.isfinite(self.last_image_t):
            send["image repeated stamp"] = lambda: c.image(
                self.last_image_t, good_image
            )
        if self.actions >= 1:
            send["action repeated"] = lambda: c.raw_action(last_action)
        if not self._usable() and self.k >= 1:
            send["action before an image"] = lambda: c.raw_action(self.actions * DT)
        if which not in send:
            return
        before = _snapshot(c)
        with pytest.raises(ValueError):
            send[which]()
        assert _same(before, _snapshot(c)), f"refused {which!r} changed the state"

    # -- invariants ----------------------------------------------------------

    @invariant()
    def buffers_stay_bounded(self):
        assert len(self.ctrl._buffer_t) == len(self.ctrl._buffer_x) <= N
        # Exactly the samples since the last action are buffered.
        since = self.k - ((self.actions - 1) * N + 1) if self.actions else self.k
        assert len(self.ctrl._buffer_t) == since


SETTINGS = settings(
    max_examples=30,
    stateful_step_count=40,
    deadline=None,
    suppress_health_check=[HealthCheck.too_slow],
)


class ContinueMachine(ControllerMachine):
    drop_mode = "continue"


TestControllerStale = ControllerMachine.TestCase
TestControllerStale.settings = SETTINGS
TestControllerContinue = ContinueMachine.TestCase
TestControllerContinue.settings = SETTINGS
