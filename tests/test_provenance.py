"""A checkpoint knows its environment: training records it in the header, the
grid layout gives it for checkpoints from before, and evaluation refuses an
environment whose streams the policy cannot read, naming the field."""

import dataclasses

import pytest

from infuser.core.actions import ActionSpec
from infuser.core.config import EncoderConfig, PolicyConfig
from infuser.experiment.configs import get_preset
from infuser.experiment.provenance import checkpoint_env, env_record
from infuser.learn.config import TrainConfig
from infuser.learn.ensemble import load_policy
from infuser.learn.loop import train
from infuser.learn.runs import CHECKPOINT
from infuser.sim import envs
from infuser.sim.data import collect_episodes
from infuser.sim.envs import OscillatorConfig
from infuser.sim.evaluate import evaluate_checkpoint

VBIC = env_record(
    "vbic", dataclasses.replace(envs.default_config("vbic"), proprio_in_stream=True)
)


def test_training_records_the_environment_in_the_header(tmp_path):
    cfg = OscillatorConfig(image_size=16, N=5, max_steps=20)
    episodes = collect_episodes("oscillator", cfg, 3)
    pc = PolicyConfig(
        model="sb",
        image_shape=(16, 16, 3),
        sensor_dim=4,
        samples_per_step=5,
        action=ActionSpec(2),
        encoder=EncoderConfig(width=4, embed=8),
    )
    tc = TrainConfig(T=2, batch_size=8, seeds=1, max_steps=2, test_fraction=0.0)
    record = env_record("oscillator", cfg)
    train(tmp_path, pc, tc, episodes, progress=False, env=record)
    _, header = load_policy(tmp_path / CHECKPOINT)
    assert header["env"] == record
    name, got = checkpoint_env(tmp_path / CHECKPOINT, header)
    assert (name, got) == ("oscillator", cfg)
    # The policy reads 4 channels; an environment streaming 4 runs, and one
    # whose stream is another shape is refused by name, before any rollout.
    with pytest.raises(ValueError, match="streams 3 channels a sample, but"):
        evaluate_checkpoint(tmp_path / CHECKPOINT, "vbic", {"render": False}, seeds=[0])


def test_the_recorded_environment_is_the_default_and_other_fields_may_change():
    name, cfg = checkpoint_env("ckpt", {"env": VBIC}, options=["p_drop=0.2"])
    assert name == "vbic" and cfg.proprio_in_stream and cfg.p_drop == 0.2


@pytest.mark.parametrize(
    "env, options, words",
    [
        ("bic", [], "--env bic given, but ckpt was trained on vbic data"),
        (
            None,
            ["proprio_in_stream=false"],
            "proprio_in_stream: the checkpoint's data had True, False given",
        ),
        (None, ["N=5"], "N: the checkpoint's data had 10, 5 given"),
        (None, ["nope=1"], "--option takes NAME=VALUE"),
    ],
)
def test_a_mismatch_is_refused_with_the_field_and_both_values(env, options, words):
    with pytest.raises(ValueError, match=words):
        checkpoint_env("ckpt", {"env": VBIC}, env, options)


def test_a_checkpoint_from_before_takes_its_environment_from_its_grid(tmp_path):
    preset = "cpu-converged-b64-proprio-dart-chain8"
    path = tmp_path / f"vbic-{preset}" / "throttled" / "infuser" / "T4" / CHECKPOINT
    name, cfg = checkpoint_env(path, {})
    expected = get_preset(preset).env_config("vbic")
    assert name == "vbic" and cfg == dataclasses.replace(expected, T=2)
    assert cfg.proprio_in_stream


def test_a_checkpoint_that_records_nothing_needs_env(tmp_path):
    with pytest.raises(ValueError, match="pass --env"):
        checkpoint_env(tmp_path / "c.ckpt", {})
    name, cfg = checkpoint_env(tmp_path / "c.ckpt", {}, "bic", ["T=4"])
    assert name == "bic" and cfg.T == 4
