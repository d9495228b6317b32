"""Quick benchmarks: online step latency and training throughput.

    python -m benchmarks.run [--quick]

Online latency is measured pinned to one CPU core, batch 1, N = 10 samples per
control step, on the jitted `online_step` (the numerical work) and on
`Controller.action` (what a control loop pays, Python bookkeeping included).
Training throughput is steps/s of the jitted ensemble train step at batch 128 on the
synthetic oscillator task, CPU preset, T = 2.
"""

from __future__ import annotations

import argparse
import os
import platform
import subprocess
import sys
import time

ONE_CORE = "--one-core"
if ONE_CORE in sys.argv and hasattr(os, "sched_setaffinity"):
    # Pinned before JAX starts its thread pools, so they are sized for one core.
    os.sched_setaffinity(0, {sorted(os.sched_getaffinity(0))[0]})
    os.environ["XLA_FLAGS"] = (
        "--xla_cpu_multi_thread_eigen=false intra_op_parallelism_threads=1"
    )
os.environ.setdefault("JAX_PLATFORMS", "cpu")
os.environ.setdefault("MUJOCO_GL", "egl")

import equinox as eqx  # noqa: E402
import jax  # noqa: E402
import jax.numpy as jnp  # noqa: E402
import numpy as np  # noqa: E402

from infuser import ActionSpec, Controller, make_policy, preset  # noqa: E402
from infuser.data import collect_episodes  # noqa: E402
from infuser.envs import OscillatorConfig  # noqa: E402
from infuser.normalise import Normaliser  # noqa: E402
from infuser.policies import online_start, online_step  # noqa: E402
from infuser.streams import make_windows  # noqa: E402
from infuser.train import (  # noqa: E402
    _optimiser,
    _train_step,
    make_ensemble,
)

MODELS = ("infuser", "sb", "masb", "ndp")


def _config(model: str, image: int = 16):
    return preset(
        "cpu",
        model=model,
        image_shape=(image, image, 3),
        sensor_dim=4,
        samples_per_step=10,
        action=ActionSpec(2),
    )


def online_latency(model: str, reps: int) -> dict[str, float]:
    cfg = _config(model)
    policy = make_policy(cfg, key=jax.random.key(0))
    image = jnp.zeros(cfg.image_shape, jnp.uint8)
    x = jax.random.normal(jax.random.key(1), (11, 4))
    tau = jnp.linspace(0.0, 1.0, 11)
    carry, _ = online_start(policy, image, x[0])
    # As the Controller compiles it: weights closed over as constants.
    step = jax.jit(lambda c, t, xs: online_step(policy, c, t, xs))
    # Slices made once: an eager slice is itself a dispatch, not part of the step.
    tau1, x1 = tau[1:], x[1:]
    step(carry, tau1, x1)[1].block_until_ready()
    times = np.empty(reps)
    for i in range(reps):
        t0 = time.perf_counter()
        _, u = step(carry, tau1, x1)
        u.block_until_ready()
        times[i] = time.perf_counter() - t0

    ctrl = Controller(policy, control_dt=0.05, image_period=10**9)
    ctrl.sensor(0.0, np.asarray(x[0]))
    ctrl.image(0.0, np.asarray(image))
    ctrl.action(0.0)
    xs = np.asarray(x)
    loop = np.empty(reps)
    for k in range(1, reps + 1):
        for m in range(1, 11):
            ctrl.sensor((k - 1) * 0.05 + m * 0.005, xs[m])
        t0 = time.perf_counter()
        ctrl.action(k * 0.05)
        loop[k - 1] = time.perf_counter() - t0
    return {
        "step_median_us": float(np.median(times) * 1e6),
        "step_p99_us": float(np.percentile(times, 99) * 1e6),
        "controller_median_us": float(np.median(loop[10:]) * 1e6),
        "controller_p99_us": float(np.percentile(loop[10:], 99) * 1e6),
    }


