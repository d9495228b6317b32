"""The perception ceiling run closed loop: its inputs read from the simulator's
privileged state at each image, the environments stepped in lockstep."""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np

from infuser.core.actions import ActionSpec
from infuser.lab.diagnose import Ceiling, RecurrentCeiling, features, shown_keys
from infuser.sim import envs


@eqx.filter_jit
def _forward(net: Ceiling, h: jax.Array, f: jax.Array) -> tuple[jax.Array, jax.Array]:
    if isinstance(net, RecurrentCeiling):
        return jax.vmap(net.step)(h, f)
    return h, jax.vmap(net)(f)


def _act(
    net: Ceiling, h: jax.Array, f: np.ndarray, spec: ActionSpec
) -> tuple[jax.Array, np.ndarray]:
    """The next memory [B, H] and stored-form actions (binary dims as 0/1) for a
    batch of inputs."""
    h, raw = _forward(net, h, jnp.asarray(f))
    return h, net.norm.action(raw, spec)


def rollouts(
    net: Ceiling,
    env: str,
    env_config: dict[str, Any],
    seeds: Sequence[int],
    *,
    previous: bool = False,
) -> tuple[np.ndarray, np.ndarray]:
    """r_max and r_sum of closed-loop rollouts, the environments in lockstep;
    `previous` as the net was trained (`dataset_arrays`)."""
    keys = shown_keys(env)
    cfg = dict(env_config)
    if "render" in cfg:
        cfg["render"] = False  # the MLP never looks at the image
    es = [envs.make(env, **cfg) for _ in seeds]
    spec = es[0].action_spec
    first = [e.reset(seed=int(s)) for e, s in zip(es, seeds, strict=True)]
    obs = [o for o, _ in first]
    shown = [[np.asarray(i["privileged"][k]) for k in keys] for _, i in first]
    before = [list(sh) for sh in shown]
    has_before = np.zeros(len(es), bool)
    since = np.zeros(len(es))
    alive = np.ones(len(es), bool)
    rewards: list[list[float]] = [[] for _ in es]
    H = net.cell.hidden_size if isinstance(net, RecurrentCeiling) else 0
    h = jnp.zeros((len(es), H))
    while alive.any():
        # Every environment's inputs, finished ones too, so the batch keeps one
        # shape and the network compiles once.
        f = features(
            [np.stack([sh[j] for sh in shown]) for j in range(len(keys))],
            np.stack([o["x"] for o in obs]),
            since,
            [np.stack([sh[j] for sh in before]) for j in range(len(keys))]
            if previous
            else None,
            has_before,
        )
        h, acts = _act(net, h, f, spec)
        acts = spec.for_env(acts)
        for b in np.flatnonzero(alive):
            a = acts[b]
            obs[b], r, term, trunc, info = es[b].step(a)
            rewards[b].append(float(r))
            since[b] += 1
            if obs[b]["image_new"]:
                before[b], has_before[b] = shown[b], True
                shown[b] = [np.asarray(info["privileged"][k]) for k in keys]
                since[b] = 0
            if term or trunc:
                alive[b] = False
    for e in es:
        e.close()
    r_max = np.array([max(r) for r in rewards])
    r_sum = np.array([sum(r) for r in rewards])
    return r_max, r_sum
