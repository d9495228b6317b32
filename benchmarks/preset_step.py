"""The training step a grid preset actually runs, and where its time goes.

`python -m benchmarks.preset_step [--env bic] [--preset cpu] [--models infuser,sb]`

Trains exactly the preset's configuration: the policy widths, the image size after
pooling, the 3-seed ensemble, the environment's batch size and the data pipeline of
`train` (images pooled once at load, each member's batch gathered on the host while
the previous step runs). Real expert episodes are collected for it. The breakdown
times each part on its own, with the same shapes:

- encoder: forward and backward of every member's image batch;
- cde+decoder+loss: forward and backward of the rest of the loss from fixed
  embeddings (the integral BC loss and its solver);
- optimiser: Adam and the update of every member;
- host batching: gathering one step's indices into device arrays;
- held-out loss: one evaluation of the test windows, per `eval_every` steps.

The parts overlap inside one jitted step (XLA fuses across them), so they need not
add up to the full step.
"""

from __future__ import annotations

import argparse
import dataclasses
import os
import time
from collections.abc import Callable
from typing import Any

os.environ.setdefault("JAX_PLATFORMS", "cpu")
os.environ.setdefault("MUJOCO_GL", "egl")

import equinox as eqx  # noqa: E402
import jax  # noqa: E402
import jax.numpy as jnp  # noqa: E402
import numpy as np  # noqa: E402

from infuser.core.loss import batch_loss_embedded
from infuser.core.normalise import Normaliser
from infuser.core.policies import embed_batch
from infuser.core.streams import make_windows
from infuser.experiment.configs import get_preset
from infuser.experiment.presets import policy_config
from infuser.learn.arrays import _Arrays
from infuser.learn.ensemble import make_ensemble, member
from infuser.learn.feed import _batches, split_episodes
from infuser.learn.heldout import evaluate_loss
from infuser.learn.step import _optimiser, _train_step, _update
from infuser.sim import envs
from infuser.sim.data import collect_episodes


def median_ms(fn, *args, repeats: int) -> float:
    jax.block_until_ready(fn(*args))  # compile
    times = []
    for _ in range(repeats):
        t = time.perf_counter()
        jax.block_until_ready(fn(*args))
        times.append(time.perf_counter() - t)
    return float(np.median(times) * 1e3)


@eqx.filter_jit
def _encoder_grad(models, image):
    def loss(m, im):
        return jnp.mean(embed_batch(m, im, pooled=True) ** 2)

    E = image.shape[0]
    return [eqx.filter_grad(loss)(member(models, i), image[i]) for i in range(E)]


@eqx.filter_jit
def _rest_grad(models, z_s, tau, x, u):
    def loss(m, z, t, xx, uu):
        return batch_loss_embedded(m, z, t, xx, uu, penalty_weight=1e-4)

    return eqx.filter_vmap(eqx.filter_grad(loss))(models, z_s, tau, x, u)


@eqx.filter_jit
def _optimise(models, opt_state, lr, grads):
    return eqx.filter_vmap(_update)(models, opt_state, lr, grads)


