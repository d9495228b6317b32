"""The training step of a preset that trains on chains of intervals, per model.

`python -m benchmarks.chain_step [--env vbic] [--preset P] [--T 4] [--models ...]`

Times `train._train_step` with `train.chain_loss` at the preset's shapes: its
policy widths and memory, 3 members, `batch_size // chain` chains of `chain`
windows each, images pooled by the preset's factor, and T given (T0 or a
fine-tune's). The windows are random: the step's cost does not depend on their
values. A chain is sequential in its windows, and each window's solver scan in its
steps, so the step's cost is mostly how many small operations run one after
another, not their arithmetic.
"""

from __future__ import annotations

import argparse
import os

os.environ.setdefault("JAX_PLATFORMS", "cpu")
os.environ.setdefault("MUJOCO_GL", "egl")

import equinox as eqx  # noqa: E402
import jax  # noqa: E402
import jax.numpy as jnp  # noqa: E402
import numpy as np  # noqa: E402

from benchmarks.preset_step import median_ms  # noqa: E402
from infuser.core.normalise import Normaliser
from infuser.experiment.configs import get_preset
from infuser.experiment.presets import policy_config
from infuser.learn.chain import chain_loss
from infuser.learn.ensemble import make_ensemble
from infuser.learn.step import _optimiser, _train_step
from infuser.sim import envs
from infuser.sim.data import collect_episodes

# The vBiC Throttled-BC grid's preset.
DEFAULT = (
    "cpu-converged-b64-proprio-dart-chain16-gru-w128-m128-3000ep-hidden-dagger1500"
)


def run(env: str, preset: str, T: int, models: list[str], repeats: int) -> None:
    exp = get_preset(preset).for_env(env)
    if not exp.chain:
        raise ValueError(f"Preset {preset} does not train on chains (chain = 0).")
    episode = collect_episodes(env, exp.env_config(env), 1, seed=0)[0]
    hidden = envs.hidden_parameters(env) if exp.hidden_weight else ()
    E, L = 3, exp.chain
    S = exp.env_protocol(env).batch_size // L
    print(
        f"{env}, preset {preset}, T = {T}: {E} members x {S} chains of {L} windows; "
        f"{jax.device_count()} {jax.devices()[0].platform} device(s)"
    )
    rng = np.random.default_rng(0)
    for model in models:
        pc = policy_config(exp, model, episode, envs.action_spec(env), hidden)
        N, n, m = pc.samples_per_step, pc.sensor_dim, pc.action.continuous
        K = (T - 1) * N + 1
        H, W, C = pc.image_shape
        p = pc.encoder.pool

        def draw(*shape):
            return jnp.asarray(rng.normal(size=shape), jnp.float32)

        image = jnp.asarray(
            rng.uniform(0, 255, size=(E, S, L, H // p, W // p, C)), jnp.float32
        )
        tau = jnp.broadcast_to(jnp.linspace(0.0, T - 1.0, K), (E, S, L, K))
        batch = (
            image,
            tau,
            draw(E, S, L, K, n),
            draw(E, S, L, T, m + pc.action.binary),
            jnp.ones((E, S, L), bool),
            jnp.zeros((E, S, pc.memory), jnp.float32),
            draw(E, S, L, len(hidden)) if hidden else None,
        )
        norm = Normaliser.identity(C, n, pc.action)
        ens = make_ensemble(pc, norm, E, 0)
        opt = eqx.filter_vmap(_optimiser.init)(eqx.filter(ens, eqx.is_array))
        lr = jnp.full(E, 1e-4, jnp.float32)
        loss = jax.tree_util.Partial(chain_loss, hidden_weight=exp.hidden_weight)

        def step(ens=ens, opt=opt, batch=batch, loss=loss, lr=lr):
            return _train_step(ens, opt, lr, 1e-4, *batch, loss=loss)

        ms = median_ms(step, repeats=repeats)
        print(f"  {model:8s} step {ms:8.1f} ms median of {repeats} ({1e3 / ms:.2f}/s)")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--env", default="vbic")
    ap.add_argument("--preset", default=DEFAULT)
    ap.add_argument("--T", type=int, default=4)
    ap.add_argument("--models", default="infuser,sb,masb,ndp")
    ap.add_argument("--repeats", type=int, default=5)
    a = ap.parse_args()
    run(a.env, a.preset, a.T, a.models.split(","), a.repeats)


if __name__ == "__main__":
    main()
