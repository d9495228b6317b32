"""Timings of the torch reference, measured the way benchmarks.run measures ours."""

from __future__ import annotations

import time

import numpy as np
import torch

from .torch_policies import Online, from_infuser, window_loss


def online_latency(policy, reps: int) -> dict[str, float]:
    """One interval (N = 10 samples) and the action, batch 1, no autograd."""
    ref = Online(from_infuser(policy))
    cfg = policy.config
    rng = np.random.default_rng(1)
    x = torch.tensor(rng.normal(0, 1, (11, cfg.sensor_dim)), dtype=torch.float32)
    tau = torch.linspace(0.0, 1.0, 11)
    ref.start(torch.zeros(cfg.image_shape, dtype=torch.uint8), x[0])
    carry = ref.zs, ref.state, ref.tau, ref.xn
    times = np.empty(reps)
    for i in range(reps):
        ref.zs, ref.state, ref.tau, ref.xn = carry
        t0 = time.perf_counter()
        ref.step(tau[1:], x[1:])
        times[i] = time.perf_counter() - t0
    return {
        "step_median_us": float(np.median(times) * 1e6),
        "step_p99_us": float(np.percentile(times, 99) * 1e6),
    }


def train_throughput(policy, windows, steps: int, penalty_weight: float) -> float:
    """Adam steps/s on the same batches of 128 windows as ours."""
    ref = from_infuser(policy)
    opt = torch.optim.Adam(ref.parameters(), lr=1e-3)
    tau = windows.tau[0]
    if not np.allclose(windows.tau, tau):
        raise ValueError("the reference batches windows that share timestamps")
    N = policy.config.samples_per_step
    rng = np.random.default_rng(0)
    tau_t = torch.tensor(tau, dtype=torch.float32)

    def step(idx):
        w = windows.take(idx)
        loss = window_loss(
            ref,
            torch.from_numpy(w.image),
            tau_t,
            torch.from_numpy(w.x.astype(np.float32)),
            torch.from_numpy(w.u.astype(np.float32)),
            N,
            penalty_weight,
        )
        opt.zero_grad()
        loss.backward()
        opt.step()

    step(rng.integers(0, len(windows), 128))
    batches = [rng.integers(0, len(windows), 128) for _ in range(steps)]
    t0 = time.perf_counter()
    for idx in batches:
        step(idx)
    return steps / (time.perf_counter() - t0)


def encoder_fwd_bwd_step(
    cfg,
    members: int,
    batch: int,
    size: int,
    *,
    channels_last: bool,
    bf16: bool,
):
    """One forward and backward of `members` encoders, each on its own `batch`
    images of `size` px, as a callable: what our ensemble step's encoder does,
    written as PyTorch users write it (a loop over the models; channels-last and
    bf16 autocast optional). Warmed up."""
    from .torch_policies import Encoder

    torch.manual_seed(0)
    enc = cfg.encoder
    encs = [
        Encoder(cfg.image_shape[2], enc.width, enc.embed, enc.stem_stride)
        for _ in range(members)
    ]
    xs = [torch.randn(batch, cfg.image_shape[2], size, size) for _ in range(members)]
    if channels_last:
        encs = [e.to(memory_format=torch.channels_last) for e in encs]
        xs = [x.contiguous(memory_format=torch.channels_last) for x in xs]
    params = [p for e in encs for p in e.parameters()]

    def step():
        with torch.autocast("cpu", dtype=torch.bfloat16, enabled=bf16):
            loss = sum(
                (e(x).float() ** 2).mean() for e, x in zip(encs, xs, strict=True)
            )
        for p in params:
            p.grad = None
        loss.backward()

    for _ in range(3):
        step()
    return step


def median_call_ms(step, repeats: int) -> float:
    times = np.empty(repeats)
    for i in range(repeats):
        t0 = time.perf_counter()
        step()
        times[i] = time.perf_counter() - t0
    return float(np.median(times) * 1e3)
