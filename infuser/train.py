"""Behaviour-cloning training of an ensemble of seeds in one jitted program.

Every seed is a member of a vmapped ensemble: one step updates all of them, each on
its own batch order, with its own learning-rate schedule and stall counters. The
schedule is the paper's: Adam with a triangular cyclical rate (max/min = 5, cycle =
8 epochs), the max decayed by 5 after `stall_epochs` without a new best training
loss, and a member stops after `stop_epochs`. With `stop_on="test"` the same rule
watches the held-out loss at every evaluation instead, and `max_seconds` bounds a
run's training time; the checkpoint header says why a run stopped early. An optional
final anneal (`anneal`) decays the rate over the end of the run, by steps or by the
time budget, whichever is further along.

Each member's images go through the encoder as one batched NHWC convolution call
(the members unrolled), the rest of the loss is vmapped over members, images are
pooled once when the training set is built, and the next batch is gathered on the
host while the device runs the current step.

A policy with memory trains each window after its predecessor, which starts from
zero memory or, with `stored_memory`, from the memory it last received; `chain`
trains chains of consecutive windows instead, the gradient through all of them.

Data order comes from (seed, member, epoch) alone, and the checkpoint holds the
weights, optimiser state, step and schedule state, so a run resumed from a
checkpoint ends with the same weights as one that was never interrupted.
"""

from __future__ import annotations

import dataclasses
import functools
import io
import time
from collections.abc import Sequence
from pathlib import Path
from typing import Any
from zipfile import BadZipFile

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import optax
from jaxtyping import Array, Float
from rich.progress import BarColumn, Progress, TextColumn, TimeElapsedColumn

from . import checkpoint as ckpt
from . import runs
from .atomic import write_bytes_atomic, write_json_atomic
from .config import PolicyConfig
from .ensemble import checked_header, make_ensemble, member, untrained
from .loss import batch_loss_embedded, window_loss_and_memory, window_loss_embedded
from .nn import pool_images
from .normalise import Normaliser
from .policies import AbstractPolicy, embed_batch, passed_memory
from .sharding import (
    agree,
    is_writer,
    make_mesh,
    put_batch,
    put_members,
    put_replicated,
    to_host,
)
from .streams import Episode, Windows, make_windows


@dataclasses.dataclass(frozen=True)
class TrainConfig:
    T: int
    batch_size: int = 128
    min_lr: float = 1e-3
    lr_ratio: float = 5.0
    cycle_epochs: float = 8.0
    constant_lr: bool = False
    stall_epochs: int = 50
    stop_epochs: int = 100
    # Which loss the stall/stop rule watches: "train" (the paper: each epoch's mean
    # training loss) or "test" (the held-out loss, at every evaluation).
    stop_on: str = "train"
    # Wall-clock budget of the run in seconds (over every resumed invocation).
    max_seconds: float | None = None
    max_steps: int = 10_000
    # The last `anneal` fraction of the run decays the rate to ANNEAL_FLOOR of its
    # value (a half cosine), so a run ends at a low rate whichever limit ends it:
    # progress is the larger of step / total_steps and seconds / max_seconds.
    # `total_steps` is the whole run's length when it is trained in pieces (each
    # piece's max_steps pauses it); by default max_steps.
    anneal: float = 0.0
    total_steps: int | None = None
    eval_every: int = 200
    checkpoint_every: int = 1_000
    seeds: int = 3
    seed: int = 0
    penalty_weight: float = 1e-4
    p_drop: float = 0.0
    test_fraction: float = 0.1
    # Devices to split the ensemble and the batch over (infuser.sharding); the
    # weights agree with one device's to float round-off.
    devices: int = 1
    # For a policy with memory: each window's predecessor starts from the memory it
    # last received (kept per window and refreshed whenever the window is drawn)
    # instead of from zero, so the memory can carry what many intervals showed, as
    # it does when deployed; the gradient still reaches back one interval (stored
    # state, as in recurrent replay). The held-out loss then chains every episode's
    # memory exactly. A task whose hidden parameters only a history reveals (vBiC's
    # ball mass and string length) needs it.
    stored_memory: bool = False
    # With stored memory: train on chains of `chain` consecutive windows of an
    # episode (cut short where it ends), `batch_size // chain` chains a step,
    # instead of each window after its one predecessor. A chain's first window
    # starts from the memory it last received, each passes its memory to the next,
    # every window is scored and the gradient runs back through the whole chain:
    # truncated backpropagation through `chain` intervals. How deep the gradient
    # reaches decides how much of the history a memory learns to keep: the GRU
    # ceiling of results/ceiling reached r_max 0.769 trained through 2 intervals,
    # 0.864 through 8 and 0.955 through whole episodes.
    chain: int = 0
    # With chains: privileged arrays of the episodes (`Episode.privileged`, e.g.
    # vBiC's ball_mass and string_length) that a linear head on the memory each
    # window passes on learns to predict (standardised over the training
    # windows), with this weight on its squared error beside the BC loss. The
    # policy acts on the memory alone; the head only shapes what the memory
    # gathers, which a gradient through `chain` intervals reaches only partly
    # (the privileged targets of Rapid Motor Adaptation, Kumar et al. 2021).
    hidden: tuple[str, ...] = ()
    hidden_weight: float = 0.0

    @property
    def per_step(self) -> int:
        """Samples a step trains on: windows, or with `chain` chains of them."""
        return self.batch_size // self.chain if self.chain else self.batch_size

    def __post_init__(self) -> None:
        checks = {
            "devices >= 1": self.devices >= 1,
            "T >= 1": self.T >= 1,
            "batch_size >= 1": self.batch_size >= 1,
            "seeds >= 1": self.seeds >= 1,
            "min_lr > 0": self.min_lr > 0,
            "lr_ratio >= 1": self.lr_ratio >= 1,
            "0 <= p_drop < 1": 0 <= self.p_drop < 1,
            "0 <= test_fraction < 1": 0 <= self.test_fraction < 1,
            "max_steps >= 1": self.max_steps >= 1,
            "stop_on in ('train', 'test')": self.stop_on in ("train", "test"),
            "max_seconds > 0": self.max_seconds is None or self.max_seconds > 0,
            "0 <= anneal <= 1": 0 <= self.anneal <= 1,
            "total_steps >= 1": self.total_steps is None or self.total_steps >= 1,
            "chain == 0 or 2 <= chain <= batch_size": self.chain == 0
            or 2 <= self.chain <= self.batch_size,
            "stored_memory with chain > 0": self.chain == 0 or self.stored_memory,
            "hidden only with chain > 0 and hidden_weight > 0": not self.hidden
            or (self.chain > 0 and self.hidden_weight > 0),
            "hidden_weight > 0 only with hidden": self.hidden_weight == 0
            or bool(self.hidden),
        }
        bad = [k for k, ok in checks.items() if not ok]
        if bad:
            raise ValueError(f"TrainConfig needs {', '.join(bad)}; got {self}.")


