"""LeRobot round trips through the real `lerobot` package (the [lerobot] extra's
environment, `make test-lerobot`): our store -> LeRobot -> our store, and a LeRobot
dataset of the usual kind (one state per frame) -> our store -> LeRobot."""

from __future__ import annotations

import dataclasses
import importlib
import json
import os

import numpy as np
import pytest

# `make test-lerobot` sets INFUSER_REQUIRE_LEROBOT: there a missing package fails.
lerobot_dataset = (
    importlib.import_module("lerobot.datasets.lerobot_dataset")
    if os.environ.get("INFUSER_REQUIRE_LEROBOT")
    else pytest.importorskip("lerobot.datasets.lerobot_dataset")
)

from infuser.cli import main  # noqa: E402
from infuser.sim import envs  # noqa: E402
from infuser.sim.data import collect_to_store, load_episodes  # noqa: E402
from infuser.sim.data.dataset import metadata, read_episode  # noqa: E402
from infuser.sim.data.lerobot import (  # noqa: E402
    ImportChoice,
    LeRobotError,
    export_lerobot,
    fps_of,
    import_lerobot,
)

LeRobotDataset = lerobot_dataset.LeRobotDataset
# The datasets library's own encoding of LeRobot's shape-(1,) scalar features.
pytestmark = pytest.mark.filterwarnings(
    "ignore:Conversion of an array with ndim > 0:DeprecationWarning"
)
# Times go through LeRobot as float64 offsets from frame_index / fps.
TIME_TOL = 1e-9


@pytest.fixture(scope="module")
def store(tmp_path_factory):
    """Drops (stale frames), jitter (uneven sample times) and rewards."""
    out = tmp_path_factory.mktemp("lr") / "store"
    cfg = dataclasses.replace(
        envs.default_config("oscillator"), T=3, p_drop=0.3, jitter=0.2, max_steps=20
    )
    collect_to_store("oscillator", cfg, 3, out, workers=1, progress=False)
    return out


def test_store_to_lerobot_and_back_keeps_every_stream(store, tmp_path):
    rec = tmp_path / "lerobot"
    stats = export_lerobot(store, rec)
    ds = LeRobotDataset("local/lerobot", root=rec)
    eps = load_episodes(store)
    assert ds.meta.total_episodes == len(eps) == stats["episodes"]
    assert ds.meta.fps == 20
    assert ds.meta.total_frames == sum(e.num_steps for e in eps)
    # An exported frame holds the newest image, flagged stale where none was taken.
    first = eps[0]
    valid = [float(ds[i]["observation.camera_fresh"]) for i in range(20)]
    assert np.flatnonzero(valid).tolist() == first.image_steps().tolist()

    back = tmp_path / "back"
    import_lerobot(rec, back)
    assert metadata(back)["action"] == metadata(store)["action"]
    again = load_episodes(back)
    assert len(again) == len(eps)
    for a, b in zip(eps, again, strict=True):
        assert b.num_steps == a.num_steps
        assert b.control_dt == pytest.approx(a.control_dt, abs=1e-15)
        np.testing.assert_array_equal(b.images.values, a.images.values)
        np.testing.assert_allclose(b.images.t, a.images.t, atol=TIME_TOL, rtol=0)
        np.testing.assert_array_equal(b.sensor_values(), a.sensor_values())
        np.testing.assert_allclose(b.sensor_t, a.sensor_t, atol=TIME_TOL, rtol=0)
        np.testing.assert_array_equal(b.actions.values, a.actions.values)
        np.testing.assert_allclose(b.actions.t, a.actions.t, atol=TIME_TOL, rtol=0)
    for i in range(len(eps)):
        np.testing.assert_array_equal(
            read_episode(back, i)[1]["reward"], read_episode(store, i)[1]["reward"]
        )


