"""Multi-rate streams, episodes and the (T, N) training windows built from them.

Every stream carries its own timestamps. An episode of K control steps holds
- the image stream (one frame every T0 control steps, any subset of control times),
- one or more high-rate sensor streams with K * N + 1 samples (one at reset, then N
  per control step, the last of each step at the step's end),
- the action stream, one action per control step.

Windows re-pair one image with the next T control steps of samples and actions, as
Throttled-BC does: no new data, only a different grouping.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Mapping, Sequence

import numpy as np
from jaxtyping import Bool, Float, Int, Real

_NOT_1D = "Stream `{name}`: timestamps must be one-dimensional, got shape {shape}."
_EMPTY = "Stream `{name}` is empty: at least one sample is required."
_LENGTH = (
    "Stream `{name}`: {n_t} timestamps but {n_v} values; "
    "the first axis of `values` must match the timestamps."
)
_NAN_T = "Stream `{name}`: timestamps must be finite, found NaN or inf at index {i}."
_MONOTONIC = (
    "Stream `{name}`: timestamps must be monotonically strictly increasing, "
    "but t[{i}]={a} >= t[{j}]={b}."
)
_NAN_V = "Stream `{name}`: values must be finite, found NaN or inf at sample {i}."


@dataclasses.dataclass(frozen=True)
class Stream:
    """Timestamped samples of one signal: `values[i]` was measured at `t[i]`."""

    # (K,) float64, strictly increasing, and values (K, ...): a stream is built
    # from a user's data, so __post_init__ checks both with errors that say what
    # was wrong, rather than the annotations at run time.
    t: np.ndarray
    values: np.ndarray
    name: str = "stream"

    def __post_init__(self) -> None:
        t = np.asarray(self.t, dtype=np.float64)
        values = np.asarray(self.values)
        if t.ndim != 1:
            raise ValueError(_NOT_1D.format(name=self.name, shape=t.shape))
        if t.shape[0] == 0:
            raise ValueError(_EMPTY.format(name=self.name))
        if values.ndim == 0 or values.shape[0] != t.shape[0]:
            n_v = values.shape[0] if values.ndim else "a scalar of"
            raise ValueError(_LENGTH.format(name=self.name, n_t=t.shape[0], n_v=n_v))
        bad = np.flatnonzero(~np.isfinite(t))
        if bad.size:
            raise ValueError(_NAN_T.format(name=self.name, i=int(bad[0])))
        order = np.flatnonzero(np.diff(t) <= 0)
        if order.size:
            i = int(order[0])
            raise ValueError(
                _MONOTONIC.format(name=self.name, i=i, a=t[i], j=i + 1, b=t[i + 1])
            )
        if np.issubdtype(values.dtype, np.floating):
            finite = np.isfinite(values.reshape(values.shape[0], -1)).all(axis=1)
            bad = np.flatnonzero(~finite)
            if bad.size:
                raise ValueError(_NAN_V.format(name=self.name, i=int(bad[0])))
        object.__setattr__(self, "t", t)
        object.__setattr__(self, "values", values)

    def __len__(self) -> int:
        return int(self.t.shape[0])


_NO_SENSORS = "Episode needs at least one high-rate sensor stream, got none."
_SENSOR_TIMES = (
    "High-rate streams must share timestamps to be fused; `{a}` and `{b}` differ."
)
_SAMPLES = (
    "Episode with {k} actions needs K * N + 1 high-rate samples for an integer N >= 1 "
    "(one at reset, N per control step); got {m} samples."
)
_IMAGE_TIMES = (
    "Image at t={t} is not at a control time (control_dt={dt}, first action at {t0})."
)


@dataclasses.dataclass(frozen=True)
class Episode:
    """One demonstration: an image stream, high-rate sensor streams and actions."""

    images: Stream
    sensors: Mapping[str, Stream]
    actions: Stream
    control_dt: float
    # Privileged state per control step (K + 1 rows: at reset and after each
    # step), as collection recorded it; none for data from elsewhere. Only
    # training with hidden parameters (`make_windows(hidden=...)`) reads it.
    privileged: Mapping[str, np.ndarray] = dataclasses.field(
        default_factory=dict, compare=False
    )

    def __post_init__(self) -> None:
        if not self.sensors:
            raise ValueError(_NO_SENSORS)
        names = list(self.sensors)
        first = self.sensors[names[0]]
        for name in names[1:]:
            other = self.sensors[name]
            if len(other) != len(first) or not np.allclose(other.t, first.t):
                raise ValueError(_SENSOR_TIMES.format(a=names[0], b=name))
        k, m = len(self.actions), len(first)
        if (m - 1) % k != 0 or m - 1 < k:
            raise ValueError(_SAMPLES.format(k=k, m=m))
        steps = (self.images.t - self.actions.t[0]) / self.control_dt
        off = np.flatnonzero(np.abs(steps - np.round(steps)) > 1e-3)
        if off.size:
            raise ValueError(
                _IMAGE_TIMES.format(
                    t=self.images.t[off[0]], dt=self.control_dt, t0=self.actions.t[0]
                )
            )

    @property
    def num_steps(self) -> int:
        return len(self.actions)

    @property
    def samples_per_step(self) -> int:
        return (len(self.sensor_t) - 1) // self.num_steps

    @property
    def sensor_t(self) -> Float[np.ndarray, " M"]:
        return next(iter(self.sensors.values())).t

    def sensor_values(self) -> Float[np.ndarray, "M n"]:
        """All high-rate streams side by side, in the order they were given."""
        parts = [
            np.asarray(s.values, np.float32).reshape(len(s), -1)
            for s in self.sensors.values()
        ]
        return np.concatenate(parts, axis=1)

    def image_steps(self) -> Int[np.ndarray, " I"]:
        """The control step at which each image was taken."""
        steps = (self.images.t - self.actions.t[0]) / self.control_dt
        return np.round(steps).astype(np.int64)


# Windows checked at a time, so the check's temporaries stay small beside a
# converged grid's windows.
_CHECK_CHUNK = 4096


@dataclasses.dataclass(frozen=True)
class Windows:
    """A batch of (T, N) windows: one image, then T control steps of data.

    `tau` is in control steps from the window's start, so actions sit at
    tau = 0, 1, ..., T-1 and sample j*N is the one at the j-th action. Samples run
    up to the last action, tau = T-1: the BC loss integrates over [0, T-1].
    """

    image: Real[np.ndarray, "B H W C"]  # uint8 from an environment
    image_age: Int[np.ndarray, " B"]
    tau: Float[np.ndarray, "B K"]
    x: Float[np.ndarray, "B K n"]
    u: Float[np.ndarray, "B T m"]
    # The index of the window one interval earlier in the same episode (-1 for an
    # episode's first): what a policy with memory starts from. None: not known.
    prev: Int[np.ndarray, " B"] | None = None
    # The episode's hidden parameters at each window's start (make_windows'
    # `hidden`), flattened in order. None: not asked for.
    hidden: Float[np.ndarray, "B p"] | None = None
    # The expert's actions after each window (make_windows' `ahead`), NaN past
    # its episode's end: the targets of a chunk that runs beyond the window.
    ahead: Float[np.ndarray, "B a m"] | None = None

    def __post_init__(self) -> None:
        # Where training's inputs are checked: the policy's compiled programs do
        # not check the values they are given (`flow` says why).
        for start in range(0, len(self.tau), _CHECK_CHUNK):
            tau = self.tau[start : start + _CHECK_CHUNK]
            x = self.x[start : start + _CHECK_CHUNK]
            bad = np.flatnonzero((np.diff(tau, axis=1) <= 0).any(axis=1))
            if bad.size:
                i = int(bad[0])
                raise ValueError(
                    f"Window {start + i}: tau must be monotonically strictly "
                    f"increasing, got {tau[i].tolist()}."
                )
            bad = np.flatnonzero(~np.isfinite(x.reshape(len(x), -1)).all(axis=1))
            if bad.size:
                raise ValueError(
                    f"Window {start + int(bad[0])}: x must be finite (no NaN or inf)."
                )

    @property
    def T(self) -> int:
        return int(self.u.shape[1])

    def __len__(self) -> int:
        return int(self.u.shape[0])

    def take(self, idx: np.ndarray) -> Windows:
        """The windows `idx`; a window whose predecessor is not among them keeps no
        predecessor (prev -1)."""
        idx = np.asarray(idx)
        prev = None
        if self.prev is not None:
            where = np.full(len(self), -1, np.int64)
            where[idx] = np.arange(len(idx))
            old = self.prev[idx]
            prev = np.where(old >= 0, where[np.maximum(old, 0)], -1)
        return Windows(
            image=self.image[idx],
            image_age=self.image_age[idx],
            tau=self.tau[idx],
            x=self.x[idx],
            u=self.u[idx],
            prev=prev,
            hidden=None if self.hidden is None else self.hidden[idx],
            ahead=None if self.ahead is None else self.ahead[idx],
        )


_T_BAD = "T must be a positive integer, got {T!r}."
_P_BAD = "p_drop must be in [0, 1), got {p!r}."
_NO_WINDOWS = (
    "No window of T={T} fits in any episode (shortest has {k} control steps); "
    "use a smaller T or longer episodes."
)
_N_MIX = "Episodes disagree on N (high-rate samples per control step): {ns}."
_NO_FIRST_IMAGE = "Episode {e} has no image at or before its first window."


def drop_mask(
    num: int, p_drop: float, rng: np.random.Generator
) -> Bool[np.ndarray, " W"]:
    """Bernoulli image drops; the first image of an episode is always delivered."""
    if not 0.0 <= p_drop < 1.0:
        raise ValueError(_P_BAD.format(p=p_drop))
    dropped = rng.random(num) < p_drop
    if num:
        dropped[0] = False
    return dropped


def make_windows(
    episodes: Sequence[Episode],
    T: int,
    *,
    p_drop: float = 0.0,
    rng: np.random.Generator | None = None,
    hidden: Sequence[str] = (),
    ahead: int = 0,
    delay: int = 0,
    stretch: int = 0,
) -> Windows:
    """Cut episodes into non-overlapping windows of T control steps.

    A window starts at every T-th control step. Its image is the latest one taken at
    or before the start and not dropped; `image_age` counts the control steps since
    that image was taken (0 when it is fresh). With `p_drop > 0` each window's own
    image is dropped with that probability (never an episode's first), and the
    window reuses the last delivered one as if it were new, as the paper does.
    `hidden` names privileged arrays of the episodes (`Episode.privileged`) whose
    values at each window's start become `Windows.hidden`; with `ahead`, the
    expert's next `ahead` actions after each window become `Windows.ahead`.

    With `delay` d (Delayed-BC: each image reaches the policy d control steps
    after it was taken), a window runs T + d steps from its image's stamp, and
    its first d actions are NaN: the interval in progress acts until the image
    arrives, so this interval's own actions count only from then on.

    With `stretch` k (`continue` mode, trained for), windows run from each
    delivered image to the next (at most k periods), k T steps long, NaN past it.
    """
    if not isinstance(T, int | np.integer) or T < 1:
        raise ValueError(_T_BAD.format(T=T))
    if min(ahead, delay, stretch) < 0:
        raise ValueError(f"ahead, delay, stretch must be >= 0: {ahead, delay, stretch}")
    if stretch and (delay or ahead):
        raise ValueError("stretch (continue-mode windows) takes no delay or ahead")
    if p_drop and rng is None:
        raise ValueError("p_drop > 0 needs an explicit `rng` so drops are repeatable.")
    ns = sorted({ep.samples_per_step for ep in episodes})
    if len(ns) > 1:
        raise ValueError(_N_MIX.format(ns=ns))
    images, ages, taus, xs, prev, hid = [], [], [], [], [], []
    us: list[np.ndarray] = []
    later: list[np.ndarray] = []
    for e, ep in enumerate(episodes):
        N = ep.samples_per_step
        L = T + delay  # control steps a window runs from its image
        starts = np.arange(0, ep.num_steps - L + 1, T)
        if stretch:
            L = stretch * T
        if starts.size == 0:
            continue
        dropped = (
            drop_mask(starts.size, p_drop, rng)
            if rng is not None and p_drop
            else np.zeros(starts.size, bool)
        )
        if hidden:
            kept = starts[~dropped] if stretch else starts
            hid.append(_hidden_at(ep, e, hidden, kept))
        img_steps = ep.image_steps()
        x_all = ep.sensor_values()
        t_all = ep.sensor_t
        u_all = np.asarray(ep.actions.values, np.float32).reshape(ep.num_steps, -1)
        last_delivered: int | None = None
        # Continue mode: each interval ends at the next delivered image.
        ends = np.append(starts[~dropped], ep.num_steps)[1:]
        first = len(us)
        for w, s in enumerate(starts):
            if stretch and dropped[w]:
                continue
            avail = np.flatnonzero(img_steps <= s)
            if not dropped[w] and avail.size:
                last_delivered = int(avail[-1])
            if last_delivered is None:
                raise ValueError(_NO_FIRST_IMAGE.format(e=e))
            lo, hi = s * N, (s + L - 1) * N + 1
            t0 = t_all[lo]
            images.append(ep.images.values[last_delivered])
            ages.append(s - img_steps[last_delivered])
            t, x = t_all[lo:hi], x_all[lo:hi]
            u = np.full((L, u_all.shape[1]), np.nan, np.float32)
            if stretch:
                t, x = _held(t, x, int(hi - lo), float(ep.control_dt) / N)
                own = min(int(ends[len(us) - first]), int(s) + L) - int(s)
                u[:own] = u_all[s : s + own]
            else:
                u[delay:] = u_all[s + delay : s + L]
            taus.append((t - t0) / ep.control_dt)
            xs.append(x)
            prev.append(len(us) - 1 if len(us) > first else -1)
            us.append(u)
            if ahead:
                rows = np.full((ahead, u_all.shape[1]), np.nan, np.float32)
                after = u_all[s + L : s + L + ahead]
                rows[: len(after)] = after
                later.append(rows)
    if not us:
        k = min((ep.num_steps for ep in episodes), default=0)
        raise ValueError(_NO_WINDOWS.format(T=T + delay, k=k))
    return Windows(
        image=np.stack(images),
        image_age=np.asarray(ages, np.int64),
        tau=np.stack(taus).astype(np.float32),
        x=np.stack(xs).astype(np.float32),
        u=np.stack(us).astype(np.float32),
        prev=np.asarray(prev, np.int64),
        hidden=np.concatenate(hid).astype(np.float32) if hidden else None,
        ahead=np.stack(later) if ahead else None,
    )


def _held(
    t: np.ndarray, x: np.ndarray, M: int, dt: float
) -> tuple[np.ndarray, np.ndarray]:
    """`t` and `x` carried on to M samples: the clock ticking, x held."""
    short = M - len(t)
    if short <= 0:
        return t, x
    t = np.concatenate([t, t[-1] + dt * np.arange(1, short + 1)])
    return t, np.concatenate([x, np.repeat(x[-1:], short, axis=0)])


def hidden_width(ep: Episode, names: Sequence[str]) -> int:
    """How many numbers the privileged arrays `names` give a window."""
    return _hidden_at(ep, 0, names, np.zeros(1, np.int64)).shape[1] if names else 0


def _hidden_at(
    ep: Episode, e: int, names: Sequence[str], starts: np.ndarray
) -> np.ndarray:
    """The privileged arrays `names` of episode `e` at control steps `starts`,
    each flattened, side by side."""
    missing = [k for k in names if k not in ep.privileged]
    if missing:
        raise ValueError(
            f"Episode {e} has no privileged {missing} (it has "
            f"{sorted(ep.privileged)}); training on hidden parameters needs data "
            "collected with its privileged state (`infuser collect`)."
        )
    cols = []
    for k in names:
        a = np.asarray(ep.privileged[k], np.float64)
        if len(a) != ep.num_steps + 1:
            raise ValueError(
                f"Episode {e}: privileged {k!r} has {len(a)} rows; expected one at "
                f"reset and one after each of its {ep.num_steps} steps."
            )
        cols.append(a[starts].reshape(len(starts), -1))
    return np.concatenate(cols, axis=1)
