"""The perfect-perception ceiling: its training inputs are what a live rollout
sees, on a task whose image shows everything it reaches the expert, and its
recurrent form recalls what an episode showed only at its start."""

import json

import numpy as np
import pytest

from infuser.cli import main
from infuser.core.actions import ActionSpec
from infuser.lab.ceiling_rollouts import rollouts
from infuser.lab.diagnose import (
    IMAGE_SHOWS,
    CeilingConfig,
    bc_loss,
    dataset_arrays,
    episodes,
    features,
    train_ceiling,
)
from infuser.sim import envs
from infuser.sim.data import collect_to_store
from infuser.sim.data.collect import episode_seed
from infuser.sim.envs import OscillatorConfig
from infuser.sim.experts import make_expert

# The slow tier (make test-slow): minutes of training or real processes.
pytestmark = pytest.mark.slow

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


def test_episodes_pad_rows_in_order():
    episode = np.array([4, 4, 4, 7, 9, 9])
    f = np.arange(12, dtype=np.float32).reshape(6, 2)
    u = -np.arange(6, dtype=np.float32)[:, None]
    F, U, mask = episodes(f, u, episode)
    assert F.shape == (3, 3, 2) and U.shape == (3, 3, 1)
    np.testing.assert_array_equal(mask, [[1, 1, 1], [1, 0, 0], [1, 1, 0]])
    np.testing.assert_array_equal(F[2, :2], [[8, 9], [10, 11]])
    np.testing.assert_array_equal(F[1, 1:], 0)
    np.testing.assert_array_equal(U[0, :, 0], [0, -1, -2])
    with pytest.raises(ValueError, match="contiguous"):
        episodes(f, u, np.array([4, 4, 7, 4, 9, 9]))


def test_the_recurrent_ceiling_recalls_what_only_the_first_step_showed():
    # The action is a number shown at each episode's first step and never again:
    # no function of the current input can give it after step 0, but a memory can.
    rng = np.random.default_rng(0)
    E, K = 256, 6
    code = rng.normal(size=E).astype(np.float32)
    f = np.zeros((E, K, 2), np.float32)
    f[:, 0, 0], f[:, :, 1] = code, np.arange(K)
    u = np.repeat(code[:, None, None], K, axis=1)
    rows = f.reshape(E * K, 2), u.reshape(E * K, 1), np.repeat(np.arange(E), K)
    spec = ActionSpec(continuous=1, binary=0)
    train, test = (slice(0, 192 * K), slice(192 * K, None))
    losses = {}
    # (GRU width, segment length): feed-forward; whole episodes; segments of two
    # steps from stored states, which must pass the number on across segments.
    for H, L in ((0, 0), (32, 0), (32, 2)):
        cfg = CeilingConfig(width=32, steps=600, recurrent=H, lr=3e-3, truncate=L)
        net = train_ceiling(
            *(a[train] for a in rows[:2]), spec, cfg, seed=0, episode=rows[2][train]
        )
        losses[H, L] = bc_loss(net, *(a[test] for a in rows[:2]), spec, rows[2][test])
    # Feed-forward: right at step 0 only, so its loss stays near the number's
    # normalised variance; the GRU carries the number on.
    assert losses[0, 0] > 0.6, losses
    assert losses[32, 0] < 0.1, losses
    assert losses[32, 2] < 0.1, losses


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
    assert (
        main(args + ["--held-out", "0.2", "--recurrent", "8", "--out", str(out)]) == 0
    )
    res = json.loads(out.read_text())
    assert res["recurrent"] == 8 and res["per_seed"][0]["held_out_loss"] > 0
    assert "recurrent (GRU 8) ceiling" in capsys.readouterr().out
    assert main(args + ["--recurrent", "-1"]) == 2
    assert "--recurrent is a GRU width >= 0, got -1" in capsys.readouterr().out
    assert main(args + ["--truncate", "2"]) == 2
    assert "--truncate trains the recurrent ceiling" in capsys.readouterr().out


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
