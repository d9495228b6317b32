"""A real full disk: a small tmpfs mounted for the test (root only; skipped
elsewhere, as CI machines without mount rights have no way to fill a disk safely).

`infuser collect` runs as its own process into it until the disk is full: it must
stop with a clear error and no traceback, keep every episode written before, and,
once there is room, resume to exactly the store an uncapped collection writes. A
checkpoint written to a full disk leaves the previous one loadable.
"""

import os
import shutil
import subprocess
import sys

import numpy as np
import pytest

from infuser.learn import checkpoint as ckpt
from infuser.sim.data import collect_to_store
from infuser.sim.data.dataset import complete_indices, read_episode
from infuser.sim.envs import OscillatorConfig

# The slow tier (make test-slow): minutes of training or real processes.
pytestmark = pytest.mark.slow

EPISODES = 8


def _mount(path, size: str) -> None:
    path.mkdir(exist_ok=True)
    out = subprocess.run(
        ["mount", "-t", "tmpfs", "-o", f"size={size}", "tmpfs", str(path)],
        capture_output=True,
        text=True,
    )
    if out.returncode:
        pytest.skip(f"cannot mount a tmpfs here ({out.stderr.strip()})")


@pytest.fixture
def small_disk(tmp_path):
    if shutil.which("mount") is None or os.geteuid() != 0:
        pytest.skip("mounting a small disk needs root")
    disk = tmp_path / "disk"
    _mount(disk, "300k")
    yield disk
    subprocess.run(["umount", str(disk)], check=False)


def _collect(out) -> subprocess.CompletedProcess:
    cmd = [sys.executable, "-m", "infuser.cli", "collect", "--env", "oscillator"]
    args = ["--episodes", str(EPISODES), "--out", str(out), "--workers", "1"]
    env = dict(os.environ, JAX_PLATFORMS="cpu")
    return subprocess.run(
        cmd + args, capture_output=True, text=True, env=env, timeout=600
    )


def _same_episode(a, b, i) -> None:
    ea, xa = read_episode(a, i)
    eb, xb = read_episode(b, i)
    np.testing.assert_array_equal(ea.images.values, eb.images.values)
    np.testing.assert_array_equal(ea.sensor_values(), eb.sensor_values())
    np.testing.assert_array_equal(ea.actions.values, eb.actions.values)
    np.testing.assert_array_equal(xa["reward"], xb["reward"])


def test_collect_on_a_full_disk_stops_cleanly_then_resumes(small_disk, tmp_path):
    ref = tmp_path / "ref"
    collect_to_store(
        "oscillator", OscillatorConfig(), EPISODES, ref, workers=1, progress=False
    )
    out = small_disk / "ds"
    full = _collect(out)
    text = full.stdout + full.stderr
    assert full.returncode == 3, text
    assert "No space left" in text and "intact" in text, text
    assert "Traceback" not in text
    kept = complete_indices(out)
    assert len(kept) < EPISODES
    for i in kept:
        _same_episode(out, ref, i)
    subprocess.run(["mount", "-o", "remount,size=20m", str(small_disk)], check=True)
    done = _collect(out)
    assert done.returncode == 0, done.stdout + done.stderr
    assert complete_indices(out) == list(range(EPISODES))
    for i in range(EPISODES):
        _same_episode(out, ref, i)


def test_a_checkpoint_on_a_full_disk_keeps_the_previous(small_disk):
    path = small_disk / "c.ckpt"
    ckpt.save(path, {"step": 1}, {"w": np.ones(10_000, np.float32)})  # 40 kB
    with pytest.raises(OSError, match="No space left.*c.ckpt.*previous file is intact"):
        ckpt.save(path, {"step": 2}, {"w": np.zeros(100_000, np.float32)})  # 400 kB
    header, payload = ckpt.read(path)
    assert header["step"] == 1
    like = {"w": np.zeros(10_000, np.float32)}
    np.testing.assert_array_equal(ckpt.restore(payload, like)["w"], 1.0)
    assert [p.name for p in small_disk.iterdir()] == ["c.ckpt"]
