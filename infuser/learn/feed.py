"""The batches of a run: the train/test split, each member's shuffle, and
the windows (with image drops and stored memory) gathered on the host."""

from __future__ import annotations

import io
from collections.abc import Sequence
from pathlib import Path
from typing import Any
from zipfile import BadZipFile

import jax
import jax.numpy as jnp
import numpy as np

from infuser.core.config import PolicyConfig
from infuser.core.policies import AbstractPolicy
from infuser.core.streams import Episode, Windows, make_windows
from infuser.learn import checkpoint as ckpt
from infuser.learn.arrays import _Arrays
from infuser.learn.atomic import write_bytes_atomic
from infuser.learn.chain import _chained
from infuser.learn.config import TrainConfig
from infuser.learn.sharding import (
    is_writer,
    put_batch,
    to_host,
)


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


def _batches(
    n: int, batch: int, seed: int, members: int, epoch: int, steps: int = 0
) -> np.ndarray:
    """[steps, members, batch] indices: each member's own shuffle of the epoch.
    With `steps`, an epoch of that many steps whatever n: an epoch of fewer
    windows (continue-mode windows, one per delivered image) wraps round its
    shuffle."""
    steps = steps or max(1, n // batch)
    b = min(batch, n)
    out = np.empty((steps, members, b), np.int64)
    for m in range(members):
        perm = np.random.default_rng([seed, m, epoch]).permutation(n)
        out[:, m] = np.resize(perm, steps * b).reshape(steps, b)
    return out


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
        self.ahead = policy_cfg.actions_ahead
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
                    self.episodes,
                    cfg.T,
                    p_drop=cfg.p_drop,
                    rng=rng,
                    hidden=cfg.hidden,
                    ahead=self.ahead,
                    delay=cfg.delay,
                    stretch=cfg.stretch,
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
        arrays = self._epoch_arrays(epoch)
        if epoch not in self._order:
            self._order.clear()
            # With chains: each member's chains start at its shuffle's windows.
            self._order[epoch] = _batches(
                len(arrays.u),
                cfg.per_step,
                cfg.seed,
                cfg.seeds,
                epoch,
                self.steps_per_epoch if cfg.stretch else 0,
            )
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