def _foreign(root, episodes=(7, 5), fps=10):
    """A LeRobot dataset as LeRobot users record them: a camera and a state per
    frame, and the action sent at that frame."""
    rng = np.random.default_rng(0)
    features = {
        "observation.images.cam": {
            "dtype": "image",
            "shape": (8, 8, 3),
            "names": ["height", "width", "channels"],
        },
        "observation.state": {"dtype": "float32", "shape": (4,), "names": None},
        "action": {"dtype": "float32", "shape": (2,), "names": ["a", "b"]},
    }
    ds = LeRobotDataset.create(
        "local/foreign", fps, features, root=root, use_videos=False
    )
    truth = []
    for n in episodes:
        ep = {
            "image": rng.integers(0, 256, (n, 8, 8, 3), dtype=np.uint8),
            "state": rng.normal(size=(n, 4)).astype(np.float32),
            "action": rng.normal(size=(n, 2)).astype(np.float32),
        }
        for i in range(n):
            ds.add_frame(
                {
                    "observation.images.cam": ep["image"][i],
                    "observation.state": ep["state"][i],
                    "action": ep["action"][i],
                    "task": "reach",
                }
            )
        ds.save_episode()
        truth.append(ep)
    ds.finalize()
    return truth


def test_lerobot_to_store_and_back_keeps_what_a_multi_rate_store_holds(tmp_path):
    truth = _foreign(tmp_path / "foreign")
    choice = ImportChoice(
        image_key="observation.images.cam",
        state_keys=("observation.state",),
        image_every=2,
    )
    store = tmp_path / "store"
    import_lerobot(tmp_path / "foreign", store, choice)
    eps = load_episodes(store)
    for ep, want in zip(eps, truth, strict=True):
        n = len(want["action"])
        # One state per frame: the last frame closes the step before it.
        assert ep.num_steps == n - 1
        np.testing.assert_array_equal(ep.actions.values, want["action"][:-1])
        np.testing.assert_array_equal(ep.sensor_values(), want["state"])
        np.testing.assert_allclose(ep.sensor_t, np.arange(n) / 10, atol=TIME_TOL)
        np.testing.assert_array_equal(ep.image_steps(), np.arange(0, n - 1, 2))
        np.testing.assert_array_equal(ep.images.values, want["image"][: n - 1 : 2])

    out = tmp_path / "out"
    export_lerobot(store, out)
    ds = LeRobotDataset("local/out", root=out)
    assert ds.meta.total_episodes == len(truth)
    start = 0
    for want in truth:
        n = len(want["action"]) - 1
        for i in range(n):
            f = ds[start + i]
            np.testing.assert_array_equal(f["action"].numpy(), want["action"][i])
            # The frame's interval: its own state and the next frame's.
            np.testing.assert_array_equal(
                f["observation.high_rate"].numpy(), want["state"][i : i + 2]
            )
            stale = i - i % 2
            image = np.moveaxis(f["observation.image"].numpy(), 0, -1)
            np.testing.assert_array_equal(
                np.round(image * 255).astype(np.uint8), want["image"][stale]
            )
            assert float(f["observation.camera_age"]) == pytest.approx((i % 2) / 10)
        start += n


def test_bad_choices_are_refused_with_what_the_dataset_has(tmp_path, store):
    _foreign(tmp_path / "foreign", episodes=(3,))
    with pytest.raises(LeRobotError, match="observation.state"):
        import_lerobot(
            tmp_path / "foreign",
            tmp_path / "a",
            ImportChoice(image_key="observation.images.cam", state_keys=("nope",)),
        )
    with pytest.raises(LeRobotError, match="not an image"):
        import_lerobot(
            tmp_path / "foreign",
            tmp_path / "b",
            ImportChoice(image_key="action", state_keys=("observation.state",)),
        )
    with pytest.raises(LeRobotError, match="no meta/info.json"):
        import_lerobot(tmp_path, tmp_path / "c")
    with pytest.raises(LeRobotError, match="integer frame rate"):
        fps_of(0.03)
    (tmp_path / "taken").mkdir()
    with pytest.raises(LeRobotError, match="exists"):
        export_lerobot(store, tmp_path / "taken")
    assert not (tmp_path / "a").exists() and not (tmp_path / "b").exists()


