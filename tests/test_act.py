"""ACT: its temporal ensemble and plain chunks against ACT's rule written out
directly, causality, the window against the online form, and its chunk loss."""

import dataclasses

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from infuser.core.actions import ActionSpec
from infuser.core.config import ACTConfig
from infuser.core.loss import window_loss_embedded
from infuser.core.policies import (
    ACT,
    embed,
    flow_embedded,
    flow_passing_memory,
    online_memory,
    online_restart,
    online_start,
    online_step,
)

from .helpers import tiny_config, tiny_policy, window_inputs

SMALL = ACTConfig(chunk=5, width=16, heads=2, feedforward=16, latent=4)


def act_policy(key, **act):
    return tiny_policy("act", key, act=dataclasses.replace(SMALL, **act))


def ensembled_reference(chunks: np.ndarray, m: float) -> np.ndarray:
    """ACT's temporal ensemble as its paper states it: at step t, every chunk
    taken at q <= t with t - q < k gives its action for t; they are averaged with
    weights exp(-m i), i = 0 for the oldest."""
    steps, k, _ = chunks.shape
    out = []
    for t in range(steps):
        qs = [q for q in range(t + 1) if t - q < k]  # oldest first
        w = np.exp(-m * np.arange(len(qs)))
        acts = np.stack([chunks[q, t - q] for q in qs])
        out.append((w[:, None] * acts).sum(0) / w.sum())
    return np.stack(out)


@settings(deadline=None, max_examples=20)
@given(
    steps=st.integers(1, 12),
    k=st.integers(1, 6),
    m=st.sampled_from([0.0, 0.01, 0.5, 2.0]),
    seed=st.integers(0, 2**16),
)
def test_temporal_ensemble_is_acts_rule(steps, k, m, seed):
    policy = ACT(
        tiny_config("act", act=dataclasses.replace(SMALL, chunk=k, ensemble=m)),
        tiny_policy("sb", jax.random.key(0)).norm,
        key=jax.random.key(1),
    )
    chunks = np.random.default_rng(seed).normal(size=(steps, k, 4)).astype(np.float32)
    buf = policy._unpack(None, jnp.float32)
    got = []
    for t in range(steps):
        buf, u = policy._take(buf, jnp.asarray(chunks[t]))
        got.append(u)
    np.testing.assert_allclose(
        np.stack(got), ensembled_reference(chunks, m), rtol=1e-5, atol=1e-6
    )


