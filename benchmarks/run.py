"""Every benchmark, printed as one report: `make bench` (or `python -m benchmarks.run`).

1. Online control step: one interval (N = 10 samples) and its action, batch 1,
   pinned to one core; the image encoder for one image.
2. Training step at batch 128, T = 2 and T = 8, CPU preset: steps/s, samples/s and
   the peak RSS of a process that does nothing else.
3. Scaling of training and online cost with T, N, latent size and batch.
4. Environments with and without rendering against plain dm_control stepping, and
   lockstep evaluation against the same environments one at a time.
5. The PyTorch/torchcde reference (benchmarks/reference, `pip install -e
   '.[reference]'`): the same rows 1-2 beside ours, with the ratio, after checking
   that it computes the same function as ours.

Head-to-head rows use the 3/8-rule fourth-order Runge-Kutta on both sides (what
torchdiffeq calls "rk4"; it costs what our default classical RK4 costs), one step
per sample gap. Each training row runs in its own subprocess, so RSS is its own.
"""

from __future__ import annotations

import argparse
import functools
import json
import os
import platform
import resource
import subprocess
import sys
import time

ONE_CORE = "--one-core"
if ONE_CORE in sys.argv and hasattr(os, "sched_setaffinity"):
    # Pinned before JAX or torch start their thread pools, so they size for one core.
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

from infuser import ActionSpec, Controller, make_policy, policy_preset  # noqa: E402
from infuser.core.normalise import Normaliser  # noqa: E402
from infuser.core.policies import embed, online_start, online_step  # noqa: E402
from infuser.core.streams import make_windows  # noqa: E402
from infuser.learn.ensemble import make_ensemble  # noqa: E402
from infuser.learn.step import _optimiser, _train_step  # noqa: E402
from infuser.sim.data import collect_episodes  # noqa: E402
from infuser.sim.envs import OscillatorConfig  # noqa: E402

MODELS = ("infuser", "sb", "masb", "ndp", "act")
REFERENCE = ("infuser", "sb", "ndp")
PENALTY = 1e-4


def _have_reference() -> bool:
    try:
        import torchcde  # noqa: F401
    except ImportError:
        return False
    return True


def _config(model: str, image: int = 16, N: int = 10, latent: int = 32):
    return policy_preset(
        "cpu",
        model=model,
        image_shape=(image, image, 3),
        sensor_dim=4,
        samples_per_step=N,
        action=ActionSpec(2),
        fusion_out=latent,
        solver="rk38",
    )


def _stats(times: np.ndarray) -> tuple[float, float]:
    return float(np.median(times) * 1e6), float(np.percentile(times, 99) * 1e6)


# --------------------------------------------------------------------- 1. online


