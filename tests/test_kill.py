"""Kill tests: real processes, SIGKILL at seeded random points, then resume.

Each test runs a command once without interruption, then again in a fresh
directory, killing it at random moments and restarting it (with `--resume` where
the command has one) until it finishes. The interrupted run must end exactly where
the uninterrupted one did.
"""

import json
import os
import signal
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np
import pytest

from infuser.learn import checkpoint as ckpt
from infuser.sim.data.dataset import complete_indices, read_episode

# The slow tier (make test-slow): minutes of training or real processes.
pytestmark = pytest.mark.slow

ENV = {**os.environ, "JAX_PLATFORMS": "cpu", "PYTHONUNBUFFERED": "1"}
INFUSER = [sys.executable, "-m", "infuser.cli"]


def _run(cmd: list[str], timeout: float = 300) -> None:
    subprocess.run(cmd, env=ENV, check=True, timeout=timeout, capture_output=True)


def run_with_kills(
    cmd: list[str],
    resume: list[str],
    *,
    kills: int,
    seed: int,
    started,
    window: tuple[float, float],
    timeout: float = 600,
) -> int:
    """Run `cmd`, SIGKILL it `kills` times at random moments, restart each time
    with `resume`, and let the last run finish. A kill lands `window` seconds
    (uniform) after `started()` first holds, so it falls in the work, not in
    Python's start-up. Returns how many kills landed before the process ended."""
    rng = np.random.default_rng(seed)
    landed = 0
    t_end = time.monotonic() + timeout
    argv = cmd
    for _ in range(kills):
        # stderr to a file: a pipe nobody reads could fill and block the child.
        with tempfile.TemporaryFile() as err:
            proc = subprocess.Popen(
                argv, env=ENV, stdout=subprocess.DEVNULL, stderr=err
            )
            while not started() and proc.poll() is None:
                time.sleep(0.05)
            delay = rng.uniform(*window)
            try:
                proc.wait(timeout=delay)
            except subprocess.TimeoutExpired:
                proc.send_signal(signal.SIGKILL)
                proc.wait()
                landed += 1
            else:
                if proc.returncode != 0:
                    err.seek(0)
                    raise RuntimeError(
                        f"{argv} failed ({proc.returncode}): {err.read().decode()}"
                    )
                return landed
        assert time.monotonic() < t_end, "kill harness ran out of time"
        argv = resume
    _run(resume, timeout=max(1.0, t_end - time.monotonic()))
    return landed


def clean_then_killed(args, out_flag, clean, killed, *, resume=(), **kill_args):
    """Run `infuser args` uninterrupted into `clean`, then into `killed` under
    `run_with_kills` (restarted with `resume` appended); the kills that landed."""
    _run([*INFUSER, *args, out_flag, str(clean)], timeout=600)
    cmd = [*INFUSER, *args, out_flag, str(killed)]
    return run_with_kills(cmd, [*cmd, *resume], **kill_args)


def _episode_arrays(path: Path, i: int) -> dict[str, np.ndarray]:
    ep, extras = read_episode(path, i)
    return {
        "image": ep.images.values,
        "image_t": ep.images.t,
        "x": ep.sensor_values(),
        "x_t": ep.sensor_t,
        "u": np.asarray(ep.actions.values),
        "reward": extras["reward"],
    }


def test_collect_survives_sigkill_without_losing_or_duplicating(tmp_path):
    n = 24
    args = ["collect", "--env", "oscillator", "--episodes", str(n), "--workers", "2"]
    out = tmp_path / "killed"
    landed = clean_then_killed(
        args,
        "--out",
        tmp_path / "clean",
        out,
        kills=6,
        seed=1,
        started=lambda: (out / "episodes").is_dir(),
        window=(0.05, 1.0),
    )
    assert landed >= 3, f"only {landed} kills landed"
    print(f"collect: {landed} SIGKILLs landed")
    # Interrupted writers leave at most hidden temporary groups, never episodes.
    assert complete_indices(out) == list(range(n))
    for i in range(n):
        a, b = _episode_arrays(tmp_path / "clean", i), _episode_arrays(out, i)
        for k in a:
            np.testing.assert_array_equal(a[k], b[k], err_msg=f"episode {i} {k}")