def test_plain_chunks_run_whole():
    k = 3
    policy = ACT(
        tiny_config("act", act=dataclasses.replace(SMALL, chunk=k, ensemble=None)),
        tiny_policy("sb", jax.random.key(0)).norm,
        key=jax.random.key(1),
    )
    chunks = np.random.default_rng(0).normal(size=(8, k, 4)).astype(np.float32)
    buf = policy._unpack(None, jnp.float32)
    got = []
    for t in range(8):
        buf, u = policy._take(buf, jnp.asarray(chunks[t]))
        got.append(np.asarray(u))
    want = [chunks[(t // k) * k, t % k] for t in range(8)]
    np.testing.assert_allclose(np.stack(got), np.stack(want), rtol=1e-6)


def test_causality(getkey):
    policy = act_policy(getkey())
    T, N = 4, policy.config.samples_per_step
    image, tau, x = window_inputs(policy.config, T, getkey())
    z_s = embed(policy, image)
    base, _ = flow_embedded(policy, z_s, tau, x)
    for j in range(T):
        later = x.at[j * N + 1 :].add(3.0)
        moved, _ = flow_embedded(policy, z_s, tau, later)
        np.testing.assert_array_equal(moved[: j + 1], base[: j + 1])
        if j:  # the last control step's samples do reach the action
            earlier = x.at[j * N - 1].add(1.0)
            moved, _ = flow_embedded(policy, z_s, tau, earlier)
            assert not np.allclose(moved[j], base[j], atol=1e-6)


@pytest.mark.parametrize("ensemble", [0.01, None])
def test_window_and_online_agree_across_images(ensemble, getkey):
    """Two windows in a row, the second starting from what the first passes on,
    against the online form stepped through both images."""
    policy = act_policy(getkey(), ensemble=ensemble)
    T, N = 3, policy.config.samples_per_step
    image, tau, x = window_inputs(policy.config, T, getkey(), jitter=0.3)
    image2, _, x2 = window_inputs(policy.config, T, getkey())
    outs1, _, passed = flow_passing_memory(policy, embed(policy, image), tau, x)
    outs2, _ = flow_embedded(policy, embed(policy, image2), tau, x2, memory=passed)

    carry, u = online_start(policy, image, x[0])
    online = [u]
    for j in range(T - 1):
        sl = slice(j * N + 1, (j + 1) * N + 1)
        carry, u = online_step(policy, carry, tau[sl], x[sl])
        online.append(u)
    carry, u = online_restart(
        policy, embed(policy, image2), x2[0], online_memory(policy, carry)
    )
    online.append(u)
    for j in range(T - 1):
        sl = slice(j * N + 1, (j + 1) * N + 1)
        carry, u = online_step(policy, carry, tau[sl], x2[sl])
        online.append(u)
    np.testing.assert_allclose(
        np.stack(online), np.concatenate([outs1, outs2]), rtol=1e-5, atol=1e-6
    )
    # The chunks taken before the second image still count after it.
    fresh, _ = flow_embedded(policy, embed(policy, image2), tau, x2)
    assert not np.allclose(fresh[0], outs2[0], atol=1e-6)


def test_chunk_loss_against_its_definition(getkey):
    """With z at the posterior mean (no key) and no KL weight, the loss is the
    mean over queries of the mean over the chunk's real actions of L1 plus the
    gripper's cross-entropy, NaN actions (past the episode's end) left out."""
    policy = act_policy(getkey(), kl_weight=0.0)
    cfg = policy.config
    T, N, k = 3, cfg.samples_per_step, cfg.act.chunk
    image, tau, x = window_inputs(cfg, T, getkey())
    z_s = embed(policy, image)
    rng = np.random.default_rng(0)
    u = np.concatenate(
        [rng.normal(size=(T + k - 1, 2)), rng.integers(0, 2, (T + k - 1, 1))], axis=1
    ).astype(np.float32)
    u[T + 1 :] = np.nan  # the episode ends two steps after the window
    loss = window_loss_embedded(policy, z_s, tau, x, jnp.asarray(u))

    xn = np.asarray(policy.norm.x(x))
    per_query = []
    for j in range(T):
        target = np.asarray(policy.norm.u(jnp.asarray(np.nan_to_num(u[j : j + k]))))
        real = np.isfinite(u[j : j + k]).all(1)
        idx = np.arange(j * N - N, j * N + 1)
        valid = idx >= 0
        idx = np.maximum(idx, 0)
        mu, _ = policy.posterior(
            jnp.asarray(xn[j * N]), jnp.asarray(target), jnp.asarray(real)
        )
        now = tau[j * N]
        raw = np.asarray(
            policy.chunk(
                z_s,
                now,
                jnp.asarray(xn[idx]),
                tau[idx] - now,
                jnp.asarray(valid),
                mu,
            )
        )
        l1 = np.abs(raw[:, :2] - target[:, :2]).sum(1)
        logp = np.asarray(jax.nn.log_softmax(jnp.asarray(raw[:, 2:]), axis=-1))
        ce = -((1 - target[:, 2]) * logp[:, 0] + target[:, 2] * logp[:, 1])
        per_query.append(((l1 + ce) * real).sum() / real.sum())
    np.testing.assert_allclose(float(loss), np.mean(per_query), rtol=1e-5)


def test_loss_samples_with_a_key_and_has_finite_gradients(getkey):
    policy = act_policy(getkey())
    cfg = policy.config
    T, k = 2, cfg.act.chunk
    image, tau, x = window_inputs(cfg, T, getkey())
    u = np.zeros((T + k - 1, 3), np.float32)
    u[-2:] = np.nan
    u = jnp.asarray(u)
    z_s = embed(policy, image)

    def loss(p, key):
        return window_loss_embedded(p, z_s, tau, x, u, key=key)

    a = loss(policy, jax.random.key(0))
    b = loss(policy, jax.random.key(1))
    assert np.isfinite(float(a)) and float(a) != float(b)
    grads = eqx.filter_grad(loss)(policy, jax.random.key(0))
    leaves = jax.tree_util.tree_leaves(eqx.filter(grads, eqx.is_array))
    assert all(np.isfinite(np.asarray(g)).all() for g in leaves)


def test_loss_refuses_windows_without_the_actions_ahead(getkey):
    policy = act_policy(getkey())
    image, tau, x = window_inputs(policy.config, 2, getkey())
    with pytest.raises(ValueError, match="the 4 after it"):
        window_loss_embedded(policy, embed(policy, image), tau, x, jnp.zeros((2, 3)))


def test_act_takes_no_memory_field():
    with pytest.raises(ValueError, match="no PolicyConfig.memory"):
        tiny_config("act", memory=4)
    with pytest.raises(ValueError, match="divisible by heads"):
        ACTConfig(width=10, heads=4)


def test_binary_actions_only_config(getkey):
    policy = act_policy(getkey(), ensemble=0.1)
    assert policy.config.action == ActionSpec(continuous=2, binary=1)
    image, tau, x = window_inputs(policy.config, 2, getkey())
    outs, _ = flow_embedded(policy, embed(policy, image), tau, x)
    assert outs.shape == (2, 4)