@dataclasses.dataclass(frozen=True)
class _Arrays:
    """A training set's windows as the train step takes them, images average-pooled
    once by the encoder's factor instead of on every step."""

    image: np.ndarray
    tau: np.ndarray
    x: np.ndarray
    u: np.ndarray
    # Each window's predecessor (Windows.prev), kept for a policy with memory.
    prev: np.ndarray | None = None
    # Each window's hidden parameters, standardised (TrainConfig.hidden).
    hidden: np.ndarray | None = None

    @staticmethod
    def of(
        windows: Windows,
        pool: int,
        *,
        memory: bool = False,
        hidden: tuple[np.ndarray, np.ndarray] | None = None,
    ) -> _Arrays:
        """`hidden`: the mean and scale that standardise `windows.hidden`, which
        is then kept."""
        image = windows.image
        if pool > 1:
            image = np.concatenate(
                [
                    pool_images(image[lo : lo + 4096], pool)
                    for lo in range(0, len(image), 4096)
                ]
            )
        if memory and windows.prev is None:
            raise ValueError("A policy with memory needs windows that know `prev`.")
        prev = windows.prev if memory else None
        targets = None
        if hidden is not None:
            assert windows.hidden is not None
            targets = ((windows.hidden - hidden[0]) / hidden[1]).astype(np.float32)
        return _Arrays(image, windows.tau, windows.x, windows.u, prev, targets)

    def gather(
        self, idx: np.ndarray, received: np.ndarray | None = None
    ) -> tuple[np.ndarray, ...]:
        """(image, tau, x, u) at `idx`, then with memory each predecessor's (image,
        tau, x) and whether it exists (an episode's first window has none and runs
        with zero memory; its own window stands in, masked); with `received`
        ([members, windows, mem], stored memory), also the memory each predecessor
        received, [members, *idx.shape, mem]."""
        out = tuple(a[idx] for a in (self.image, self.tau, self.x, self.u))
        if self.prev is None:
            return out
        p = self.prev[idx]
        has = p >= 0
        q = np.where(has, p, idx)
        out += (self.image[q], self.tau[q], self.x[q], has)
        if received is None:
            return out
        if q.ndim == 2:  # [members, batch]: each member's own windows
            m = np.take_along_axis(received, q[..., None], axis=1)
        else:
            m = received[:, q]
        return out + (np.where(has[..., None], m, 0.0).astype(np.float32),)

    @functools.cached_property
    def levels(self) -> list[np.ndarray]:
        """The windows at each place in their episodes' chains, in order (held
        out windows are fixed, so every held-out reading reuses them)."""
        depth = self.depth()
        return [np.flatnonzero(depth == d) for d in range(int(depth.max()) + 1)]

    def depth(self) -> np.ndarray:
        """Each window's place in its episode's chain (0: no predecessor)."""
        assert self.prev is not None
        d = np.full(len(self.prev), -1, np.int64)
        for w in range(len(d)):
            # Walk back to a window already placed (or the chain's start), then
            # place the walk; a loop, since chains can outgrow the stack.
            walk, v = [], w
            while v >= 0 and d[v] < 0:
                walk.append(v)
                v = int(self.prev[v])
            base = -1 if v < 0 else d[v]
            for k, c in enumerate(reversed(walk), start=1):
                d[c] = base + k
        return d

    def batch(
        self, idx: np.ndarray, received: np.ndarray | None = None
    ) -> tuple[jax.Array, ...]:
        """[members, batch] indices -> device arrays, one leading axis per member."""
        return tuple(jnp.asarray(a) for a in self.gather(idx, received))

    @functools.cached_property
    def next(self) -> np.ndarray:
        """Each window's successor in its episode (-1: the episode's last)."""
        assert self.prev is not None
        nxt = np.full(len(self.prev), -1, np.int64)
        has = self.prev >= 0
        nxt[self.prev[has]] = np.flatnonzero(has)
        return nxt

    def chains(
        self, starts: np.ndarray, length: int, received: np.ndarray
    ) -> tuple[tuple[np.ndarray, ...], np.ndarray]:
        """The chains of `length` windows from `starts` ([members, S]) for
        `chain_loss`: (image, tau, x, u) [members, S, length, ...], whether each
        place holds a window (a chain is cut short where its episode ends; the
        rest are copies of its first window), the memory each first window
        received, and with hidden parameters each window's (standardised). Also
        the windows whose received memory the chain computes,
        [members, S, length + 1] (-1: none): the chain's own after the first,
        then the window after its last."""
        at = np.empty((*starts.shape, length + 1), np.int64)
        at[..., 0] = starts
        for j in range(1, length + 1):
            before = at[..., j - 1]
            at[..., j] = np.where(before >= 0, self.next[np.maximum(before, 0)], -1)
        real = at[..., :length] >= 0
        q = np.where(real, at[..., :length], starts[..., None])
        assert self.prev is not None
        first = np.take_along_axis(received, starts[..., None], axis=1)
        first = np.where((self.prev[starts] >= 0)[..., None], first, 0.0)
        out = tuple(a[q] for a in (self.image, self.tau, self.x, self.u))
        out += (real, first.astype(np.float32))
        if self.hidden is not None:
            out += (self.hidden[q],)
        at[..., 0] = -1  # what the first received stays as stored
        return out, at


