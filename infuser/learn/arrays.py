"""A training set's windows as the train step takes them."""

from __future__ import annotations

import dataclasses
import functools

import jax
import jax.numpy as jnp
import numpy as np

from infuser.core.nn import pool_images
from infuser.core.streams import Windows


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
        # A chunking policy's targets run on past the window (`Windows.ahead`).
        u = (
            windows.u
            if windows.ahead is None
            else np.concatenate([windows.u, windows.ahead], axis=1)
        )
        return _Arrays(image, windows.tau, windows.x, u, prev, targets)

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
