"""Environment and disk faults: an unstable simulation mid-rollout, and a full disk
while a checkpoint or an episode is written."""

import asyncio
import errno
import time

import numpy as np
import pytest

from infuser.core.actions import ActionSpec
from infuser.learn import atomic
from infuser.learn import checkpoint as ckpt
from infuser.sim import envs
from infuser.sim.data import collect_to_store
from infuser.sim.data.dataset import (
    complete_indices,
    create_or_open,
    read_episode,
    write_episode,
)
from infuser.sim.envs import BallInCupEnv, OscillatorConfig, PhysicsError
from infuser.sim.evaluate import policy_rollouts, summarise

from .helpers import tiny_policy

# The slow tier (make test-slow): minutes of training or real processes.
pytestmark = pytest.mark.slow


class _Blows(BallInCupEnv):
    """Ball-in-Cup whose cup is flung at an impossible speed at step 3: MuJoCo
    flags the state and resets it, as it does for a real instability."""

    def step(self, action):
        if self._step == 3:
            self.data.qvel[:] = 1e30
        return super().step(action)


def _bic_policy(key):
    cfg = envs.default_config("bic")
    return tiny_policy(
        "sb",
        key,
        image_shape=(cfg.image_size, cfg.image_size, 3),
        sensor_dim=BallInCupEnv(cfg).sensor_dim,
        samples_per_step=cfg.N,
        action=ActionSpec(2),
    )


@pytest.mark.slow
def test_an_unstable_simulation_fails_its_rollout_and_the_rest_go_on(getkey):
    cfg = envs.default_config("bic")
    env = _Blows(cfg)
    env.reset(seed=0)
    for _ in range(3):
        env.step(np.zeros(2))
    with pytest.raises(PhysicsError, match="unstable at t="):
        env.step(np.zeros(2))

    policy = _bic_policy(getkey())
    made = []

    def make_env(faulty=(1,)):
        made.append(None)
        return (_Blows if len(made) - 1 in faulty else BallInCupEnv)(cfg)

    seeds = [11, 12, 13]
    rolls, _ = policy_rollouts(make_env, policy, seeds)
    assert rolls[1].failed is not None and rolls[1].failed.startswith("step 3:")
    assert rolls[1].steps == 3
    made.clear()
    clean, _ = policy_rollouts(lambda: make_env(faulty=()), policy, [11, 13])
    # The other rollouts are exactly what they are without the faulty one.
    assert [rolls[0], rolls[2]] == clean
    stats = summarise(rolls, envs.success_threshold("bic"))
    assert stats["failed"] == 1 and stats["rollouts"] == 3


def _full_disk_after(monkeypatch, target, name, calls: int, *, slow: float = 0.0):
    """Make `target.name` raise ENOSPC from its `calls`-th call on. With `slow`,
    `target.name` is a coroutine function and each call before that one waits
    `slow` seconds before it writes."""
    real = getattr(target, name)
    seen = [0]

    def full():
        seen[0] += 1
        if seen[0] >= calls:
            raise OSError(errno.ENOSPC, "No space left on device")

    def fake(*args, **kwargs):
        full()
        return real(*args, **kwargs)

    async def slow_fake(*args, **kwargs):
        full()
        await asyncio.sleep(slow)
        return await real(*args, **kwargs)

    monkeypatch.setattr(target, name, slow_fake if slow else fake)


def test_a_full_disk_during_a_checkpoint_write_keeps_the_previous(
    tmp_path, monkeypatch
):
    path = tmp_path / "c.ckpt"
    ckpt.save(path, {"step": 1}, {"w": np.ones(1000, np.float32)})
    _full_disk_after(monkeypatch, atomic.os, "fsync", 1)
    with pytest.raises(OSError, match="No space left.*c.ckpt.*previous file is intact"):
        ckpt.save(path, {"step": 2}, {"w": np.zeros(1000, np.float32)})
    monkeypatch.undo()
    header, _ = ckpt.read(path)
    assert header["step"] == 1
    assert [p.name for p in tmp_path.iterdir()] == ["c.ckpt"]  # no temporary left


def test_a_full_disk_during_an_episode_write_keeps_the_others(tmp_path, monkeypatch):
    import zarr.storage

    src = tmp_path / "src"
    collect_to_store(
        "oscillator", OscillatorConfig(max_steps=12), 3, src, workers=1, progress=False
    )
    out = tmp_path / "ds"
    create_or_open(out, {"env": "oscillator"})

    def write(i):
        ep, extras = read_episode(src, i)
        write_episode(
            out,
            i,
            ep,
            rewards=extras["reward"],
            privileged=extras["privileged"],
            attrs={},
        )

    write(0), write(1)
    # The disk fills up a few chunk files into the third episode. zarr writes an
    # array's chunks concurrently and does not wait for the others when one fails,
    # so the chunk writes already under way are made slow: they land after the
    # error has reached the caller, as they do on a loaded machine.
    _full_disk_after(monkeypatch, zarr.storage.LocalStore, "set", 4, slow=0.3)
    with pytest.raises(OSError, match="No space left.*episode 2 .*intact"):
        write(2)
    time.sleep(0.6)  # any write still under way would have landed by now
    monkeypatch.undo()
    assert complete_indices(out) == [0, 1]
    assert not [p for p in (out / "episodes").iterdir() if p.name.startswith(".")]
    for i in (0, 1):
        np.testing.assert_array_equal(
            read_episode(out, i)[0].sensor_values(),
            read_episode(src, i)[0].sensor_values(),
        )
    write(2)  # with space again, the episode is written whole
    assert complete_indices(out) == [0, 1, 2]
    read_episode(out, 2)


def test_dagger_keeps_nothing_of_a_rollout_an_unstable_simulation_ends(
    getkey, monkeypatch
):
    import dataclasses

    from infuser.lab import dagger

    cfg = envs.default_config("bic")
    made = []

    def make(name, **config):
        made.append(None)
        return (_Blows if len(made) == 2 else BallInCupEnv)(cfg)

    monkeypatch.setattr(dagger.envs, "make", make)
    policy = _bic_policy(getkey())
    got = dagger.dagger_episodes("bic", dataclasses.asdict(cfg), policy, [11, 12, 13])
    assert isinstance(got[1], str) and got[1].startswith("step 3:")
    assert not isinstance(got[0], str) and not isinstance(got[2], str)
