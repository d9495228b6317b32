import dataclasses
import json
import re

import jax
import numpy as np
import pytest

from infuser.core.actions import ActionSpec
from infuser.core.config import EncoderConfig, PolicyConfig
from infuser.core.normalise import Normaliser
from infuser.core.streams import make_windows
from infuser.learn.checkpoint import CheckpointError
from infuser.learn.config import TrainConfig
from infuser.learn.ensemble import load_policy, make_ensemble, member
from infuser.learn.heldout import evaluate_loss
from infuser.learn.loop import train
from infuser.learn.runs import CHECKPOINT
from infuser.sim.data import collect_episodes
from infuser.sim.envs import OscillatorConfig

ENV = OscillatorConfig(image_size=16, N=5, max_steps=40)


@pytest.fixture(scope="module")
def episodes():
    return collect_episodes("oscillator", ENV, 6)


def config(model: str) -> PolicyConfig:
    return PolicyConfig(
        model=model,
        image_shape=(16, 16, 3),
        sensor_dim=4,
        samples_per_step=ENV.N,
        action=ActionSpec(2),
        encoder=EncoderConfig(width=8, embed=16),
    )


@pytest.mark.slow
@pytest.mark.parametrize("model", ["infuser", "sb", "masb", "ndp"])
def test_training_overfits_the_synthetic_task(model, episodes, tmp_path):
    pc = config(model)
    tc = TrainConfig(
        T=2,
        batch_size=32,
        seeds=1,
        max_steps=250,
        eval_every=1000,
        min_lr=3e-3,
        constant_lr=True,
        test_fraction=0.0,
    )
    windows = make_windows(episodes, 2)
    before = evaluate_loss(
        make_ensemble(pc, Normaliser.fit(windows, pc.action), 1, tc.seed), windows
    )
    after = evaluate_loss(train(tmp_path, pc, tc, episodes, progress=False), windows)
    assert before[0] / after[0] >= 10.0, (before, after)


def _leaves(tree):
    return [np.asarray(a) for a in jax.tree_util.tree_leaves(tree)]


@pytest.mark.parametrize(
    "memory", ["none", "chains"], ids=["no memory", "chains of stored memory"]
)
@pytest.mark.slow
def test_resume_gives_the_same_weights(memory, episodes, tmp_path):
    pc = config("infuser")
    extra = {}
    if memory == "chains":
        # The stored memory is saved beside the checkpoint and read back.
        pc = dataclasses.replace(pc, memory=3)
        extra = dict(stored_memory=True, chain=3)
    full = TrainConfig(
        T=2,
        batch_size=16,
        seeds=2,
        max_steps=12,
        eval_every=4,
        checkpoint_every=5,
        test_fraction=0.2,
        **extra,
    )
    straight = train(tmp_path / "a", pc, full, episodes, progress=False)
    # Interrupted after its checkpoint at step 5, then resumed to the end.
    cut = TrainConfig(**{**full.__dict__, "max_steps": 5})
    train(tmp_path / "b", pc, cut, episodes, progress=False)
    resumed = train(tmp_path / "b", pc, full, episodes, resume=True, progress=False)
    for a, b in zip(_leaves(straight), _leaves(resumed), strict=True):
        np.testing.assert_array_equal(a, b)
    rows = [
        json.loads(r)
        for r in (tmp_path / "b" / "metrics.jsonl").read_text().splitlines()
    ]
    assert [r["step"] for r in rows] == [4, 5, 8, 12]
    assert all(len(r["test_loss"]) == 2 for r in rows)


