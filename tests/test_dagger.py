"""DAgger: the policy drives, the expert labels, and the store holds the
aggregate. Checked against the evaluation loop's own record of what the policy
did, and against a replay of the environment under those actions."""

import dataclasses
import json

import numpy as np
import pytest

from infuser.cli import main
from infuser.core.actions import ActionSpec
from infuser.core.config import EncoderConfig, PolicyConfig
from infuser.experiment.configs import get_preset
from infuser.experiment.grid import Grid
from infuser.experiment.presets import Dagger
from infuser.lab.dagger import collect_dagger, dagger_episodes
from infuser.learn.config import TrainConfig
from infuser.learn.ensemble import load_policy, member
from infuser.learn.loop import train
from infuser.learn.runs import CHECKPOINT
from infuser.sim import envs
from infuser.sim.data import DatasetError, collect_to_store, load_episodes, read_episode
from infuser.sim.data.collect import expert_episode
from infuser.sim.data.dataset import (
    DAGGER,
    complete_indices,
    create_or_open,
    dagger_record,
    metadata,
)
from infuser.sim.envs import OscillatorConfig
from infuser.sim.evaluate import policy_rollouts

# The slow tier (make test-slow): minutes of training or real processes.
pytestmark = pytest.mark.slow

ENV = OscillatorConfig(image_size=16, N=5, max_steps=12)


@pytest.fixture(scope="module")
def trained(tmp_path_factory):
    """An expert store of 3 episodes and a 2-member checkpoint trained on it
    (with memory, so the rollouts pass it from interval to interval)."""
    root = tmp_path_factory.mktemp("dagger")
    data = root / "ds"
    collect_to_store("oscillator", ENV, 3, data, workers=1, progress=False)
    pc = PolicyConfig(
        model="infuser",
        image_shape=(16, 16, 3),
        sensor_dim=4,
        samples_per_step=ENV.N,
        action=ActionSpec(2),
        encoder=EncoderConfig(width=4, embed=8),
        memory=3,
    )
    tc = TrainConfig(
        T=2, batch_size=8, seeds=2, max_steps=3, eval_every=1000, test_fraction=0.0
    )
    train(root / "run", pc, tc, load_episodes(data), progress=False)
    return data, root / "run" / CHECKPOINT


def _policy(ckpt, i=0):
    ensemble, _ = load_policy(ckpt)
    return member(ensemble, i)


def test_the_policy_drives_and_each_step_is_labelled_by_the_expert(trained):
    data, ckpt = trained
    cfg = dict(metadata(data)["env_config"])
    policy, seeds = _policy(ckpt), [11, 12]
    got = dagger_episodes("oscillator", cfg, policy, seeds)
    # The evaluation loop's record of the actions the policy took, on its own.
    _, frames = policy_rollouts(
        lambda: envs.make("oscillator", **cfg), policy, seeds, record=2
    )
    for out, steps, seed in zip(got, frames, seeds, strict=True):
        assert not isinstance(out, str)
        ep, rewards, _ = out
        assert ep.num_steps == len(steps) == len(rewards)
        # The high-rate stream is the one the policy's actions produced ...
        seen = np.concatenate([steps[0]["x"][-1:], *[f["x"] for f in steps[1:]]])
        np.testing.assert_allclose(ep.sensor_values()[: len(seen)], seen)
        # ... and the label of each step is the expert's action in the state a
        # replay under those actions reaches.
        env = envs.make("oscillator", **cfg)
        _, info = env.reset(seed=seed)
        executed = []
        for k, f in enumerate(steps):
            want = env.action_spec.stored(np.asarray(env.expert(info), np.float32))
            np.testing.assert_allclose(ep.actions.values[k], want, atol=1e-6)
            executed.append(f["action"])
            _, _, _, _, info = env.step(f["action"])
        assert not np.allclose(ep.actions.values, np.stack(executed), atol=1e-3)


def test_with_beta_one_the_expert_drives_every_step(trained):
    data, ckpt = trained
    cfg = dict(metadata(data)["env_config"])
    (out,) = dagger_episodes("oscillator", cfg, _policy(ckpt), [5], beta=1.0)
    env = envs.make("oscillator", **cfg)
    want, rewards, _ = expert_episode(env, env.expert, 5)
    assert not isinstance(out, str)
    np.testing.assert_array_equal(out[0].sensor_values(), want.sensor_values())
    np.testing.assert_array_equal(out[0].actions.values, want.actions.values)
    np.testing.assert_array_equal(out[1], rewards)
    with pytest.raises(ValueError, match="beta must be in"):
        dagger_episodes("oscillator", cfg, _policy(ckpt), [5], beta=1.5)


