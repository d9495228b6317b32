"""Environments stepped in worker processes: the same rollouts and frames as in
this process, and clear errors when a worker cannot build its environments or
dies mid-evaluation."""

import dataclasses
import functools
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

from infuser.experiment.provenance import checkpoint_env
from infuser.learn.ensemble import load_policy, member
from infuser.sim import envs
from infuser.sim.env_pool import MIN_SHARE, EnvPool, default_workers
from infuser.sim.evaluate import evaluate_checkpoint, policy_rollouts

CKPT = (
    Path(__file__).resolve().parent.parent
    / "results/experiments/checkpoints/bic-cpu-converged-b64/throttled/infuser/T2"
    / "checkpoint.ckpt"
)


@pytest.mark.slow  # compiling the policy takes most of a minute
def test_an_evaluation_in_workers_is_this_process_evaluation():
    _, header = load_policy(CKPT)
    name, cfg = checkpoint_env(CKPT, header)
    size = header["policy"]["image_shape"][0]
    cfg = {**dataclasses.asdict(cfg), "image_size": size, "max_steps": 40}
    seeds = list(range(100, 112))
    here = evaluate_checkpoint(CKPT, name, cfg, seeds, record=3, workers=0)
    # Two members at a time, each stepping while the other acts, 3 workers.
    there = evaluate_checkpoint(CKPT, name, cfg, seeds, record=3, workers=3)
    assert [r for r, _ in here] == [r for r, _ in there]
    assert len(here) == 3 and not there[1][1]  # only the first member records
    for a, b in zip(here[0][1], there[0][1], strict=True):
        assert len(a) == len(b) > 0
        for fa, fb in zip(a, b, strict=True):
            for key in ("image", "action", "memory"):
                np.testing.assert_array_equal(fa[key], fb[key])
    make_env = functools.partial(envs.make, name, **cfg)
    policy = member(load_policy(CKPT)[0], 1)
    alone, _ = policy_rollouts(make_env, policy, seeds, workers=2)
    assert alone == here[1][0]


@pytest.mark.parametrize("workers", [0, 2])
def test_a_pool_steps_only_the_environments_it_is_given(workers):
    make_env = functools.partial(envs.make, "bic", render=False)
    with EnvPool(make_env, 5, workers=workers) as pool:
        obs = pool.reset([0, 1, 2, 3, 4])
        assert len(obs) == 5 and obs[0]["x"].shape == obs[4]["x"].shape
        out = pool.step({1: np.zeros(2), 4: np.ones(2)}, 0)
        assert sorted(out) == [1, 4]
        (o, r, term, trunc, info), why = out[4]
        assert why is None and np.isfinite(r) and info["step"] == 1
        # Environment 0 was not stepped: its next step is its first.
        (_, _, _, _, info0), _ = pool.step({0: np.zeros(2)}, 1)[0]
        assert info0["step"] == 1
        # Work in flight comes back oldest first, each with its own results.
        pool.submit_step({2: np.zeros(2)}, 1)
        pool.submit_reset({4: 9})
        assert sorted(pool.collect()) == [2]
        assert pool.collect()[4]["x"].shape == obs[4]["x"].shape
        with pytest.raises(ValueError, match="0 to 4\\); got \\[5\\]"):
            pool.submit_step({5: np.zeros(2)}, 2)
        with pytest.raises(RuntimeError, match="no work submitted"):
            pool.collect()


def test_default_workers_give_each_a_share_of_several():
    cores = len(os.sched_getaffinity(0))
    assert default_workers(MIN_SHARE - 1) == 0
    assert default_workers(1000) == (cores if cores > 1 else 0)
    with pytest.raises(ValueError, match="workers must be >= 0; got -1"):
        EnvPool(functools.partial(envs.make, "bic"), 2, workers=-1)


def test_a_make_env_that_cannot_travel_is_refused_by_name():
    with pytest.raises(ValueError, match="picklable make_env"):
        EnvPool(lambda: envs.make("bic"), 4, workers=2)


def test_a_worker_that_cannot_build_its_environments_says_why():
    with pytest.raises(RuntimeError, match="worker failed: ValueError: .*nope"):
        EnvPool(functools.partial(envs.make, "nope"), 4, workers=2)


def test_a_worker_killed_mid_evaluation_is_named_not_waited_for():
    make_env = functools.partial(envs.make, "bic", render=False)
    pool = EnvPool(make_env, 4, workers=2)
    try:
        pool.reset([0, 1, 2, 3])
        victim = pool._workers[1].proc
        os.kill(victim.pid, signal.SIGKILL)
        victim.wait()
        with pytest.raises(RuntimeError, match=r"exit status -9 mid-evaluation"):
            pool.step({b: np.zeros(2) for b in range(4)}, 0)
    finally:
        pool.close()


def test_workers_end_when_the_evaluating_process_is_killed(tmp_path):
    script = tmp_path / "hold.py"
    script.write_text(
        "import functools, sys, time\n"
        "from infuser.sim import envs\n"
        "from infuser.sim.env_pool import EnvPool\n"
        "pool = EnvPool(functools.partial(envs.make, 'bic', render=False), 4, 2)\n"
        "pool.reset([0, 1, 2, 3])\n"
        "print(*(w.proc.pid for w in pool._workers), flush=True)\n"
        "time.sleep(600)\n"
    )
    proc = subprocess.Popen(
        [sys.executable, str(script)], stdout=subprocess.PIPE, text=True
    )
    try:
        pids = [int(p) for p in proc.stdout.readline().split()]
        assert len(pids) == 2
    finally:
        proc.kill()
        proc.wait()
        proc.stdout.close()
    deadline = time.monotonic() + 20
    while any(_alive(p) for p in pids) and time.monotonic() < deadline:
        time.sleep(0.1)
    assert not any(_alive(p) for p in pids)


def _alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    # A worker that has exited but not been reaped by its (killed) parent is a
    # zombie until init reaps it: not running.
    try:
        with open(f"/proc/{pid}/stat") as f:
            return f.read().split(")")[-1].split()[0] != "Z"
    except FileNotFoundError:
        return False


@pytest.mark.parametrize("name", ["bic", "vbic", "cc"])
def test_a_reset_forgets_what_the_environment_did_before(name):
    # A pool's environments are reset again for each member of an ensemble,
    # where each member's rollouts once had environments of their own.
    fresh = envs.make(name, render=False)
    used = envs.make(name, render=False)
    used.reset(seed=1)
    rng = np.random.default_rng(0)
    dim = used.action_spec.dim
    for _ in range(5):
        used.step(used.action_spec.for_env(rng.uniform(-1, 1, dim)))
    runs = []
    for env in (fresh, used):
        obs, _ = env.reset(seed=3)
        xs, rs = [obs["x"]], []
        for k in range(5):
            obs, r, *_ = env.step(env.action_spec.for_env(np.full(dim, 0.1 * k)))
            xs.append(obs["x"])
            rs.append(r)
        runs.append((np.stack(xs), rs))
    np.testing.assert_array_equal(runs[0][0], runs[1][0])
    assert runs[0][1] == runs[1][1]