def test_checkpoint_round_trip_and_corruption(episodes, tmp_path):
    pc = config("ndp")
    tc = TrainConfig(T=2, batch_size=16, seeds=2, max_steps=3, test_fraction=0.0)
    trained = train(tmp_path, pc, tc, episodes, progress=False)
    loaded, header = load_policy(tmp_path / CHECKPOINT)
    assert header["step"] == 3 and header["ensemble"] == 2
    for a, b in zip(_leaves(trained), _leaves(loaded), strict=True):
        np.testing.assert_array_equal(a, b)
    assert member(loaded, 1).config == pc

    data = (tmp_path / CHECKPOINT).read_bytes()
    bad = tmp_path / "bad.ckpt"
    bad.write_bytes(data[: len(data) - 100])
    with pytest.raises(CheckpointError, match="truncated"):
        load_policy(bad)
    flipped = bytearray(data)
    flipped[-50] ^= 0xFF
    bad.write_bytes(bytes(flipped))
    with pytest.raises(CheckpointError, match="checksum mismatch"):
        load_policy(bad)
    bad.write_bytes(b"PK\x03\x04 not ours")
    with pytest.raises(CheckpointError, match="not an infuser checkpoint"):
        load_policy(bad)
    with pytest.raises(CheckpointError, match="No checkpoint"):
        load_policy(tmp_path / "missing.ckpt")


def _with_header(data: bytes, edit) -> bytes:
    """The checkpoint `data` with its JSON header replaced by `edit(header)`."""
    import struct

    from infuser.learn.checkpoint import MAGIC

    n = len(MAGIC)
    (hlen,) = struct.unpack("<Q", data[n : n + 8])
    header = json.loads(data[n + 8 : n + 8 + hlen])
    head = json.dumps(edit(header)).encode()
    return MAGIC + struct.pack("<Q", len(head)) + head + data[n + 8 + hlen :]


def _set(path: str, value):
    def edit(h):
        *outer, last = path.split(".")
        d = h
        for k in outer:
            d = d[k]
        d[last] = value
        return h

    return edit


def _rename(old: str, new: str):
    def edit(h):
        h[new] = h.pop(old)
        return h

    return edit


@pytest.mark.parametrize(
    ("edit", "names"),
    [
        (lambda h: [h], "JSON object"),
        (_rename("policy", "polcy"), "'policy'"),
        (_rename("payload_sha256", "sha"), "'payload_sha256'"),
        (_set("ensemble", "2"), "'ensemble'"),
        (_set("ensemble", 0), "'ensemble'"),
        (_set("step", 2.5), "'step'"),
        (_set("step", True), "'step'"),
        (_set("payload_bytes", [1]), "'payload_bytes'"),
        (_set("schedule", [1, 2]), "'schedule'"),
        (_set("schedule.max_lr", [1e-3]), "'schedule'"),
        (_rename("schedule", "sched"), "'schedule'"),
        (_set("policy.action", [0, 2]), "'policy'"),
        (_set("policy.encoder", {"width": "wide"}), "'policy'"),
        (_set("policy.model", "transformer"), "'policy'"),
        (_set("stop", 5), "'stop'"),
        (_set("kind", "policy"), "not a training checkpoint"),
        (_set("train", None), "'train'"),
    ],
)
@pytest.mark.slow
def test_a_malformed_header_is_refused_naming_the_field(
    episodes, tmp_path_factory, edit, names
):
    run = tmp_path_factory.getbasetemp() / "header-base"
    if not (run / CHECKPOINT).exists():
        tc = TrainConfig(T=2, batch_size=16, seeds=2, max_steps=1, test_fraction=0.0)
        train(run, config("sb"), tc, episodes, progress=False)
    bad = tmp_path_factory.mktemp("bad") / "bad.ckpt"
    bad.write_bytes(_with_header((run / CHECKPOINT).read_bytes(), edit))
    with pytest.raises(CheckpointError, match=re.escape(names)):
        load_policy(bad)