def test_a_store_takes_dagger_episodes_after_its_expert_ones_and_resumes(
    trained, tmp_path
):
    src, ckpt = trained
    data = tmp_path / "ds"
    collect_to_store("oscillator", ENV, 3, data, workers=1, progress=False)
    stats = collect_dagger(data, ckpt, 3, source="t0", batch=2)
    assert stats["new_episodes"] == 3 and stats["first"] == 3
    assert len(load_episodes(data)) == 6
    # Member i % 2 rolled out episode i, on the store's own seeds.
    for i in (3, 4, 5):
        attrs = read_episode(data, i)[1]["attrs"]
        assert attrs["dagger"]["member"] == i % 2
    assert dagger_record(data) == [
        {"source": "t0", "beta": 0.0, "first": 3, "count": 3, "failed": []}
    ]
    assert collect_dagger(data, ckpt, 3, source="t0")["new_episodes"] == 0
    # More DAgger episodes from the same source go on from where they stopped.
    assert collect_dagger(data, ckpt, 4, source="t0")["new_episodes"] == 1
    with pytest.raises(DatasetError, match="already holds DAgger episodes"):
        collect_dagger(data, ckpt, 4, source="t0", beta=0.5)
    # A second round, from another policy, begins where the first ends.
    stats = collect_dagger(data, ckpt, 2, source="t1", batch=2)
    assert (stats["round"], stats["first"], stats["new_episodes"]) == (1, 7, 2)
    assert [r["first"] for r in dagger_record(data)] == [3, 7]
    assert complete_indices(data) == list(range(9))
    with pytest.raises(DatasetError, match="the round from 't1' follows it"):
        collect_dagger(data, ckpt, 5, source="t0")
    assert collect_dagger(data, ckpt, 4, source="t0")["new_episodes"] == 0
    with pytest.raises(DatasetError, match="from index 3, where its expert"):
        collect_to_store("oscillator", ENV, 4, data, workers=1, progress=False)
    # Fewer expert episodes than it has is still fine.
    collect_to_store("oscillator", ENV, 3, data, workers=1, progress=False)

    (data / DAGGER).write_text(json.dumps({"source": "t0"}))
    with pytest.raises(DatasetError, match="a DAgger record is"):
        collect_dagger(data, ckpt, 4, source="t0")
    (data / DAGGER).write_text('{"source": ')
    with pytest.raises(DatasetError, match="unreadable DAgger record"):
        dagger_record(data)


def test_the_command_adds_episodes_and_refuses_bad_input(trained, tmp_path):
    _, ckpt = trained
    data = tmp_path / "ds"
    collect_to_store("oscillator", ENV, 2, data, workers=1, progress=False)
    run = ["dagger", "--data", str(data), "--checkpoint", str(ckpt)]
    assert main([*run, "--episodes", "2"]) == 0
    assert dagger_record(data)[0]["source"] == CHECKPOINT
    assert len(load_episodes(data)) == 4
    assert main([*run, "--episodes", "0"]) == 2
    empty = tmp_path / "empty"
    create_or_open(empty, {"env": "oscillator", "env_config": {}, "seed": 0})
    assert (
        main(
            ["dagger", "--data", str(empty), "--checkpoint", str(ckpt)]
            + ["--episodes", "1"]
        )
        == 2
    )
    assert not (empty / DAGGER).exists()


def test_a_grid_adds_the_dagger_episodes_of_its_source_t0(tmp_path):
    smoke = get_preset("smoke")
    exp = dataclasses.replace(
        smoke, name="smoke-dagger", dagger={"oscillator": (Dagger("smoke", 3),)}
    )
    assert exp.variant("oscillator") == "dagger=3"
    g = Grid(tmp_path, "oscillator", exp, seeds=2, log=lambda s: None)
    with pytest.raises(RuntimeError, match="run that grid's T0 first"):
        g.collect()
    assert not g.data.exists(), "a grid without its DAgger source collected data"
    base = Grid(tmp_path, "oscillator", smoke, seeds=2, log=lambda s: None)
    base.throttled(["infuser"], [2])
    g.collect()
    assert len(g.episodes) == smoke.episodes + 3
    assert dagger_record(g.data)[0]["source"] == "smoke/infuser/T2"
    # A second round's source must hold the rounds before it: smoke holds none.
    twice = dataclasses.replace(
        exp, name="smoke-dagger2", dagger={"oscillator": (Dagger("smoke", 3),) * 2}
    )
    with pytest.raises(ValueError, match="the DAgger rounds before this one"):
        Grid(tmp_path, "oscillator", twice, seeds=2, log=lambda s: None).collect()
    other = dataclasses.replace(
        exp, name="smoke-dagger-more", episodes=smoke.episodes + 1
    )
    with pytest.raises(ValueError, match="needs that preset's data"):
        Grid(tmp_path, "oscillator", other, seeds=2, log=lambda s: None).collect()
    with pytest.raises(ValueError, match="beta in"):
        Dagger("smoke", 3, beta=2.0)


def test_a_collection_cut_short_resumes_where_its_dagger_episodes_begin(
    trained, tmp_path, monkeypatch
):
    from infuser.lab import dagger

    _, ckpt = trained
    data = tmp_path / "ds"
    collect_to_store("oscillator", ENV, 3, data, workers=1, progress=False)
    real, calls = dagger.dataset.write_episode, []

    def cut(*args, **kwargs):
        calls.append(None)
        if len(calls) == 2:
            raise OSError(28, "No space left on device")
        real(*args, **kwargs)

    monkeypatch.setattr(dagger.dataset, "write_episode", cut)
    with pytest.raises(OSError):
        collect_dagger(data, ckpt, 4, source="t0", batch=4)
    monkeypatch.undo()
    # One DAgger episode was written before the fault; it is not taken for an
    # expert episode, and the rest follow it.
    assert dagger_record(data)[0]["first"] == 3
    assert collect_dagger(data, ckpt, 4, source="t0")["new_episodes"] == 3
    assert [i for i in range(7) if "dagger" in read_episode(data, i)[1]["attrs"]] == [
        3,
        4,
        5,
        6,
    ]
