import json

import numpy as np
import pytest

from infuser import envs
from infuser.cli import main
from infuser.evaluate import expert_rollouts


def test_oscillator_streams_and_expert():
    env = envs.make("oscillator", T=3, p_drop=0.0)
    obs, info = env.reset(seed=0)
    assert obs["x"].shape == (1, 4) and obs["image_new"]
    times, image_steps = [], []
    for k in range(1, 13):
        obs, r, term, trunc, info = env.step(env.expert(info))
        times.extend(obs["x_t"])
        if obs["image_new"]:
            image_steps.append(k)
    np.testing.assert_allclose(np.diff(times), 0.005, atol=1e-9)
    assert image_steps == [3, 6, 9, 12]
    rolls = expert_rollouts(envs.make("oscillator"), list(range(10)))
    assert all(r.reward_max > -0.02 for r in rolls)


def test_oscillator_drops_and_registry():
    env = envs.make("oscillator", T=1, p_drop=0.3, max_steps=2000)
    _, info = env.reset(seed=1)
    delivered = 0
    for _ in range(2000):
        obs, *_ = env.step(np.zeros(2))
        delivered += obs["image_new"]
    assert abs(1 - delivered / 2000 - 0.3) < 0.04
    with pytest.raises(ValueError, match="Unknown environment 'bic'; registered: "):
        envs.make("bic")


def test_cli_train_and_eval(tmp_path, capsys):
    run = tmp_path / "run"
    code = main(
        [
            "train",
            "--episodes",
            "6",
            "--steps",
            "4",
            "--seeds",
            "2",
            "--batch-size",
            "16",
            "--eval-every",
            "2",
            "--out",
            str(run),
        ]
    )
    assert code == 0
    assert (run / "checkpoint.ckpt").is_file() and (run / "config.json").is_file()
    code = main(
        [
            "eval",
            "--checkpoint",
            str(run / "checkpoint.ckpt"),
            "--T",
            "4",
            "--p-drop",
            "0.2",
            "--drop-mode",
            "continue",
            "--rollouts",
            "2",
        ]
    )
    assert code == 0
    result = json.loads((run / "eval.json").read_text())
    assert len(result["members"]) == 2 and result["T"] == 4
    assert len(result["members"][0]["per_rollout"]) == 2
    (tmp_path / "junk.ckpt").write_bytes(b"junk")
    with pytest.raises(SystemExit, match="not an infuser checkpoint"):
        main(["eval", "--checkpoint", str(tmp_path / "junk.ckpt")])