def split_episodes(
    episodes: Sequence[Episode], test_fraction: float, seed: int
) -> tuple[list[Episode], list[Episode]]:
    """A train/test split by episode, fixed by the seed."""
    order = np.random.default_rng([seed, 7]).permutation(len(episodes))
    n_test = int(round(test_fraction * len(episodes)))
    if test_fraction > 0 and len(episodes) > 1:
        n_test = max(1, n_test)
    test = [episodes[i] for i in sorted(order[:n_test])]
    train = [episodes[i] for i in sorted(order[n_test:])]
    if not train:
        raise ValueError(f"No training episodes left from {len(episodes)} episodes.")
    return train, test


_optimiser = optax.scale_by_adam()
# Compiled as one program: op by op, each leaf's zeros were a compilation.
_init_optimiser = eqx.filter_jit(eqx.filter_vmap(_optimiser.init))


def ensemble_loss(
    models: AbstractPolicy,
    image: Array,
    tau: Float[Array, "E B K"],
    x: Float[Array, "E B K n"],
    u: Float[Array, "E B T m"],
    *previous: Array,
    penalty_weight: float | Array,
    pooled: bool = False,
) -> tuple[Array, Float[Array, " E"], Float[Array, "E B mem"] | None]:
    """The sum of every member's `batch_loss` on its own batch, the losses, and
    with memory the memory each window received ([E, B, mem]; else None).
    Members are independent, so the gradient of the sum is each member's own.

    `previous`, for a policy with memory: each window's predecessor (image, tau, x)
    and whether it exists (`_Arrays.gather`), and with stored memory what the
    predecessor received. The predecessor runs from that memory (else zero) and
    passes its memory on, so the gradient reaches the memory through one
    interval: truncated backpropagation through time, one interval deep."""
    # The encoder is unrolled over members: vmapping a convolution over weight sets
    # makes XLA:CPU run it as a grouped convolution, about 3x slower than one
    # batched NHWC convolution per member. The rest (small matmuls) is vmapped.
    z_s = _embedded(models, image, pooled)
    if not previous:

        def one(model, z, t, xx, uu):
            return batch_loss_embedded(
                model, z, t, xx, uu, penalty_weight=penalty_weight
            )

        losses = eqx.filter_vmap(one)(models, z_s, tau, x, u)
        return jnp.sum(losses), losses, None
    prev_image, prev_tau, prev_x, has_prev, *stored = previous
    z_prev = _embedded(models, prev_image, pooled)
    # What each predecessor received: a constant of this step (stored state).
    received = (
        jax.lax.stop_gradient(stored[0])
        if stored
        else jnp.zeros((*has_prev.shape, models.config.memory), tau.dtype)
    )

    def with_memory(model, z, t, xx, uu, zp, tp, xp, has, got):
        m = _passed_on(model, zp, tp, xp, has, got)
        loss = batch_loss_embedded(
            model, z, t, xx, uu, penalty_weight=penalty_weight, memory=m
        )
        return loss, m

    losses, m = eqx.filter_vmap(with_memory)(
        models, z_s, tau, x, u, z_prev, prev_tau, prev_x, has_prev, received
    )
    return jnp.sum(losses), losses, m


def _embedded(models: AbstractPolicy, images: Array, pooled: bool) -> Array:
    """Each member's images [E, B, ...] through its own encoder, [E, B, e]."""
    return jnp.stack(
        [
            embed_batch(member(models, i), images[i], pooled=pooled)
            for i in range(images.shape[0])
        ]
    )


