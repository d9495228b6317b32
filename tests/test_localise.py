"""The localisation probe reads a position off images drawn with it, and its
command refuses bad arguments by name."""

import json

import numpy as np
import pytest

from infuser.cli import main
from infuser.core.config import EncoderConfig
from infuser.lab.localise import LocaliseConfig, localise
from infuser.sim.data import collect_to_store
from infuser.sim.envs import OscillatorConfig

# The slow tier (make test-slow): minutes of training or real processes.
pytestmark = pytest.mark.slow


def _squares(n: int, size: int, seed: int):
    """Images of a 4-pixel bright square at a random place; its centre, in pixels."""
    rng = np.random.default_rng(seed)
    centre = rng.uniform(4, size - 4, (n, 2))
    rows = np.arange(size)[None, :, None]
    cols = np.arange(size)[None, None, :]
    inside = (np.abs(rows - centre[:, 0, None, None]) < 2) & (
        np.abs(cols - centre[:, 1, None, None]) < 2
    )
    images = np.where(inside[..., None], 255, 30).astype(np.uint8)
    return np.repeat(images, 3, axis=-1), centre


def test_the_probe_localises_a_square_far_better_than_the_mean():
    images, centre = _squares(400, 16, seed=0)
    out = localise(
        images,
        {"square": centre},
        EncoderConfig(width=8, embed=16),
        LocaliseConfig(steps=600, batch_size=64, lr=3e-3),
        held_out=0.2,
    )
    sq = out["square"]
    assert out["held_out_episodes"] == 80 and out["train_episodes"] == 320
    # The mean's error is the centres' spread: uniform over 8 pixels in each of
    # two coordinates, sqrt(2 * 8**2 / 12) = 3.3 pixels.
    assert sq["rmse_of_mean"] > 3.0
    assert sq["rmse"] < 0.5 * sq["rmse_of_mean"], sq


def test_the_probe_refuses_a_split_that_leaves_nothing_out():
    images, centre = _squares(4, 16, seed=1)
    with pytest.raises(ValueError, match="leaves none to train on or none held out"):
        localise(
            images, {"square": centre}, EncoderConfig(), LocaliseConfig(), held_out=0.0
        )


def test_the_localise_command_writes_each_setting(tmp_path, capsys):
    cfg = OscillatorConfig(image_size=16, N=5, max_steps=10)
    collect_to_store("oscillator", cfg, 10, tmp_path / "d", seed=0, progress=False)
    out = tmp_path / "l.json"
    args = ["diagnose", "localise", "--data", str(tmp_path / "d"), "--steps", "5"]
    assert main(args + ["--seeds", "1", "--pool", "1,2", "--out", str(out)]) == 0
    res = json.loads(out.read_text())
    assert [r["pixels"] for r in res["rows"]] == [16, 8]
    assert set(res["rows"][0]) >= {"goal", "position", "per_seed"}
    assert "goal from the first image at 16 px" in capsys.readouterr().out
    assert main(args + ["--pool", "0"]) == 2
    assert "--pool and --width take integers >= 1" in capsys.readouterr().out
