"""Does the reference compute the same function? Our weights loaded into it, both
run on the same inputs, largest differences printed.

    python -m benchmarks.reference.check
"""

from __future__ import annotations

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import torch

from infuser import ActionSpec, make_policy, policy_preset
from infuser.core.loss import batch_loss
from infuser.core.normalise import Normaliser
from infuser.core.policies import flow, online_start, online_step

from .torch_policies import Online, from_infuser, window_loss, window_outputs

# Relative to the largest output: float32 through a ResNet and 20-80 solver stages.
TOLERANCE = 1e-4


def _policy(model: str, key: int, solver: str = "rk38"):
    cfg = policy_preset(
        "cpu",
        model=model,
        image_shape=(16, 16, 3),
        sensor_dim=4,
        samples_per_step=10,
        action=ActionSpec(2),
        solver=solver,
    )
    policy = make_policy(cfg, key=jax.random.key(key))
    rng = np.random.default_rng(key)
    norm = Normaliser(
        image_mean=jnp.asarray(rng.uniform(0.3, 0.6, 3), jnp.float32),
        image_std=jnp.asarray(rng.uniform(0.2, 0.4, 3), jnp.float32),
        x_mean=jnp.asarray(rng.normal(0, 1, 4), jnp.float32),
        x_std=jnp.asarray(rng.uniform(0.5, 2, 4), jnp.float32),
        u_mean=jnp.asarray(rng.normal(0, 1, 2), jnp.float32),
        u_std=jnp.asarray(rng.uniform(0.5, 2, 2), jnp.float32),
    )
    # Outputs of order one (fresh decoders give ~0.05), so the check has something
    # to resolve; the CDE field's weights too, so the latent moves along the path.
    policy = eqx.tree_at(lambda p: p.norm, policy, norm)
    last = policy.decode.layers[-1]
    policy = eqx.tree_at(lambda p: p.decode.layers[-1].weight, policy, last.weight * 20)
    if model == "infuser":
        w = policy.field.layers[0].weight
        policy = eqx.tree_at(lambda p: p.field.layers[0].weight, policy, w * 2)
    return policy


def compare(
    model: str, T: int = 3, B: int = 4, solver: str = "rk38"
) -> dict[str, float]:
    ref = from_infuser(_policy(model, 0))
    policy = _policy(model, 0, solver)
    rng = np.random.default_rng(1)
    N = 10
    K = (T - 1) * N + 1
    image = rng.integers(0, 256, (B, 16, 16, 3)).astype(np.uint8)
    # Uneven sample spacing, so the spline is tested off a uniform grid.
    gaps = rng.uniform(0.5, 1.5, K - 1)
    gaps = gaps.reshape(T - 1, N) / gaps.reshape(T - 1, N).sum(1, keepdims=True)
    tau = np.concatenate([[0.0], np.cumsum(gaps.reshape(-1))]).astype(np.float32)
    x = rng.normal(0, 1, (B, K, 4)).astype(np.float32)
    u = rng.normal(0, 1, (B, T, 2)).astype(np.float32)

    ours = jax.vmap(lambda i, xx: flow(policy, i, jnp.asarray(tau), xx)[0])(
        jnp.asarray(image), jnp.asarray(x)
    )
    theirs = window_outputs(
        ref, torch.tensor(image), torch.tensor(tau), torch.tensor(x), N
    )
    taus = jnp.broadcast_to(jnp.asarray(tau), (B, K))
    loss_ours = float(
        batch_loss(
            policy,
            jnp.asarray(image),
            taus,
            jnp.asarray(x),
            jnp.asarray(u),
            penalty_weight=0.0,
        )
    )
    with torch.no_grad():
        loss_theirs = float(
            window_loss(
                ref,
                torch.tensor(image),
                torch.tensor(tau),
                torch.tensor(x),
                torch.tensor(u),
                N,
            )
        )

    carry, o0 = online_start(policy, jnp.asarray(image[0]), jnp.asarray(x[0, 0]))
    online = Online(ref)
    r0 = online.start(torch.tensor(image[0]), torch.tensor(x[0, 0]))
    diffs = [float(np.max(np.abs(np.asarray(o0) - r0.numpy())))]
    for k in range(T - 1):
        seg = slice(k * N + 1, (k + 1) * N + 1)
        carry, o = online_step(
            policy, carry, jnp.asarray(tau[seg]), jnp.asarray(x[0, seg])
        )
        r = online.step(torch.tensor(tau[seg]), torch.tensor(x[0, seg]))
        diffs.append(float(np.max(np.abs(np.asarray(o) - r.numpy()))))
    return {
        "outputs": float(np.max(np.abs(np.asarray(ours) - theirs.detach().numpy()))),
        "loss_rel": abs(loss_ours - loss_theirs) / abs(loss_ours),
        "online": max(diffs),
        "scale": float(np.max(np.abs(np.asarray(ours)))),
    }


def main() -> None:
    print(f"reference check: our weights in the torch models, tolerance {TOLERANCE}")
    for model in ("infuser", "sb", "ndp"):
        r = compare(model)
        rel = max(r["outputs"], r["online"]) / r["scale"]
        ok = max(rel, r["loss_rel"]) <= TOLERANCE
        print(
            f"{model:8s} max |du| window {r['outputs']:.1e}  online {r['online']:.1e}  "
            f"loss rel {r['loss_rel']:.1e}  (|u| up to {r['scale']:.2f})  "
            f"{'same' if ok else 'DIFFERENT'}"
        )
        if not ok:
            raise SystemExit(f"the {model} reference does not match")


if __name__ == "__main__":
    main()