def chain_loss(
    models: AbstractPolicy,
    image: Array,
    tau: Float[Array, "E S L K"],
    x: Float[Array, "E S L K n"],
    u: Float[Array, "E S L T m"],
    real: Array,
    received: Float[Array, "E S mem"],
    hidden: Float[Array, "E S L p"] | None = None,
    *,
    penalty_weight: float | Array,
    pooled: bool = False,
    hidden_weight: float = 0.0,
) -> tuple[Array, Float[Array, " E"], Float[Array, "E S L+1 mem"]]:
    """`ensemble_loss` on chains of windows (`_Arrays.chains`): each chain's first
    window starts from the memory it `received` (a constant of the step: stored
    state), and each window passes its memory to the next. A member's loss is the
    mean over its chains' real windows (`real` [E, S, L]) plus the penalty. Also
    returns what each window received and what each chain's last passes on.

    With `hidden` (each window's standardised hidden parameters), the total adds
    `hidden_weight` times the mean over real windows of the squared error of the
    policy's head (`Fusion.read_hidden`) on the memory each window passes on;
    the losses returned stay the BC losses, comparable with the held-out ones."""
    E, S, L = real.shape
    flat = image.reshape(E, S * L, *image.shape[3:])
    z = _embedded(models, flat, pooled).reshape(E, S, L, -1)

    def one(model, z, t, xx, uu, ok, m0, target):
        def link(m, w):
            zj, tj, xj, uj = w
            loss, passed = jax.vmap(
                lambda a, b, c, d, g: window_loss_and_memory(model, a, b, c, d, g)
            )(zj, tj, xj, uj, m)
            return passed, (loss, m)

        by_place = tuple(jnp.swapaxes(a, 0, 1) for a in (z, t, xx, uu))
        last, (losses, got) = jax.lax.scan(link, m0, by_place)
        count = jnp.maximum(jnp.sum(ok), 1)
        mean = jnp.sum(jnp.where(ok.T, losses, 0.0)) / count
        got = jnp.concatenate([jnp.swapaxes(got, 0, 1), last[:, None]], axis=1)
        bc = mean + penalty_weight * model.penalty()
        if target is None:
            return bc, bc, got
        read = jax.vmap(jax.vmap(model.fusion.read_hidden))(got[:, 1:])
        error = jnp.sum(jnp.where(ok[..., None], (read - target) ** 2, 0.0))
        return bc + hidden_weight * error / count, bc, got

    totals, losses, m = eqx.filter_vmap(one)(
        models, z, tau, x, u, real, jax.lax.stop_gradient(received), hidden
    )
    return jnp.sum(totals), losses, m


def _passed_on(model, zp, tp, xp, has, got) -> Float[Array, "B mem"]:
    """What each window's predecessor (embedded `zp`, `tp`, `xp`, starting from
    `got`) passes on; zero for a window with none."""
    m = jax.vmap(lambda a, b, c, g: passed_memory(model, a, b, c, memory=g))(
        zp, tp, xp, got
    )
    return jnp.where(has[:, None], m, 0.0)


@eqx.filter_jit
def _train_step(models, opt_state, lr, penalty_weight, *batch, loss=ensemble_loss):
    """One step of every member on `batch` for `loss` (`ensemble_loss` or
    `chain_loss`); images already pooled by the encoder's factor. Also returns
    the memory each window received (None without memory)."""

    def total(models):
        t, losses, m = loss(models, *batch, penalty_weight=penalty_weight, pooled=True)
        return t, (losses, m)

    (_, (loss, m)), grads = eqx.filter_value_and_grad(total, has_aux=True)(models)

    models, opt_state = eqx.filter_vmap(_update)(models, opt_state, lr, grads)
    return models, opt_state, loss, m


def _update(model, state, lr, grads):
    """One member's Adam step at rate `lr`."""
    updates, state = _optimiser.update(grads, state)
    updates = jax.tree_util.tree_map(lambda d: -lr * d, updates)
    return eqx.apply_updates(model, updates), state


@eqx.filter_jit
def _eval_loss(models, *arrays):
    members = jax.tree_util.tree_leaves(models)[0].shape[0]
    each = [jnp.broadcast_to(a, (members, *a.shape)) for a in arrays]
    return ensemble_loss(models, *each, penalty_weight=0.0, pooled=True)[1]


@eqx.filter_jit
def _chain_link(models, image, tau, x, u, p_image, p_tau, p_x, has, received):
    """Every member's loss on each of the same windows [members, B], its
    predecessors starting from `received` ([members, B, mem]), and the memory each
    window received."""
    members = jax.tree_util.tree_leaves(models)[0].shape[0]

    def one(i):
        model = member(models, i)
        z = embed_batch(model, image, pooled=True)
        zp = embed_batch(model, p_image, pooled=True)
        m = _passed_on(model, zp, p_tau, p_x, has, received[i])
        losses = jax.vmap(
            lambda a, b, c, d, g: window_loss_embedded(model, a, b, c, d, g)
        )(z, tau, x, u, m)
        return losses, m

    losses, m = zip(*(one(i) for i in range(members)), strict=True)
    return jnp.stack(losses), jnp.stack(m)


def evaluate_loss(
    models: AbstractPolicy, windows: Windows, chunk: int = 256, *, chained: bool = False
) -> np.ndarray:
    """Mean held-out BC loss of every ensemble member; `chained`: a policy with
    memory receives what its episode's chain of intervals passes on, as deployed
    (else each predecessor starts from zero memory)."""
    return _held_out_loss(models, _held_out(models, windows), chunk, chained=chained)


def _held_out(models: AbstractPolicy, windows: Windows) -> _Arrays:
    # Every member sees the same windows: their images are pooled once.
    return _Arrays.of(windows, models.encoder.pool, memory=models.config.memory > 0)