def test_an_import_that_fails_midway_leaves_no_partial_store(tmp_path):
    # The second episode's one frame has no step to close.
    _foreign(tmp_path / "foreign", episodes=(4, 1))
    choice = ImportChoice(
        image_key="observation.images.cam", state_keys=("observation.state",)
    )
    with pytest.raises(LeRobotError, match="one-frame episode"):
        import_lerobot(tmp_path / "foreign", tmp_path / "store", choice)
    assert not (tmp_path / "store").exists()


def test_the_cli_imports_then_trains_on_a_lerobot_dataset(tmp_path, store):
    rec, back = tmp_path / "rec", tmp_path / "back"
    assert main(["export", "lerobot", "--data", str(store), "--out", str(rec)]) == 0
    assert main(["import", "lerobot", "--repo-dir", str(rec), "--out", str(back)]) == 0
    run = tmp_path / "run"
    argv = ["train", "--data", str(back), "--out", str(run), "--T", "3"]
    argv += ["--steps", "2", "--eval-every", "1", "--seeds", "1", "--batch-size", "4"]
    assert main(argv) == 0
    assert (run / "checkpoint.ckpt").is_file()


def test_the_adapter_feeds_a_lerobot_policy_what_its_dataset_held(store, tmp_path):
    """The reference check runs LeRobot's ACT in our environment: each frame the
    adapter builds from a live observation must be the item LeRobot trained on,
    and a policy saved as LeRobot's trainer saves it must load and act."""
    import torch
    from lerobot.datasets.utils import dataset_to_policy_features
    from lerobot.policies.act.configuration_act import ACTConfig
    from lerobot.policies.act.modeling_act import ACTPolicy
    from lerobot.policies.factory import make_pre_post_processors

    from infuser.lab.lerobot_policy import LeRobotPolicy, frame, lerobot_rollouts

    rec = tmp_path / "lerobot"
    export_lerobot(store, rec)
    ds = LeRobotDataset("local/lerobot", root=rec)
    ep = load_episodes(store)[0]
    n, x, steps = ep.samples_per_step, ep.sensor_values(), ep.image_steps()
    for i in (0, 1, 5, 19):
        k = int(np.searchsorted(steps, i, side="right")) - 1
        mine = frame(ep.images.values[k], x[i * n])
        for key, value in mine.items():
            torch.testing.assert_close(value, ds[i][key], atol=1e-6, rtol=0)

    feats = dataset_to_policy_features(ds.meta.features)
    # Every observation feature, as lerobot-train gives ACT them; it reads the
    # image and observation.state of them.
    cfg = ACTConfig(
        input_features={k: f for k, f in feats.items() if k.startswith("observation.")},
        output_features={"action": feats["action"]},
        chunk_size=4,
        n_action_steps=1,
        temporal_ensemble_coeff=0.01,
        dim_model=16,
        n_heads=2,
        dim_feedforward=32,
        n_encoder_layers=1,
        n_vae_encoder_layers=1,
        latent_dim=4,
        pretrained_backbone_weights=None,
        device="cpu",
    )
    saved = tmp_path / "pretrained_model"
    pre, post = make_pre_post_processors(cfg, dataset_stats=ds.meta.stats)
    ACTPolicy(cfg).save_pretrained(saved)
    pre.save_pretrained(saved)
    post.save_pretrained(saved)

    policy = LeRobotPolicy(saved)
    rolls = lerobot_rollouts(
        lambda: envs.make("oscillator", max_steps=12), policy, [1, 2]
    )
    assert [r.steps for r in rolls] == [12, 12]
    assert all(r.failed is None and np.isfinite(r.reward_sum) for r in rolls)
    with pytest.raises(FileNotFoundError, match="no config.json"):
        LeRobotPolicy(tmp_path)

    out = tmp_path / "reference.json"
    args = ["reference", "lerobot", "--policy", str(saved), "--env", "oscillator"]
    args += ["--T", "2", "--rollouts", "2", "--out", str(out)]
    assert main([*args, "--option", "max_steps=12"]) == 0
    result = json.loads(out.read_text())
    assert result["rollouts"] == 2 and result["env_config"]["T"] == 2
    assert [r["steps"] for r in result["per_rollout"]] == [12, 12]
