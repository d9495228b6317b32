import shutil

import numpy as np
import pytest

from infuser.sim.data import (
    DatasetError,
    collect_episodes,
    collect_to_store,
    load_episodes,
)
from infuser.sim.data.dataset import complete_indices, create_or_open, read_episode
from infuser.sim.envs import OscillatorConfig

CFG = OscillatorConfig(max_steps=12)


def test_round_trip_resume_and_determinism(tmp_path):
    out = tmp_path / "ds"
    first = collect_to_store("oscillator", CFG, 3, out, workers=2, progress=False)
    assert first["new_episodes"] == 3
    # An interrupted writer leaves only a hidden temporary group behind.
    (out / "episodes" / ".tmp-000003-deadbeef").mkdir()
    again = collect_to_store("oscillator", CFG, 5, out, workers=1, progress=False)
    assert again["skipped"] == 3 and again["new_episodes"] == 2
    assert complete_indices(out) == [0, 1, 2, 3, 4]
    stored = load_episodes(out)
    fresh = collect_episodes("oscillator", CFG, 5)
    for a, b in zip(stored, fresh, strict=True):
        np.testing.assert_array_equal(a.sensor_values(), b.sensor_values())
        np.testing.assert_array_equal(a.actions.values, b.actions.values)
        np.testing.assert_array_equal(a.images.values, b.images.values)
        np.testing.assert_allclose(a.images.t, b.images.t)
        assert (
            sorted(a.privileged)
            == sorted(b.privileged)
            == [
                "goal",
                "position",
                "velocity",
            ]
        )
        for k in a.privileged:
            np.testing.assert_array_equal(a.privileged[k], b.privileged[k])
    ep, extras = read_episode(out, 0)
    assert ep.num_steps == 12 and len(extras["reward"]) == 12
    assert extras["privileged"]["goal"].shape == (13, 2)


def test_bad_stores(tmp_path):
    out = tmp_path / "ds"
    collect_to_store("oscillator", CFG, 2, out, workers=1, progress=False)
    with pytest.raises(DatasetError, match="other settings"):
        create_or_open(out, {"env": "oscillator", "env_config": {}, "seed": 1})
    shutil.rmtree(out / "episodes" / "000001" / "action")
    with pytest.raises(DatasetError, match="Episode 1 .* (lacks|unreadable)"):
        load_episodes(out)
    with pytest.raises(DatasetError, match="No dataset at"):
        load_episodes(tmp_path / "nothing")


@pytest.fixture(scope="module")
def two_episodes(tmp_path_factory):
    out = tmp_path_factory.mktemp("store") / "ds"
    collect_to_store("oscillator", CFG, 2, out, workers=1, progress=False)
    return out


@pytest.mark.parametrize("array", ["image", "x", "action", "x_t", "reward"])
@pytest.mark.parametrize("fault", ["deleted", "truncated", "flipped"])
def test_a_missing_or_damaged_chunk_is_refused_by_name(
    tmp_path, two_episodes, array, fault
):
    out = tmp_path / "ds"
    shutil.copytree(two_episodes, out)
    chunks = sorted(
        p
        for p in (out / "episodes" / "000001" / array).rglob("*")
        if p.is_file() and p.name != "zarr.json"
    )
    victim = chunks[len(chunks) // 2]
    data = victim.read_bytes()
    if fault == "deleted":
        victim.unlink()
    elif fault == "truncated":
        victim.write_bytes(data[: len(data) // 2])
    else:  # one byte changed: it may still decompress, to other values
        victim.write_bytes(data[:-1] + bytes([data[-1] ^ 1]))
    with pytest.raises(DatasetError, match=f"Episode 1 .*({array!r}|unreadable)"):
        load_episodes(out)
    read_episode(out, 0)  # the other episode is untouched


def test_stores_written_before_checksums_still_catch_missing_chunks(
    tmp_path, two_episodes
):
    import zarr

    out = tmp_path / "ds"
    shutil.copytree(two_episodes, out)
    g = zarr.open_group(str(out / "episodes" / "000000"), mode="r+")
    attrs = dict(g.attrs)
    del attrs["crc32"]
    g.attrs.put(attrs)
    read_episode(out, 0)
    next(
        p
        for p in (out / "episodes" / "000000" / "x").rglob("*")
        if p.is_file() and p.name != "zarr.json"
    ).unlink()
    with pytest.raises(DatasetError, match="array 'x' .* chunk files missing"):
        read_episode(out, 0)


def test_dart_executes_noisy_actions_and_records_the_experts_clean_ones():
    from infuser.sim import envs
    from infuser.sim.data.collect import expert_episode

    env = envs.make("oscillator", max_steps=30)
    clean, _, _ = expert_episode(env, env.expert, 5)
    noisy, _, priv = expert_episode(env, env.expert, 5, dart=0.3)
    # The noise moved the system off the expert's own path ...
    assert not np.allclose(noisy.sensor_values(), clean.sensor_values())
    # ... and every recorded action is what the expert asks for in the state the
    # system was in (privileged row k is the state before action k).
    for k in range(noisy.num_steps):
        want = env.expert({"privileged": {key: v[k] for key, v in priv.items()}})
        np.testing.assert_allclose(noisy.actions.values[k], want, atol=1e-6)


def test_a_store_written_before_a_new_option_opens_while_it_is_at_its_default(
    tmp_path,
):
    old = {"env": "bic", "env_config": {"T": 2}, "seed": 0}
    create_or_open(tmp_path / "ds", old)
    new = {**old, "env_config": {"T": 2, "action_in_stream": False}}
    defaults = {"T": 4, "action_in_stream": False}
    create_or_open(tmp_path / "ds", new, config_defaults=defaults)
    changed = {**old, "env_config": {"T": 2, "action_in_stream": True}}
    with pytest.raises(DatasetError, match="other settings"):
        create_or_open(tmp_path / "ds", changed, config_defaults=defaults)