def _held_out_loss(
    models: AbstractPolicy,
    arrays: _Arrays,
    chunk: int,
    mesh: Any = None,
    *,
    chained: bool = False,
) -> np.ndarray:
    if chained and arrays.prev is not None:
        return _chained(models, arrays, chunk, mesh)[0]
    n = len(arrays.u)
    total = None
    for lo in range(0, n, chunk):
        idx = np.arange(lo, min(lo + chunk, n))
        batch = arrays.gather(idx)
        if mesh is not None and jax.process_count() > 1:
            # Host arrays cannot meet arrays that span processes in one call.
            batch = put_replicated(batch, mesh)
        part = to_host(_eval_loss(models, *batch)) * len(idx)
        total = part if total is None else total + part
    assert total is not None
    return total / n


def _chained(
    models: AbstractPolicy, arrays: _Arrays, chunk: int, mesh: Any = None
) -> tuple[np.ndarray, Float[np.ndarray, "E n mem"]]:
    """Each member's loss with each episode's memory chained from its first
    window, and the memory each window received so: the windows at each place in
    the chain run together, after those before them, so each window is run once
    as itself and once as a predecessor."""
    members = jax.tree_util.tree_leaves(models)[0].shape[0]
    n, levels = len(arrays.u), arrays.levels
    received = np.zeros((members, n, models.config.memory), np.float32)
    # One chunk size for every call, so the loss compiles once.
    size = min(chunk, max(len(lv) for lv in levels))
    total = np.zeros(members)
    for level in levels:
        for lo in range(0, len(level), size):
            real = level[lo : lo + size]
            # Padded with copies of a real window, whose results are dropped.
            idx = np.concatenate([real, np.full(size - len(real), real[0])])
            batch = arrays.gather(idx, received)
            if mesh is not None and jax.process_count() > 1:
                batch = put_replicated(batch, mesh)
            losses, m = _chain_link(models, *batch)
            total += to_host(losses)[:, : len(real)].sum(axis=1)
            received[:, real] = to_host(m)[:, : len(real)]
    return total / n, received


ANNEAL_FLOOR = 0.02


def _anneal(cfg: TrainConfig, step: int, seconds: float) -> float:
    if cfg.anneal == 0:
        return 1.0
    progress = step / (cfg.total_steps or cfg.max_steps)
    if cfg.max_seconds is not None:
        progress = max(progress, seconds / cfg.max_seconds)
    into = min(1.0, (progress - (1.0 - cfg.anneal)) / cfg.anneal)
    if into <= 0:
        return 1.0
    return ANNEAL_FLOOR + (1.0 - ANNEAL_FLOOR) * 0.5 * (1.0 + np.cos(np.pi * into))


def _lr(
    cfg: TrainConfig,
    step: int,
    steps_per_epoch: int,
    max_lr: np.ndarray,
    seconds: float = 0.0,
):
    scale = _anneal(cfg, step, seconds)
    if cfg.constant_lr:
        return np.full_like(max_lr, cfg.min_lr * scale)
    cycle = cfg.cycle_epochs * steps_per_epoch
    pos = (step % cycle) / cycle
    tri = 1.0 - abs(2.0 * pos - 1.0)
    return (cfg.min_lr + (max_lr - cfg.min_lr) * tri) * scale