@pytest.mark.slow
def test_warm_start_and_bad_configs(episodes, tmp_path):
    pc = config("sb")
    tc = TrainConfig(T=2, batch_size=16, seeds=2, max_steps=2, test_fraction=0.0)
    train(tmp_path / "t0", pc, tc, episodes, progress=False)
    tuned = train(
        tmp_path / "t4",
        pc,
        TrainConfig(T=4, batch_size=16, seeds=2, max_steps=2, test_fraction=0.0),
        episodes,
        init_from=tmp_path / "t0" / CHECKPOINT,
        progress=False,
    )
    assert jax.tree_util.tree_leaves(tuned)[0].shape[0] == 2
    with pytest.raises(ValueError, match="it has 2 members, this run trains 3"):
        train(
            tmp_path / "x",
            pc,
            TrainConfig(T=2, seeds=3, max_steps=1),
            episodes,
            init_from=tmp_path / "t0" / CHECKPOINT,
            progress=False,
        )
    with pytest.raises(ValueError, match="Cannot resume"):
        train(
            tmp_path / "t0", config("masb"), tc, episodes, resume=True, progress=False
        )
    with pytest.raises(ValueError, match="batch_size >= 1"):
        TrainConfig(T=2, batch_size=0)


def test_final_anneal_by_steps_or_by_time_budget():
    from infuser.learn.schedule import ANNEAL_FLOOR, _lr

    top = np.array([1e-3])
    cfg = TrainConfig(T=2, min_lr=1e-3, constant_lr=True, anneal=0.5, max_steps=10)
    # The run is paused at 10 steps but is 100 long: the anneal spans steps 50-100.
    run = dataclasses.replace(cfg, total_steps=100)
    assert _lr(run, 50, 10, top)[0] == pytest.approx(1e-3)
    # Half-way through the anneal the half cosine is half-way down.
    assert _lr(run, 75, 10, top)[0] == pytest.approx(1e-3 * (1 + ANNEAL_FLOOR) / 2)
    assert _lr(run, 100, 10, top)[0] == pytest.approx(1e-3 * ANNEAL_FLOOR)
    # A time budget further along than the steps drives it instead.
    timed = dataclasses.replace(run, max_seconds=1000.0)
    assert _lr(timed, 10, 10, top, seconds=750.0)[0] == pytest.approx(
        1e-3 * (1 + ANNEAL_FLOOR) / 2
    )
    assert _lr(timed, 10, 10, top, seconds=100.0)[0] == pytest.approx(1e-3)
    # Without an anneal the rate ignores progress.
    assert _lr(TrainConfig(T=2), 10**6, 10, np.array([5e-3]))[0] == pytest.approx(1e-3)
    with pytest.raises(ValueError, match="anneal"):
        TrainConfig(T=2, anneal=1.5)


def test_cyclical_schedule_and_stall_decay():
    from infuser.learn.schedule import _lr, _Schedule

    cfg = TrainConfig(
        T=2, min_lr=1e-3, lr_ratio=5.0, cycle_epochs=8, stall_epochs=2, stop_epochs=4
    )
    top = np.array([5e-3])
    # Cycle of 8 epochs x 10 steps: min at 0 and 80, max at 40, linear between.
    assert _lr(cfg, 0, 10, top)[0] == pytest.approx(1e-3)
    assert _lr(cfg, 20, 10, top)[0] == pytest.approx(3e-3)
    assert _lr(cfg, 40, 10, top)[0] == pytest.approx(5e-3)
    assert _lr(cfg, 80, 10, top)[0] == pytest.approx(1e-3)
    s = _Schedule(
        max_lr=np.array([5e-3]),
        best=np.array([np.inf]),
        since_best=np.zeros(1, np.int64),
        stopped=np.zeros(1, bool),
        epoch_sum=np.zeros(1),
        epoch_steps=0,
    )
    for loss in [1.0, 2.0, 2.0]:  # a new best, then two stalled epochs
        s.epoch_sum[:], s.epoch_steps = loss, 1
        s.end_epoch(cfg)
    assert s.max_lr[0] == pytest.approx(1e-3) and not s.stopped[0]
    for _ in range(2):
        s.epoch_sum[:], s.epoch_steps = 3.0, 1
        s.end_epoch(cfg)
    assert s.stopped[0]