def test_train_resumed_after_sigkill_ends_bit_identical(tmp_path):
    data = tmp_path / "data"
    _run(
        [*INFUSER, "collect", "--env", "oscillator", "--episodes", "6"]
        + ["--out", str(data)]
    )
    args = ["train", "--data", str(data), "--model", "infuser", "--T", "2"]
    args += ["--steps", "40", "--checkpoint-every", "3", "--eval-every", "5"]
    args += ["--seeds", "2", "--batch-size", "16"]
    out = tmp_path / "killed"
    metrics = out / "metrics.jsonl"
    landed = clean_then_killed(
        args,
        "--out",
        tmp_path / "clean",
        out,
        resume=["--resume"],
        kills=5,
        seed=2,
        started=lambda: metrics.exists() and metrics.stat().st_size > 0,
        window=(0.0, 1.5),
    )
    assert landed >= 3, f"only {landed} kills landed"
    print(f"train: {landed} SIGKILLs landed")
    clean_head, clean = ckpt.read(tmp_path / "clean" / "checkpoint.ckpt")
    head, payload = ckpt.read(out / "checkpoint.ckpt")
    assert payload == clean, "resumed weights or optimiser state differ"
    for h in (clean_head, head):
        h["schedule"].pop("seconds")  # wall time, the one thing allowed to differ
    assert head == clean_head

    # Every step's metrics row is there once, with the clean run's losses.
    def rows(p):
        return [json.loads(r) for r in (p / "metrics.jsonl").read_text().splitlines()]

    a, b = rows(tmp_path / "clean"), rows(out)
    assert [r["step"] for r in a] == [r["step"] for r in b]
    assert [r["train_loss"] for r in a] == [r["train_loss"] for r in b]


_WRITER = r"""
import sys
import numpy as np
from infuser.learn import checkpoint as ckpt
path, k = sys.argv[1], int(sys.argv[2])
while True:
    # Big enough that a write takes a while; each version is recognisable.
    ckpt.save(path, {"version": k}, {"w": np.full(400_000, k, np.float32)})
    k += 1
"""


def _version(path: Path) -> int:
    return ckpt.read(path)[0]["version"] if path.exists() else 0


def test_a_checkpoint_write_killed_midway_leaves_the_previous_one(tmp_path):
    path = tmp_path / "c.ckpt"
    rng = np.random.default_rng(3)
    last = 0
    for _ in range(10):
        start = last + 1
        proc = subprocess.Popen(
            [sys.executable, "-c", _WRITER, str(path), str(start)], env=ENV
        )
        while _version(path) < start:  # this writer has finished one write
            time.sleep(0.01)
        time.sleep(rng.uniform(0.0, 0.3))
        proc.send_signal(signal.SIGKILL)
        proc.wait()
        header, payload = ckpt.read(path)  # never half a file
        k = header["version"]
        w = np.frombuffer(payload[-1_600_000:], np.float32)
        assert np.all(w == k), "payload from another version than its header"
        assert k >= start
        last = k
    print(f"checkpoint writes: 10 SIGKILLs, up to version {last}")
    # Temporary files of killed writes are never taken for checkpoints.
    assert [p.name for p in tmp_path.iterdir() if not p.name.startswith(".")] == [
        "c.ckpt"
    ]


def test_the_grid_resumed_after_sigkill_writes_the_same_results(tmp_path):
    args = ["experiment", "throttled", "--env", "oscillator", "--preset", "smoke"]
    args += ["--models", "sb", "--T", "2,4", "--seeds", "2"]
    root = tmp_path / "killed"
    landed = clean_then_killed(
        args,
        "--root",
        tmp_path / "clean",
        root,
        kills=3,
        seed=4,
        started=lambda: (root / "oscillator-smoke" / "throttled").is_dir(),
        window=(0.0, 4.0),
    )
    assert landed >= 2, f"only {landed} kills landed"
    print(f"grid: {landed} SIGKILLs landed")

    def results(r: Path) -> dict[str, dict]:
        out = {}
        for p in sorted(r.rglob("result.json")):
            d = json.loads(p.read_text())
            d.pop("seconds")
            out[str(p.relative_to(r))] = d
        return out

    want, got = results(tmp_path / "clean"), results(root)
    assert want.keys() == got.keys() and len(want) == 2
    assert got == want
