"""A soak of the online controller: a long real-time-shaped message stream.

`python -m benchmarks.controller_soak [--messages 1000000] [--T 2]`

A 500 Hz sensor stream (N = 10 samples per 50 Hz control step), an image every T
control steps, of which some are dropped and some arrive late (after the action
they were due for, stamped at their capture time), and a few sensor samples that
arrive after the action that followed them. The policy is the `cpu` preset's
InFuser on Ball-in-Cup's shapes (random weights: the cost does not depend on them).
Prints messages/s, the latency of `action()` (p50, p99, max) for the first and the
last tenth of the run, and the resident memory at the start and the end, so drift
in either shows.
"""

from __future__ import annotations

import argparse
import dataclasses
import os
import time

os.environ.setdefault("JAX_PLATFORMS", "cpu")

import jax  # noqa: E402
import numpy as np  # noqa: E402

from infuser.core.actions import ActionSpec
from infuser.core.config import policy_preset
from infuser.core.policies import make_policy
from infuser.deploy.controller import Controller


def _rss_mb() -> float:
    with open("/proc/self/statm") as f:
        pages = int(f.read().split()[1])
    return pages * os.sysconf("SC_PAGE_SIZE") / 2**20


def soak(messages: int, T: int, p_drop: float, p_late: float, seed: int) -> None:
    N, dt, n = 10, 0.02, 4
    cfg = policy_preset(
        "cpu",
        model="infuser",
        image_shape=(64, 64, 3),
        sensor_dim=n,
        samples_per_step=N,
        action=ActionSpec(2),
    )
    cfg = dataclasses.replace(cfg, encoder=dataclasses.replace(cfg.encoder, pool=2))
    policy = make_policy(cfg, key=jax.random.PRNGKey(0))
    ctrl = Controller(policy, control_dt=dt, image_period=T)
    rng = np.random.default_rng(seed)
    frames = rng.integers(0, 256, (8, 64, 64, 3), np.uint8)
    sent = 0
    latencies: list[float] = []
    late_image: tuple[float, np.ndarray] | None = None
    k = 0
    x = np.zeros(n, np.float32)
    rss = []  # measured after 200 actions have compiled every shape
    t_start = None
    while sent < messages:
        t = k * dt
        if k:
            for i in range(1, N + 1):
                x += rng.normal(0, 0.01, n).astype(np.float32)
                ctrl.sensor((k - 1) * dt + i * dt / N, x)
                sent += 1
        if k == 0:
            ctrl.sensor(0.0, x)
            sent += 1
        if late_image is not None:
            ctrl.image(*late_image)
            sent += 1
            late_image = None
        if k % T == 0:
            frame = frames[rng.integers(len(frames))]
            u = rng.random()
            if k == 0 or u >= p_drop + p_late:
                ctrl.image(t, frame)
                sent += 1
            elif u >= p_drop:
                late_image = (t, frame)  # delivered after this step's action
        t0 = time.perf_counter()
        ctrl.action(t)
        latencies.append(time.perf_counter() - t0)
        sent += 1
        if k and rng.random() < 0.01:
            ctrl.sensor(t - dt / (2 * N), x)  # a sample overtaken by the action
            sent += 1
        if k == 200:
            rss.append(_rss_mb())
            t_start, sent_start = time.perf_counter(), sent
        k += 1
    assert t_start is not None
    seconds = time.perf_counter() - t_start
    rss.append(_rss_mb())
    lat = np.asarray(latencies[200:]) * 1e3
    tenth = len(lat) // 10

    def q(a):
        p50, p99 = np.percentile(a, [50, 99])
        return f"p50 {p50:.3f} p99 {p99:.3f} max {a.max():.2f}"

    print(
        f"controller soak: {sent} messages ({k} actions, T={T}, N={N}, "
        f"{p_drop:.0%} of images dropped, {p_late:.0%} late; "
        f"{ctrl.late_samples} late samples)"
    )
    print(f"  {(sent - sent_start) / seconds:,.0f} messages/s after warm-up")
    print(f"  action latency ms, first tenth: {q(lat[:tenth])}")
    print(f"  action latency ms, last tenth:  {q(lat[-tenth:])}")
    print(f"  action latency ms, all:         {q(lat)}")
    print(f"  RSS {rss[0]:.0f} MB after warm-up, {rss[1]:.0f} MB at the end")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--messages", type=int, default=1_000_000)
    ap.add_argument("--T", type=int, default=2)
    ap.add_argument("--p-drop", type=float, default=0.1)
    ap.add_argument("--p-late", type=float, default=0.1)
    ap.add_argument("--seed", type=int, default=0)
    a = ap.parse_args()
    soak(a.messages, a.T, a.p_drop, a.p_late, a.seed)


if __name__ == "__main__":
    main()