def online_latency(model: str, reps: int, N: int = 10, latent: int = 32) -> dict:
    cfg = _config(model, N=N, latent=latent)
    policy = make_policy(cfg, key=jax.random.key(0))
    image = jnp.zeros(cfg.image_shape, jnp.uint8)
    x = jax.random.normal(jax.random.key(1), (N + 1, 4))
    tau = jnp.linspace(0.0, 1.0, N + 1)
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
    out = dict(zip(("step_med", "step_p99"), _stats(times), strict=True))
    if N != 10 or latent != 32:
        return out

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
    out.update(zip(("ctrl_med", "ctrl_p99"), _stats(loop[10:]), strict=True))
    if model in REFERENCE and _have_reference():
        from benchmarks.reference.timing import online_latency as ref_latency

        r = ref_latency(policy, max(reps // 10, 50))
        out["ref_med"], out["ref_p99"] = r["step_median_us"], r["step_p99_us"]
    return out


def encoder_latency(reps: int) -> tuple[float, float]:
    cfg = policy_preset(
        "cpu",
        model="infuser",
        image_shape=(64, 64, 3),
        sensor_dim=4,
        samples_per_step=10,
        action=ActionSpec(2),
    )
    policy = make_policy(cfg, key=jax.random.key(0))
    f = jax.jit(lambda im: embed(policy, im))
    image = jnp.zeros(cfg.image_shape, jnp.uint8)
    f(image).block_until_ready()
    times = np.empty(reps)
    for i in range(reps):
        t0 = time.perf_counter()
        f(image).block_until_ready()
        times[i] = time.perf_counter() - t0
    return _stats(times)


def online_report(reps: int) -> None:
    if _have_reference():
        import torch

        torch.set_num_threads(1)
    print("\n1. online control step: one interval of N=10 samples and its action,")
    print("   batch 1, CPU preset, pinned to one core (microseconds)")
    print(
        f"   {'model':8s} {'median':>8s} {'p99':>8s} {'ctrl med':>9s} {'ctrl p99':>9s}"
        f" {'ref med':>9s} {'ref p99':>9s} {'ref/ours':>9s}"
    )
    for m in MODELS:
        r = online_latency(m, reps)
        if "ref_med" in r:
            ratio = r["ref_med"] / r["step_med"]
            ref = f" {r['ref_med']:9.0f} {r['ref_p99']:9.0f} {ratio:8.1f}x"
        else:
            ref = f" {'-':>9s} {'-':>9s} {'-':>9s}"
        print(
            f"   {m:8s} {r['step_med']:8.1f} {r['step_p99']:8.1f} {r['ctrl_med']:9.1f} "
            f"{r['ctrl_p99']:9.1f}{ref}",
            flush=True,
        )
    med, p99 = encoder_latency(reps)
    print(f"   image encoder, one 64x64 image: median {med:.0f}, p99 {p99:.0f}")
    print("\n3b. online InFuser step vs N and latent size (median microseconds)")
    base = online_latency("infuser", reps // 2)["step_med"]
    for N in (5, 20):
        r = online_latency("infuser", reps // 2, N=N)["step_med"]
        print(f"   N={N:<3d} {r:8.1f}  ({r / base:.2f}x of N=10)", flush=True)
    for lat in (16, 64):
        r = online_latency("infuser", reps // 2, latent=lat)["step_med"]
        print(f"   fusion_out={lat:<3d} {r:8.1f}  ({r / base:.2f}x of 32)", flush=True)


# ------------------------------------------------------------------- 2. training


def _windows(T: int, N: int):
    env = OscillatorConfig(image_size=16, N=N)
    return make_windows(collect_episodes("oscillator", env, 40), T)


def train_steps_per_s(
    model: str, T: int, steps: int, seeds: int, N: int, latent: int, batch: int
) -> float:
    cfg = _config(model, N=N, latent=latent)
    windows = _windows(T, N)
    norm = Normaliser.fit(windows, cfg.action)
    models = make_ensemble(cfg, norm, seeds, 0)
    opt_state = eqx.filter_vmap(_optimiser.init)(eqx.filter(models, eqx.is_array))
    rng = np.random.default_rng(0)
    batches = [rng.integers(0, len(windows), (seeds, batch)) for _ in range(steps + 1)]
    lr = jnp.full(seeds, 1e-3)

    def run(idx, models, opt_state):
        w = windows.take(idx)
        return _train_step(
            models,
            opt_state,
            lr,
            PENALTY,
            jnp.asarray(w.image),
            jnp.asarray(w.tau),
            jnp.asarray(w.x),
            jnp.asarray(w.u),
        )

    models, opt_state, loss, _ = run(batches[0], models, opt_state)
    loss.block_until_ready()
    t0 = time.perf_counter()
    for idx in batches[1:]:
        models, opt_state, loss, _ = run(idx, models, opt_state)
    loss.block_until_ready()
    return steps / (time.perf_counter() - t0)


def reference_steps_per_s(model: str, T: int, steps: int) -> float:
    import torch

    from benchmarks.reference.timing import train_throughput

    torch.set_num_threads(os.cpu_count() or 1)
    cfg = _config(model)
    windows = _windows(T, 10)
    policy = make_policy(cfg, key=jax.random.key(0))
    policy = eqx.tree_at(lambda p: p.norm, policy, Normaliser.fit(windows, cfg.action))
    return train_throughput(policy, windows, steps, PENALTY)


def _train_child(args) -> None:
    spec = json.loads(args.train)
    if spec.pop("reference"):
        rate = reference_steps_per_s(spec["model"], spec["T"], spec["steps"])
    else:
        rate = train_steps_per_s(**spec)
    print(json.dumps({"steps_per_s": rate, "rss_mb": _peak_rss_mb()}))


def _peak_rss_mb() -> float:
    # VmHWM starts afresh at exec; ru_maxrss would carry the parent's peak over.
    try:
        with open("/proc/self/status") as f:
            for line in f:
                if line.startswith("VmHWM:"):
                    return int(line.split()[1]) / 1024
    except OSError:
        pass
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024


def _train(
    model: str,
    T: int,
    steps: int,
    *,
    seeds: int = 1,
    N: int = 10,
    latent: int = 32,
    batch: int = 128,
    reference: bool = False,
) -> dict:
    spec = dict(model=model, T=T, steps=steps, reference=reference)
    if not reference:
        spec.update(seeds=seeds, N=N, latent=latent, batch=batch)
    cmd = [sys.executable, "-m", "benchmarks.run", "--train", json.dumps(spec)]
    out = subprocess.run(cmd, check=True, capture_output=True, text=True).stdout
    return json.loads(out.strip().splitlines()[-1])


def training_report(steps: int) -> None:
    ref = _have_reference()
    print("\n2. training step, batch 128, N=10, 16x16 images, CPU preset, all cores")
    print(
        f"   {'model':8s} {'T':>2s} {'steps/s':>8s} {'samples/s':>10s} {'RSS MB':>7s}"
        f" {'3 seeds':>8s} {'ref st/s':>9s} {'ref RSS':>8s} {'ours/ref':>9s}"
        f" {'vs SB':>6s}"
    )
    rates: dict[tuple[str, int], float] = {}
    for T in (2, 8):
        for m in ("sb", "infuser", "masb", "ndp"):
            r = _train(m, T, steps if T == 2 else max(steps // 3, 3))
            rates[m, T] = r["steps_per_s"]
            three = (
                f"{_train(m, T, max(steps // 3, 3), seeds=3)['steps_per_s']:8.2f}"
                if T == 2
                else f"{'-':>8s}"
            )
            if ref and m in REFERENCE:
                rr = _train(m, T, max(steps // 3, 3), reference=True)
                refs = (
                    f" {rr['steps_per_s']:9.2f} {rr['rss_mb']:8.0f}"
                    f" {r['steps_per_s'] / rr['steps_per_s']:8.2f}x"
                )
            else:
                refs = f" {'-':>9s} {'-':>8s} {'-':>9s}"
            rate = r["steps_per_s"]
            print(
                f"   {m:8s} {T:2d} {rate:8.2f} {128 * rate:10.0f}"
                f" {r['rss_mb']:7.0f} {three}{refs}"
                f" {r['steps_per_s'] / rates['sb', T]:5.2f}x",
                flush=True,
            )
    print("   (3 seeds: one vmapped step over a 3-member ensemble)")

    print("\n3a. InFuser training cost (ms per step) vs T, N, latent size and batch")
    base = 1e3 / rates["infuser", 2]
    for T in (2, 4, 8):
        rate = (
            rates.get(("infuser", T))
            or _train("infuser", T, max(steps // 2, 3))["steps_per_s"]
        )
        ms = 1e3 / rate
        print(
            f"   T={T:<4d} {ms:8.1f}  ({ms / base:.2f}x of T=2; intervals: {T - 1})",
            flush=True,
        )
    for N in (5, 20):
        ms = 1e3 / _train("infuser", 2, steps, N=N)["steps_per_s"]
        print(f"   N={N:<4d} {ms:8.1f}  ({ms / base:.2f}x of N=10)", flush=True)
    for lat in (16, 64):
        ms = 1e3 / _train("infuser", 2, steps, latent=lat)["steps_per_s"]
        print(f"   latent={lat:<3d} {ms:8.1f}  ({ms / base:.2f}x of 32)", flush=True)
    for b in (32, 512):
        ms = 1e3 / _train("infuser", 2, max(steps // 2, 3), batch=b)["steps_per_s"]
        print(f"   batch={b:<4d} {ms:8.1f}  ({ms / base:.2f}x of 128)", flush=True)


# ---------------------------------------------------------------- 4. environments


def env_report(steps: int, rollouts: int) -> None:
    from dm_control import suite

    from infuser.sim import envs
    from infuser.sim.env_pool import default_workers
    from infuser.sim.evaluate import policy_rollouts

    print("\n4a. environment, one process, random actions (control steps/s)")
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
            print(f"   {name:5s} {label:18s} {rate:10.0f}", flush=True)
    dm = suite.load("ball_in_cup", "catch", task_kwargs={"random": 0})
    dm.reset()
    t0 = time.perf_counter()
    for _ in range(steps):
        if dm.step(rng.uniform(-1, 1, 2)).last():
            dm.reset()
    base = steps / (time.perf_counter() - t0)
    print(f"   dm_control ball_in_cup (state only) {base:8.0f}", flush=True)

    cfg = envs.default_config("bic")
    policy = make_policy(
        policy_preset(
            "cpu",
            model="infuser",
            image_shape=(cfg.image_size, cfg.image_size, 3),
            sensor_dim=4,
            samples_per_step=cfg.N,
            action=ActionSpec(2),
        ),
        key=jax.random.key(0),
    )

    def make_env():
        return envs.make("bic")

    seeds = list(range(rollouts))
    policy_rollouts(make_env, policy, seeds)  # compile
    policy_rollouts(make_env, policy, seeds[:1])
    t0 = time.perf_counter()
    rolls, _ = policy_rollouts(make_env, policy, seeds)
    lockstep = sum(r.steps for r in rolls) / (time.perf_counter() - t0)
    t0 = time.perf_counter()
    n = 0
    for s in seeds:
        one, _ = policy_rollouts(make_env, policy, [s])
        n += one[0].steps
    single = n / (time.perf_counter() - t0)
    print(
        f"\n4b. closed-loop evaluation, BiC, InFuser (CPU preset, 64x64, T=2), "
        f"{rollouts} rollouts\n"
        f"   lockstep, one batched policy call per step: {lockstep:8.0f} steps/s"
        f"\n   the same environments one at a time:        {single:8.0f} steps/s"
        f"\n   ratio {lockstep / single:.2f}x",
        flush=True,
    )
    workers = default_workers(len(seeds))
    if workers:
        t0 = time.perf_counter()
        pooled, _ = policy_rollouts(
            functools.partial(envs.make, "bic"), policy, seeds, workers=workers
        )
        rate = sum(r.steps for r in pooled) / (time.perf_counter() - t0)
        print(
            f"   lockstep, environments in {workers} worker processes: {rate:5.0f} "
            f"steps/s ({rate / lockstep:.2f}x; the same rollouts: {pooled == rolls})",
            flush=True,
        )


def cloth_report(episodes: int) -> None:
    """Cloth-Covering driven by its scripted expert on one core, and where a control
    step's time goes."""
    import mujoco

    from infuser.sim import envs
    from infuser.sim.experts.cloth_expert import ClothExpert

    print("\n4c. Cloth-Covering, scripted expert, one core (control steps/s)")
    for render in (True, False):
        env = envs.make("cc", render=render)
        expert = ClothExpert()
        steps = 0
        t0 = time.perf_counter()
        for s in range(episodes):
            _, info = env.reset(seed=s)
            while True:
                *_, term, trunc, info = env.step(expert(info))
                steps += 1
                if term or trunc:
                    break
        rate = steps / (time.perf_counter() - t0)
        label = "with images (T=10), reward" if render else "no images, reward"
        print(f"   cc    {label:26s} {rate:8.0f}", flush=True)
    # One expert episode again, timing its parts separately on the same states.
    env = envs.make("cc", render=True)
    expert = ClothExpert()
    _, info = env.reset(seed=0)
    m, d = env.model, env.data
    physics = reward = image = 0.0
    for _ in range(env.config.max_steps):
        saved = mujoco.MjData(m)
        mujoco.mj_copyData(saved, m, d)
        t0 = time.perf_counter()
        for _ in range(env.config.N):
            mujoco.mj_step2(m, d)
            mujoco.mj_step1(m, d)
        t1 = time.perf_counter()
        env.coverage()
        t2 = time.perf_counter()
        env._render()
        t3 = time.perf_counter()
        physics, reward, image = physics + t1 - t0, reward + t2 - t1, image + t3 - t2
        mujoco.mj_copyData(d, m, saved)
        *_, info = env.step(expert(info))
    k = env.config.max_steps
    print(
        f"   per control step: physics ({env.config.N} x 2 ms) "
        f"{physics / k * 1e3:.2f} ms, segmentation reward "
        f"{reward / k * 1e3:.2f} ms, one image {image / k * 1e3:.2f} ms "
        f"(every T = {env.config.T} steps)",
        flush=True,
    )


def reference_check() -> None:
    from benchmarks.reference.check import main as check

    print("\n5. ", end="")
    check()


def main() -> None:
    p = argparse.ArgumentParser()
    p.add_argument("--quick", action="store_true", help="few repetitions, a smoke run")
    p.add_argument(
        "--only",
        default="check,online,train,env,cc",
        help="comma-separated sections to run (default: all of "
        "check,online,train,env,cc)",
    )
    p.add_argument(ONE_CORE, action="store_true", help="(internal) online rows")
    p.add_argument("--cc", action="store_true", help="(internal) with --one-core")
    p.add_argument("--train", default=None, help="(internal) one training row")
    args = p.parse_args()
    if args.train:
        _train_child(args)
        return
    reps = 300 if args.quick else 3000
    if args.one_core:
        if args.cc:
            cloth_report(4 if args.quick else 20)
        else:
            online_report(reps)
        return
    ref = _have_reference()
    versions = f"jax {jax.__version__}"
    if ref:
        import torch
        import torchcde

        versions += f", torch {torch.__version__}, torchcde {torchcde.__version__}"
    print(f"machine: {platform.machine()}, {os.cpu_count()} cores, {versions}")
    only = set(args.only.split(","))
    unknown = only - {"check", "online", "train", "env", "cc"}
    if unknown:
        p.error(f"unknown sections {sorted(unknown)}; have check,online,train,env,cc")
    if not ref:
        print("(no reference columns: pip install -e '.[reference]' to add them)")
    elif "check" in only:
        reference_check()
    sys.stdout.flush()
    if "online" in only:
        cmd = [sys.executable, "-m", "benchmarks.run", ONE_CORE]
        subprocess.run(cmd + (["--quick"] if args.quick else []), check=True)
    if "train" in only:
        training_report(4 if args.quick else 20)
    if "env" in only:
        env_report(500 if args.quick else 3000, 4 if args.quick else 16)
    if "cc" in only:
        cmd = [sys.executable, "-m", "benchmarks.run", ONE_CORE, "--cc"]
        subprocess.run(cmd + (["--quick"] if args.quick else []), check=True)


if __name__ == "__main__":
    main()