@pytest.mark.slow
def test_held_out_stall_stops_the_run_and_says_why(episodes, tmp_path):
    from infuser.learn.checkpoint import read

    # A rate of ~0 leaves the held-out loss where it is: after its first reading it
    # never improves, so the run stops `stop_epochs` later, whatever max_steps says.
    tc = TrainConfig(
        T=2,
        batch_size=8,
        seeds=2,
        max_steps=400,
        eval_every=2,
        min_lr=1e-30,
        constant_lr=True,
        stop_on="test",
        stall_epochs=1,
        stop_epochs=2,
        test_fraction=0.3,
    )
    train(tmp_path, config("sb"), tc, episodes, progress=False)
    header, _ = read(tmp_path / CHECKPOINT)
    rows = [
        json.loads(r) for r in (tmp_path / "metrics.jsonl").read_text().splitlines()
    ]
    steps_per_epoch = round(rows[0]["step"] / rows[0]["epoch"])
    stop_readings = max(1, round(2 * steps_per_epoch / 2))
    assert header["step"] == rows[-1]["step"] == 2 * (1 + stop_readings) < 400
    assert "test loss went 2 epochs without a new best" in header["stop"]
    # A resumed run that has stopped does nothing more.
    train(tmp_path, config("sb"), tc, episodes, resume=True, progress=False)
    assert read(tmp_path / CHECKPOINT)[0]["step"] == header["step"]


@pytest.mark.slow
def test_wall_clock_budget_stops_the_run(episodes, tmp_path):
    from infuser.learn.checkpoint import read

    tc = TrainConfig(T=2, batch_size=8, seeds=1, max_steps=50, max_seconds=1e-9)
    train(tmp_path, config("sb"), tc, episodes, progress=False)
    header, _ = read(tmp_path / CHECKPOINT)
    assert header["step"] == 1 and "wall-clock budget" in header["stop"]
    with pytest.raises(ValueError, match="max_seconds > 0"):
        TrainConfig(T=2, max_seconds=0.0)
    with pytest.raises(ValueError, match="stop_on"):
        TrainConfig(T=2, stop_on="valid")
    with pytest.raises(ValueError, match="needs held-out episodes"):
        train(
            tmp_path / "b",
            config("sb"),
            TrainConfig(T=2, stop_on="test", test_fraction=0.0),
            episodes,
            progress=False,
        )


def test_a_checkpoint_written_before_the_renames_loads():
    """Checkpoints committed under results/ name the MLP layers `depth` and have
    no `memory`: they load as the same policy (layers 4, no memory)."""
    fields = config("infuser").to_json()
    fields["depth"] = fields.pop("layers")
    del fields["memory"]
    fields["depth"] = 3
    cfg = PolicyConfig.from_json(json.loads(json.dumps(fields)))
    assert cfg.layers == 3 and cfg.memory == 0
    assert cfg == dataclasses.replace(config("infuser"), layers=3)


def test_a_fine_tune_takes_its_own_precision_and_records_it(episodes, tmp_path, capsys):
    pc = config("sb")
    tc = TrainConfig(T=2, batch_size=16, seeds=2, max_steps=2, test_fraction=0.0)
    t0 = train(tmp_path / "t0", pc, tc, episodes, progress=False)
    tuned = train(
        tmp_path / "bf16",
        pc,
        dataclasses.replace(tc, precision="bf16"),
        episodes,
        init_from=tmp_path / "t0" / CHECKPOINT,
        progress=False,
    )
    assert t0.encoder.precision == "fp32" and tuned.encoder.precision == "bf16"
    assert "encoder precision bf16 (asked for)" in capsys.readouterr().out
    run = json.loads((tmp_path / "bf16" / "config.json").read_text())
    assert run["policy"]["encoder"]["precision"] == "bf16"
    assert run["train"]["precision"] == "bf16"
    loaded, _ = load_policy(tmp_path / "bf16" / CHECKPOINT)
    assert loaded.encoder.precision == "bf16"
    # A resumed "auto" run keeps the precision its checkpoint began with.
    auto = dataclasses.replace(tc, precision="auto", max_steps=3)
    train(tmp_path / "bf16", pc, auto, episodes, resume=True, progress=False)
    assert "encoder precision bf16 (auto: as the run began)" in capsys.readouterr().out