def run(
    env: str,
    preset_name: str,
    models: list[str],
    episodes: int,
    repeats: int,
    solver: str | None = None,
    rounds: int = 3,
):
    exp = get_preset(preset_name).for_env(env)
    proto = exp.env_protocol(env)
    eps = collect_episodes(env, exp.env_config(env), episodes, seed=0)
    T = proto.Ts[0]
    train_eps, test_eps = split_episodes(eps, 0.1, 0)
    windows = make_windows(train_eps, T)
    test = make_windows(test_eps, T)
    B, E = proto.batch_size, 3
    print(
        f"{env}, preset {preset_name}: T0 = {T}, batch {B}, {E} seeds, "
        f"{len(windows)} train windows, images {windows.image.shape[1:]} -> pool "
        f"{exp.pool}; {jax.device_count()} {jax.devices()[0].platform} device(s)"
    )
    rows = []
    for model in models:
        pc = policy_config(exp, model, eps[0], envs.action_spec(env))
        if solver is not None:
            pc = dataclasses.replace(pc, solver=solver)
        # ACT's windows carry the chunk's actions past their end.
        a = pc.actions_ahead
        wins = make_windows(train_eps, T, ahead=a) if a else windows
        held_out = make_windows(test_eps, T, ahead=a) if a else test
        norm = Normaliser.fit(wins, pc.action)
        ens = make_ensemble(pc, norm, E, 0)
        opt_state = eqx.filter_vmap(_optimiser.init)(eqx.filter(ens, eqx.is_array))
        arrays = _Arrays.of(wins, pc.encoder.pool)
        idx = _batches(len(wins), B, 0, E, 0)[0]
        batch = arrays.batch(idx)
        lr = jnp.full(E, 1e-3, jnp.float32)

        full = median_ms(
            lambda e, s, b, lr=lr: _train_step(e, s, lr, 1e-4, *b),
            ens,
            opt_state,
            batch,
            repeats=repeats,
        )
        image, tau, x, u = batch
        enc = median_ms(_encoder_grad, ens, image, repeats=repeats)
        z_s = jnp.stack(
            [embed_batch(member(ens, i), image[i], pooled=True) for i in range(E)]
        )
        rest = median_ms(_rest_grad, ens, z_s, tau, x, u, repeats=repeats)
        grads = eqx.filter(ens, eqx.is_array)
        opt = median_ms(_optimise, ens, opt_state, lr, grads, repeats=repeats)
        t = time.perf_counter()
        for _ in range(repeats):
            jax.block_until_ready(arrays.batch(idx))
        host = (time.perf_counter() - t) / repeats * 1e3
        evaluate_loss(ens, held_out)  # compile
        t = time.perf_counter()
        evaluate_loss(ens, held_out)
        held = (time.perf_counter() - t) * 1e3
        per_eval = min(exp.eval_every, 100)
        rows.append((pc, ens, image))
        print(
            f"  {model:8s} full step {full:7.1f} ms ({1e3 / full:5.2f} steps/s) | "
            f"encoder fwd+bwd {enc:6.1f} | cde+decoder+loss fwd+bwd {rest:6.1f} | "
            f"optimiser {opt:5.1f} | host batching {host:5.1f} | held-out loss "
            f"{held:6.0f} ms per eval ({held / per_eval:4.1f} ms/step at one per "
            f"{per_eval} steps)"
        )
    if rows:
        pc, ens, image = rows[0]
        _reference_encoder(
            pc,
            lambda: jax.block_until_ready(_encoder_grad(ens, image)),
            E,
            B,
            int(image.shape[2]),
            repeats,
            rounds,
        )


def _reference_encoder(
    pc, ours: Callable[[], Any], E: int, B: int, size: int, repeats: int, rounds: int
):
    """The same encoder work in PyTorch, beside ours (needs `.[reference]`). Ours
    and each reference alternate, `rounds` times `repeats` calls each, and the
    ratio is taken within each round: on a shared machine the speed drifts by
    more than the gap between the two over a few minutes."""
    try:
        from benchmarks.reference.timing import encoder_fwd_bwd_step, median_call_ms
    except ImportError:
        print("  (no PyTorch reference: pip install -e '.[reference]' to add it)")
        return
    print(
        f"  encoder fwd+bwd, {E} seeds x {B} images at {size} px, {rounds} rounds of "
        f"{repeats} calls, ours and theirs alternating (median over rounds, "
        "[min, max] of the ratio):"
    )
    for name, cl, bf in (
        ("PyTorch NCHW fp32", False, False),
        ("PyTorch channels-last fp32", True, False),
        ("PyTorch channels-last bf16 autocast", True, True),
    ):
        theirs = encoder_fwd_bwd_step(pc, E, B, size, channels_last=cl, bf16=bf)
        pairs = np.array(
            [
                (median_call_ms(ours, repeats), median_call_ms(theirs, repeats))
                for _ in range(rounds)
            ]
        )
        ratio = pairs[:, 0] / pairs[:, 1]
        o, t = np.median(pairs, axis=0)
        print(
            f"    {name:36s} ours {o:6.1f} ms, theirs {t:6.1f} ms: ours / theirs "
            f"{np.median(ratio):.2f} [{ratio.min():.2f}, {ratio.max():.2f}]"
        )


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--env", default="bic")
    ap.add_argument("--preset", default="cpu")
    ap.add_argument("--models", default="infuser,sb,masb,ndp")
    ap.add_argument("--episodes", type=int, default=20)
    ap.add_argument("--repeats", type=int, default=10)
    ap.add_argument("--solver", default=None, help="instead of the preset's (rk4)")
    ap.add_argument("--rounds", type=int, default=3, help="of the PyTorch reference")
    a = ap.parse_args()
    run(a.env, a.preset, a.models.split(","), a.episodes, a.repeats, a.solver, a.rounds)


if __name__ == "__main__":
    main()
