"""The perfect-perception ceiling: its training inputs are what a live rollout
sees, and on a task whose image shows everything it reaches the expert."""

import json

import numpy as np
import pytest

from infuser import envs
from infuser.cli import main
from infuser.data import collect_to_store
from infuser.data.collect import episode_seed
from infuser.diagnose import (
    IMAGE_SHOWS,
    CeilingConfig,
    dataset_arrays,
    features,
    rollouts,
    train_ceiling,
)
from infuser.envs import OscillatorConfig
from infuser.experts import make_expert

ENV = OscillatorConfig(image_size=16, N=5, max_steps=30, T=3)


@pytest.mark.parametrize("previous", [False, True])
def test_dataset_inputs_are_what_a_live_rollout_sees(tmp_path, previous):
    collect_to_store("oscillator", ENV, 2, tmp_path / "d", seed=0, progress=False)
    f, u, _ = dataset_arrays(str(tmp_path / "d"), "oscillator", previous=previous)
    env = envs.make("oscillator", **ENV.__dict__)
    expert = make_expert("oscillator", env)
    keys = IMAGE_SHOWS["oscillator"]
    rows, acts = [], []
    for i in range(2):
        obs, info = env.reset(seed=episode_seed(0, i))
        shown, since = [info["privileged"][k] for k in keys], 0
        before, has = shown, False
        while True:
            rows.append(
                features(
                    [s[None] for s in shown],
                    obs["x"][None],
                    np.array([since]),
                    [s[None] for s in before] if previous else None,
                    np.array([has]),
                )
            )
            a = expert(info)
            acts.append(a)
            obs, _, term, trunc, info = env.step(a)
            since += 1
            if obs["image_new"]:
                before, has = shown, True
                shown, since = [info["privileged"][k] for k in keys], 0
            if term or trunc:
                break
    np.testing.assert_allclose(f, np.concatenate(rows), rtol=1e-6, atol=1e-6)
    np.testing.assert_allclose(u, np.stack(acts), rtol=1e-6)
    steps_col = f.shape[1] - 1 - (2 * 2 + 1 if previous else 0)
    assert f[:, steps_col].max() == ENV.T - 1  # steps since the image


def test_ceiling_of_the_oscillator_reaches_the_expert(tmp_path):
    cfg = OscillatorConfig(image_size=16, N=5, max_steps=40)
    collect_to_store("oscillator", cfg, 30, tmp_path / "d", seed=0, progress=False)
    f, u, _ = dataset_arrays(str(tmp_path / "d"), "oscillator")
    net = train_ceiling(
        f, u, envs.action_spec("oscillator"), CeilingConfig(steps=1500), seed=0
    )
    seeds = [10_000_000 + i for i in range(20)]
    r_max, _ = rollouts(net, "oscillator", cfg.__dict__, seeds)
    cut = envs.success_threshold("oscillator")
    assert np.mean(r_max > cut) >= 0.9, r_max


def test_the_ceiling_command_holds_episodes_out(tmp_path, capsys):
    cfg = OscillatorConfig(image_size=16, N=5, max_steps=40)
    collect_to_store("oscillator", cfg, 10, tmp_path / "d", seed=0, progress=False)
    args = ["diagnose", "ceiling", "--env", "oscillator", "--data", str(tmp_path / "d")]
    args += ["--seeds", "1", "--rollouts", "3", "--steps", "200"]
    out = tmp_path / "c.json"
    assert main(args + ["--held-out", "0.2", "--out", str(out)]) == 0
    res = json.loads(out.read_text())
    assert res["held_out_episodes"] == 2
    seed = res["per_seed"][0]
    assert seed["train_loss"] > 0 and seed["held_out_loss"] > 0
    capsys.readouterr()
    assert main(args + ["--held-out", "1.0"]) == 2
    assert "leaves no episodes to train on" in capsys.readouterr().out


def test_the_hidden_parameter_command_writes_every_row(tmp_path, capsys):
    out = tmp_path / "h.json"
    assert main(["diagnose", "hidden", "--episodes", "2", "--out", str(out)]) == 0
    rows = json.loads(out.read_text())["rows"]
    assert [(r["mass"], r["length"]) for r in rows] == [
        ("true", "true"),
        ("nominal", "true"),
        ("true", "nominal"),
        ("nominal", "nominal"),
        ("true", "seen"),
        ("nominal", "seen"),
    ]
    assert all(r["episodes"] == 2 and 0 <= r["success"] <= 1 for r in rows)
    capsys.readouterr()
    assert main(["diagnose", "hidden", "--episodes", "0"]) == 2
    assert "--episodes must be at least 1, got 0" in capsys.readouterr().out