def train_throughput(model: str, seeds: int, steps: int, windows) -> float:
    cfg = _config(model)
    norm = Normaliser.fit(windows, cfg.action)
    models = make_ensemble(cfg, norm, seeds, 0)
    opt_state = eqx.filter_vmap(_optimiser.init)(eqx.filter(models, eqx.is_array))
    rng = np.random.default_rng(0)
    batches = [rng.integers(0, len(windows), (seeds, 128)) for _ in range(steps + 2)]
    lr = jnp.full(seeds, 1e-3)

    def run(idx, models, opt_state):
        w = windows.take(idx)
        return _train_step(
            models,
            opt_state,
            lr,
            1e-4,
            jnp.asarray(w.image),
            jnp.asarray(w.tau),
            jnp.asarray(w.x),
            jnp.asarray(w.u),
        )

    models, opt_state, loss = run(batches[0], models, opt_state)
    loss.block_until_ready()
    t0 = time.perf_counter()
    for idx in batches[1 : steps + 1]:
        models, opt_state, loss = run(idx, models, opt_state)
    loss.block_until_ready()
    return steps / (time.perf_counter() - t0)


def online_table(reps: int) -> None:
    print("\nonline control step (batch 1, N=10, CPU preset, pinned to one core)")
    print(
        f"{'model':8s} {'step med':>10s} {'step p99':>10s} {'ctrl med':>10s} "
        f"{'ctrl p99':>10s}   (microseconds)"
    )
    for m in MODELS:
        r = online_latency(m, reps)
        print(
            f"{m:8s} {r['step_median_us']:10.1f} {r['step_p99_us']:10.1f} "
            f"{r['controller_median_us']:10.1f} {r['controller_p99_us']:10.1f}",
            flush=True,
        )


def env_throughput(steps: int) -> None:
    """Control steps/s of one environment, with and without rendering, against
    plain dm_control ball_in_cup stepping (10 physics steps per control step)."""
    from dm_control import suite

    from infuser import envs

    print("\nenvironment, one process, random actions (control steps/s)")
    rng = np.random.default_rng(0)
    for name in ("bic", "vbic"):
        for render in (True, False):
            env = envs.make(name, render=render)
            env.reset(seed=0)
            t0 = time.perf_counter()
            for _ in range(steps):
                *_, term, trunc, _ = env.step(rng.uniform(-1, 1, 2))
                if term or trunc:
                    env.reset()
            rate = steps / (time.perf_counter() - t0)
            label = "with images (T=2)" if render else "no images"
            print(f"{name:5s} {label:18s} {rate:10.0f}", flush=True)
    dm = suite.load("ball_in_cup", "catch", task_kwargs={"random": 0})
    dm.reset()
    t0 = time.perf_counter()
    for _ in range(steps):
        if dm.step(rng.uniform(-1, 1, 2)).last():
            dm.reset()
    rate = steps / (time.perf_counter() - t0)
    print(f"{'dm_control ball_in_cup (state only)':24s} {rate:10.0f}", flush=True)


def main() -> None:
    p = argparse.ArgumentParser()
    p.add_argument("--quick", action="store_true")
    p.add_argument(ONE_CORE, action="store_true", help="(internal) online table only")
    args = p.parse_args()
    reps = 300 if args.quick else 3000
    if args.one_core:
        online_table(reps)
        return
    steps = 5 if args.quick else 30
    print(
        f"machine: {platform.machine()}, {os.cpu_count()} cores, jax {jax.__version__}"
    )
    sys.stdout.flush()
    env_throughput(500 if args.quick else 3000)
    cmd = [sys.executable, "-m", "benchmarks.run", ONE_CORE]
    subprocess.run(cmd + (["--quick"] if args.quick else []), check=True)
    env = OscillatorConfig(image_size=16)
    windows = make_windows(collect_episodes("oscillator", env, 40), 2)
    print("\ntraining step, batch 128, T=2, N=10, 16x16 images, CPU preset, all cores")
    print(
        f"{'model':8s} {'1 seed':>12s} {'3 seeds':>12s}   (steps/s; 3 seeds = one "
        "vmapped step over all three)"
    )
    for m in MODELS:
        one = train_throughput(m, 1, steps, windows)
        three = train_throughput(m, 3, steps, windows)
        print(f"{m:8s} {one:12.2f} {three:12.2f}", flush=True)


if __name__ == "__main__":
    main()
