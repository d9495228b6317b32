"""Delayed-BC: late images through the online controller, the windows and loss
that train for them."""

import functools

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from infuser.core.loss import window_loss_embedded
from infuser.core.policies import embed
from infuser.sim import envs
from infuser.sim.delayed import delayed_rollouts
from infuser.sim.evaluate import policy_rollouts

from .helpers import oscillator_policy, tiny_policy, window_inputs

SEEDS = [3, 4]


def make_env():
    return envs.make("oscillator", T=3, max_steps=15)


@pytest.mark.parametrize("model", ["infuser", "act"])
def test_no_delay_is_the_lockstep_evaluator(model, getkey):
    """Two runtimes, one policy: with images on time the controller-driven
    protocol acts as the batched evaluator in `continue` mode."""
    policy = oscillator_policy(model, getkey())
    want, _ = policy_rollouts(make_env, policy, SEEDS, drop_mode="continue")
    for setting in ("stamped", "naive"):
        got = delayed_rollouts(make_env, policy, SEEDS, 0.0, setting=setting)
        for g, w in zip(got, want, strict=True):
            assert g.steps == w.steps
            assert g.reward_sum == pytest.approx(w.reward_sum, rel=1e-4, abs=1e-5)


def test_stamps_change_what_a_late_image_does(getkey):
    policy = oscillator_policy("infuser", getkey())
    dt = make_env().config.control_dt
    stamped = delayed_rollouts(make_env, policy, SEEDS, 2 * dt, setting="stamped")
    naive = delayed_rollouts(make_env, policy, SEEDS, 2 * dt, setting="naive")
    on_time = delayed_rollouts(make_env, policy, SEEDS, 0.0)
    for s, n, o in zip(stamped, naive, on_time, strict=True):
        assert s.reward_sum != pytest.approx(n.reward_sum, rel=1e-6)
        assert s.reward_sum != pytest.approx(o.reward_sum, rel=1e-6)


@pytest.mark.slow  # worker processes, and the policy compiled twice
def test_delayed_episodes_in_workers_are_this_process_episodes(getkey):
    policy = oscillator_policy("infuser", getkey())
    make = functools.partial(envs.make, "oscillator", T=3, max_steps=15)
    dt = make().config.control_dt
    here = delayed_rollouts(make, policy, SEEDS, 2 * dt, workers=0)
    assert delayed_rollouts(make, policy, SEEDS, 2 * dt, workers=2) == here


def test_delayed_rollouts_refuse_bad_arguments(getkey):
    policy = oscillator_policy("sb", getkey())
    with pytest.raises(ValueError, match="setting must be one of"):
        delayed_rollouts(make_env, policy, SEEDS, 0.0, setting="late")
    with pytest.raises(ValueError, match="delay must be a finite"):
        delayed_rollouts(make_env, policy, SEEDS, -0.02)


@pytest.mark.parametrize("model", ["infuser", "act"])
def test_actions_before_the_image_arrives_are_not_scored(model, getkey):
    """A delayed window's first d actions are NaN (no target): the loss stays
    finite, moves with the scored actions, and with the samples before the
    image arrives too, which the interval catches up over."""
    policy = tiny_policy(model, getkey())
    T, d = 2, 2
    image, tau, x = window_inputs(policy.config, T + d, getkey())
    z_s = embed(policy, image)
    rows = T + d + policy.config.actions_ahead
    u = np.array(jax.random.normal(getkey(), (rows, 3)))
    u[:, 2] = u[:, 2] > 0
    u[:d] = np.nan

    def loss(u, x):
        return float(window_loss_embedded(policy, z_s, tau, x, jnp.asarray(u)))

    base = loss(u, x)
    assert np.isfinite(base)
    other = u.copy()
    other[d:, 0] += 1.0
    assert loss(other, x) != pytest.approx(base)
    moved = x.at[1].add(1.0)  # a sample before the image arrives
    assert loss(u, moved) != pytest.approx(base)