def _batches(n: int, batch: int, seed: int, members: int, epoch: int) -> np.ndarray:
    """[steps, members, batch] indices: each member's own shuffle of the epoch."""
    steps = max(1, n // batch)
    b = min(batch, n)
    out = np.empty((steps, members, b), np.int64)
    for m in range(members):
        perm = np.random.default_rng([seed, m, epoch]).permutation(n)
        out[:, m] = perm[: steps * b].reshape(steps, b)
    return out


@dataclasses.dataclass
class _Schedule:
    max_lr: np.ndarray
    best: np.ndarray
    since_best: np.ndarray
    stopped: np.ndarray
    epoch_sum: np.ndarray
    epoch_steps: int
    seconds: float = 0.0  # training wall time over every invocation

    def to_json(self) -> dict[str, Any]:
        return {
            k: (v.tolist() if isinstance(v, np.ndarray) else v)
            for k, v in dataclasses.asdict(self).items()
        }

    @staticmethod
    def from_json(d: dict[str, Any]) -> _Schedule:
        return _Schedule(
            max_lr=np.asarray(d["max_lr"], np.float64),
            best=np.asarray(d["best"], np.float64),
            since_best=np.asarray(d["since_best"], np.int64),
            stopped=np.asarray(d["stopped"], bool),
            epoch_sum=np.asarray(d["epoch_sum"], np.float64),
            epoch_steps=int(d["epoch_steps"]),
            seconds=float(d.get("seconds", 0.0)),
        )

    def observe(self, loss: np.ndarray, stall: int, stop: int, min_lr: float) -> None:
        """One reading of the watched loss: a member that has not improved on its
        best for `stall` readings has its max rate cut by 5, and stops after
        `stop`."""
        improved = loss < self.best
        self.best = np.where(improved, loss, self.best)
        self.since_best = np.where(improved, 0, self.since_best + 1)
        decay = (self.since_best > 0) & (self.since_best % stall == 0)
        self.max_lr = np.where(
            decay, np.maximum(self.max_lr / 5.0, min_lr), self.max_lr
        )
        self.stopped |= self.since_best >= stop

    def end_epoch(self, cfg: TrainConfig) -> None:
        if cfg.stop_on == "train":
            mean = self.epoch_sum / max(self.epoch_steps, 1)
            self.observe(mean, cfg.stall_epochs, cfg.stop_epochs, cfg.min_lr)
        self.epoch_sum = np.zeros_like(self.epoch_sum)
        self.epoch_steps = 0


def _in_evaluations(epochs: int, steps_per_epoch: int, eval_every: int) -> int:
    """A span of epochs as a count of held-out evaluations (at least one)."""
    return max(1, round(epochs * steps_per_epoch / eval_every))


def _why_stopped(cfg: TrainConfig, schedule: _Schedule, step: int) -> str | None:
    if schedule.stopped.all():
        return (
            f"every member's {cfg.stop_on} loss went {cfg.stop_epochs} epochs "
            f"without a new best (step {step})"
        )
    if cfg.max_seconds is not None and schedule.seconds >= cfg.max_seconds:
        return f"wall-clock budget of {cfg.max_seconds:.0f} s spent (step {step})"
    return None


def stop_reason(header: dict[str, Any]) -> str | None:
    """Why a run stopped before its step limit, from its checkpoint header; None
    while it has not."""
    return header.get("stop")


def _save(
    run_dir: Path, models, opt_state, step, schedule, policy_cfg, cfg, stop
) -> None:
    header = {
        "stop": stop,
        "kind": "train_state",
        "policy": policy_cfg.to_json(),
        "train": dataclasses.asdict(cfg),
        "ensemble": cfg.seeds,
        "step": step,
        "schedule": schedule.to_json(),
    }
    state = to_host((models, opt_state))
    if is_writer():
        ckpt.save(run_dir / runs.CHECKPOINT, header, state)


def load_train_state(path: str | Path):
    """(header, ensemble, optimiser state) from a training checkpoint."""
    header, payload = ckpt.read(path)
    policy_cfg = checked_header(path, header)

    def build():
        models = untrained(policy_cfg, header["ensemble"])
        return models, _init_optimiser(eqx.filter(models, eqx.is_array))

    models, opt_state = ckpt.restore(payload, eqx.filter_eval_shape(build))
    return header, models, opt_state


def train(
    run_dir: str | Path,
    policy_cfg: PolicyConfig,
    cfg: TrainConfig,
    episodes: Sequence[Episode],
    *,
    resume: bool = False,
    init_from: str | Path | None = None,
    progress: bool = True,
) -> AbstractPolicy:
    """Train `cfg.seeds` members of `policy_cfg` on `episodes`; writes the checkpoint,
    `metrics.jsonl` and `config.json` under `run_dir` and returns the ensemble."""
    run_dir = Path(run_dir)
    run_dir.mkdir(parents=True, exist_ok=True)
    train_eps, test_eps = split_episodes(episodes, cfg.test_fraction, cfg.seed)
    if cfg.stop_on == "test" and not test_eps:
        raise ValueError(
            "stop_on='test' needs held-out episodes: set test_fraction > 0 and "
            f"give more than one episode (got {len(episodes)})."
        )
    base_windows = make_windows(train_eps, cfg.T, hidden=cfg.hidden)
    test_windows = make_windows(test_eps, cfg.T) if test_eps else None
    width = 0 if base_windows.hidden is None else base_windows.hidden.shape[1]
    if policy_cfg.hidden != width:
        raise ValueError(
            f"The policy's head reads {policy_cfg.hidden} hidden parameters "
            f"(PolicyConfig.hidden), but TrainConfig.hidden {cfg.hidden} holds "
            f"{width} numbers a window."
        )

    if cfg.stored_memory and policy_cfg.memory == 0:
        raise ValueError(
            "stored_memory needs a policy with memory (PolicyConfig.memory > 0)."
        )
    if resume and (run_dir / runs.CHECKPOINT).exists():
        models, opt_state, step, schedule = _resumed(run_dir, policy_cfg, cfg)
    else:
        models, opt_state, schedule = _fresh(
            run_dir, policy_cfg, cfg, base_windows, init_from
        )
        step = 0
    mesh = None
    if cfg.devices > 1:
        mesh = make_mesh(cfg.devices, cfg.seeds, min(cfg.per_step, len(base_windows)))
        models, opt_state = put_members((models, opt_state), mesh)
    test_arrays = None if test_windows is None else _held_out(models, test_windows)
    feed = _Feed(cfg, policy_cfg, train_eps, base_windows, mesh)
    # A jax Partial is compared by its function and weight, so a grid's repeated
    # calls of train() (one per tracked evaluation) reuse the compiled step,
    # where a functools.partial is a new static argument, compiled again.
    loss_of: Any = (
        jax.tree_util.Partial(chain_loss, hidden_weight=cfg.hidden_weight)
        if cfg.chain
        else ensemble_loss
    )
    if step:
        feed.resume_received(run_dir / runs.RECEIVED, step, models)
    steps_per_epoch = feed.steps_per_epoch

    bar = Progress(
        TextColumn("[bold]{task.description}"),
        BarColumn(),
        TextColumn("{task.completed}/{task.total}"),
        TextColumn("loss {task.fields[loss]}"),
        TextColumn("lr {task.fields[lr]}"),
        TextColumn("{task.fields[rate]} steps/s"),
        TimeElapsedColumn(),
        disable=not progress,
        transient=False,
    )
    t_last, s_last = time.perf_counter(), step
    with bar:
        task = bar.add_task(
            f"train {policy_cfg.model} T={cfg.T}",
            total=cfg.max_steps,
            completed=step,
            loss="-",
            lr="-",
            rate="-",
        )
        # The stall/stop spans in epochs, as counts of held-out readings.
        held_out_rule = (
            _in_evaluations(cfg.stall_epochs, steps_per_epoch, cfg.eval_every),
            _in_evaluations(cfg.stop_epochs, steps_per_epoch, cfg.eval_every),
        )
        batch = feed.batch(step)
        while _why_stopped(cfg, schedule, step) is None and step < cfg.max_steps:
            t_step = time.perf_counter()
            lr = _lr(cfg, step, steps_per_epoch, schedule.max_lr, schedule.seconds)
            lr = np.where(schedule.stopped, 0.0, lr)
            lr_in = np.asarray(lr, np.float32)
            models, opt_state, loss, received = _train_step(
                models,
                opt_state,
                jnp.asarray(lr_in) if mesh is None else put_members(lr_in, mesh),
                cfg.penalty_weight,
                *batch,
                loss=loss_of,
            )
            # The step runs asynchronously: gather the next batch meanwhile. With
            # stored memory that batch starts from what this step's windows
            # received, so it waits for the step: a resumed run, whose memory is
            # saved after each step, then gathers the very same batches.
            feed.store(step, received)
            if step + 1 < cfg.max_steps:
                batch = feed.batch(step + 1)
            loss = np.asarray(to_host(loss), np.float64)
            if not np.all(np.isfinite(loss)):
                raise FloatingPointError(
                    f"Training loss became non-finite at step {step}: {loss.tolist()}."
                )
            step += 1
            schedule.seconds += agree(time.perf_counter() - t_step)
            schedule.epoch_sum += loss
            schedule.epoch_steps += 1
            if step % steps_per_epoch == 0:
                schedule.end_epoch(cfg)
            done = (
                step >= cfg.max_steps or _why_stopped(cfg, schedule, step) is not None
            )
            if step % cfg.eval_every == 0 or done:
                now = time.perf_counter()
                rate = (step - s_last) / max(now - t_last, 1e-9)
                t_last, s_last = now, step
                test = (
                    _held_out_loss(
                        models, test_arrays, 256, mesh, chained=cfg.stored_memory
                    ).tolist()
                    if test_arrays is not None
                    else None
                )
                if cfg.stop_on == "test" and test is not None:
                    schedule.observe(np.asarray(test), *held_out_rule, cfg.min_lr)
                row = {
                    "step": step,
                    "epoch": step / steps_per_epoch,
                    "train_loss": loss.tolist(),
                    "test_loss": test,
                    "lr": lr.tolist(),
                    "steps_per_s": rate,
                }
                if is_writer():
                    runs.append_jsonl(run_dir / runs.METRICS, row)
                bar.update(task, rate=f"{rate:.1f}")
            # A held-out reading may just have stopped the run: save it now.
            stop = _why_stopped(cfg, schedule, step)
            if step % cfg.checkpoint_every == 0 or done or stop is not None:
                # The stored memory first: a checkpoint never points past it.
                feed.save_received(run_dir / runs.RECEIVED, step)
                _save(run_dir, models, opt_state, step, schedule, policy_cfg, cfg, stop)
            bar.update(
                task,
                completed=step,
                loss=f"{float(np.mean(loss)):.4g}",
                lr=f"{float(np.mean(lr)):.2g}",
            )
    return to_host(models) if jax.process_count() > 1 else models


def _resumed(
    run_dir: Path, policy_cfg: PolicyConfig, cfg: TrainConfig
) -> tuple[AbstractPolicy, Any, int, _Schedule]:
    """Weights, optimiser, step and schedule from the run's own checkpoint."""
    header, models, opt_state = load_train_state(run_dir / runs.CHECKPOINT)
    saved = PolicyConfig.from_json(header["policy"])
    if saved != policy_cfg or header["ensemble"] != cfg.seeds:
        raise ValueError(
            f"Cannot resume {run_dir}: its checkpoint has {header['ensemble']} "
            f"members of {saved}, this run asks for {cfg.seeds} of {policy_cfg}."
        )
    step = int(header["step"])
    # Rows logged after the checkpoint are redone from it.
    if is_writer():
        runs.keep_jsonl(run_dir / runs.METRICS, lambda r: r["step"] <= step)
    return models, opt_state, step, _Schedule.from_json(header["schedule"])


def _fresh(
    run_dir: Path,
    policy_cfg: PolicyConfig,
    cfg: TrainConfig,
    windows: Windows,
    init_from: str | Path | None,
) -> tuple[AbstractPolicy, Any, _Schedule]:
    """A new run: new or warm-started weights, a fresh optimiser and schedule, and
    the run's config and empty metrics written."""
    E = cfg.seeds
    if init_from is not None:
        _, models, _ = load_train_state(init_from)
        got = jax.tree_util.tree_leaves(models)[0].shape[0]
        if got != E:
            raise ValueError(
                f"Warm start from {init_from}: it has {got} members, "
                f"this run trains {E}."
            )
    else:
        models = make_ensemble(
            policy_cfg, Normaliser.fit(windows, policy_cfg.action), E, cfg.seed
        )
    opt_state = _init_optimiser(eqx.filter(models, eqx.is_array))
    schedule = _Schedule(
        max_lr=np.full(E, cfg.min_lr * cfg.lr_ratio),
        best=np.full(E, np.inf),
        since_best=np.zeros(E, np.int64),
        stopped=np.zeros(E, bool),
        epoch_sum=np.zeros(E),
        epoch_steps=0,
    )
    if is_writer():
        write_json_atomic(
            run_dir / runs.CONFIG,
            {"policy": policy_cfg.to_json(), "train": dataclasses.asdict(cfg)},
        )
        runs.write_jsonl(run_dir / runs.METRICS, [])
    return models, opt_state, schedule


class _Feed:
    """The batches of a run: each epoch's windows (re-drawn per epoch with image
    drops), each member's own shuffle of them, gathered on the host and placed on
    the devices. One epoch's arrays and order are kept at a time."""

    def __init__(
        self,
        cfg: TrainConfig,
        policy_cfg: PolicyConfig,
        episodes: Sequence[Episode],
        windows: Windows,
        mesh: Any,
    ):
        self.cfg, self.episodes, self.windows, self.mesh = cfg, episodes, windows, mesh
        self.pool = policy_cfg.encoder.pool
        self.memory_width = policy_cfg.memory
        # The hidden parameters' mean and scale over the training windows: the
        # head's targets are standardised, so each weighs alike whatever its unit.
        self.hidden = None
        if windows.hidden is not None:
            sd = windows.hidden.std(0)
            self.hidden = (windows.hidden.mean(0), np.where(sd > 0, sd, 1.0))
        self.steps_per_epoch = max(1, len(windows) // cfg.batch_size)
        self._arrays: dict[int, _Arrays] = {}
        self._order: dict[int, np.ndarray] = {}
        # Stored memory: what each window of the current epoch's arrays last
        # received, [members, windows, mem]; and each gathered step's indices
        # until its result is stored.
        self._received: np.ndarray | None = None
        self._drawn: dict[int, tuple[int, np.ndarray]] = {}
        self._resumed: dict[int, np.ndarray] = {}

    def _key(self, epoch: int) -> int:
        """Which windows an epoch trains on: its own when images drop, else one
        set for the whole run."""
        return epoch if self.cfg.p_drop else 0

    def _epoch_arrays(self, epoch: int) -> _Arrays:
        cfg = self.cfg
        key = self._key(epoch)
        if key not in self._arrays:
            self._arrays.clear()
            w = self.windows
            if cfg.p_drop:
                rng = np.random.default_rng([cfg.seed, 11, epoch])
                w = make_windows(
                    self.episodes, cfg.T, p_drop=cfg.p_drop, rng=rng, hidden=cfg.hidden
                )
            self._arrays[key] = _Arrays.of(
                w, self.pool, memory=self.memory_width > 0, hidden=self.hidden
            )
            if cfg.stored_memory:
                # Windows re-drawn with image drops are new chains: start afresh,
                # unless a resumed run saved these very windows' memory.
                shape = (cfg.seeds, len(w), self.memory_width)
                saved = self._resumed.pop(key, None)
                ok = saved is not None and saved.shape == shape
                self._received = saved if ok else np.zeros(shape, np.float32)
        return self._arrays[key]

    def save_received(self, path: Path, step: int) -> None:
        if self._received is None or not is_writer():
            return
        buf = io.BytesIO()
        key = self._key(step // self.steps_per_epoch)
        np.savez(buf, received=self._received, step=step, key=key)
        write_bytes_atomic(path, buf.getvalue())

    def resume_received(self, path: Path, step: int, models: AbstractPolicy) -> None:
        """The stored memory saved with the checkpoint of `step`, if it is there.
        Else (a run carried to another machine leaves it behind: it holds every
        training window's memory, hundreds of MB) the resumed weights refill it,
        chaining each episode's memory from its first window as the held-out
        loss does: what the stored memory holds, but from the newest weights
        instead of those of each window's last draw."""
        if not self.cfg.stored_memory:
            return
        if path.exists():
            try:
                # Opened here: np.load leaks its own handle on a torn zip.
                with path.open("rb") as f, np.load(f) as z:
                    if int(z["step"]) == step:
                        self._resumed[int(z["key"])] = np.asarray(z["received"])
                        return
            except (OSError, ValueError, KeyError, EOFError, BadZipFile) as e:
                raise ckpt.CheckpointError(
                    f"{path}: stored memory unreadable ({e}); delete it to refill "
                    "it from the checkpoint's weights."
                ) from None
        arrays = self._epoch_arrays(step // self.steps_per_epoch)
        self._received = _chained(models, arrays, 256, self.mesh)[1]

    def batch(self, step: int) -> tuple[jax.Array, ...]:
        cfg = self.cfg
        epoch, within = divmod(step, self.steps_per_epoch)
        if epoch not in self._order:
            self._order.clear()
            # With chains: each member's chains start at its shuffle's windows.
            self._order[epoch] = _batches(
                len(self.windows), cfg.per_step, cfg.seed, cfg.seeds, epoch
            )
        arrays = self._epoch_arrays(epoch)
        idx = self._order[epoch][within]
        if cfg.chain:
            assert self._received is not None
            out, computed = arrays.chains(idx, cfg.chain, self._received)
        else:
            out, computed = arrays.gather(idx, self._received), idx
        if self._received is not None:
            self._drawn[step] = (self._key(epoch), computed)
        if self.mesh is not None:
            return put_batch(out, self.mesh)
        return tuple(jnp.asarray(a) for a in out)

    def store(self, step: int, received: Any) -> None:
        """Keep what the windows of `step`'s batch received (stored memory)."""
        drawn = self._drawn.pop(step, None)
        if drawn is None or self._received is None:
            return
        key, at = drawn
        if key not in self._arrays:  # the epoch's windows were re-drawn since
            return
        m = np.asarray(to_host(received), np.float32)
        E, width = len(at), m.shape[-1]
        at, m = at.reshape(E, -1), m.reshape(E, -1, width)
        for i in range(E):
            some = at[i] >= 0
            self._received[i, at[i, some]] = m[i, some]
