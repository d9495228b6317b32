"""The hybrid reset with memory (PolicyConfig.memory): an interval starts from the
new image and what the interval before passed on.

The reference is a chain of batched windows written out by hand: window k runs
`flow` with the memory `passed_memory` gave for window k-1, and window 0 with none.
The online controller and the lockstep evaluator must act exactly like it.
"""

import dataclasses

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import pytest
from hypothesis import given
from hypothesis import strategies as st

from infuser import runs
from infuser.actions import ActionSpec
from infuser.controller import Controller
from infuser.ensemble import make_ensemble, member
from infuser.loss import window_loss_embedded
from infuser.normalise import Normaliser
from infuser.policies import embed, flow, passed_memory
from infuser.streams import Episode, Stream, make_windows
from infuser.train import TrainConfig, _Arrays, ensemble_loss, evaluate_loss, train

from .helpers import tiny_config, tiny_policy

DT = 0.02
MODELS = ("infuser", "sb", "masb", "ndp")


def _episode(cfg, intervals, T, key):
    """Images at every T steps, N samples per step, all distinct."""
    N = cfg.samples_per_step
    k1, k2 = jax.random.split(key)
    images = jax.random.randint(k1, (intervals, *cfg.image_shape), 0, 256)
    steps = intervals * T
    x = np.asarray(jax.random.normal(k2, (steps * N + 1, cfg.sensor_dim)))
    t = np.arange(steps * N + 1) / N  # in control steps
    return np.asarray(images, np.uint8), t, x


def _loud(policy):
    """Random weights large enough that the memory moves the actions well above
    float round-off (at the tiny policies' initial scale it moves SB's ~1e-5)."""
    layers = policy.fusion.net.layers
    return eqx.tree_at(
        lambda p: (
            p.fusion.remember.weight,
            *(la.weight for la in p.fusion.net.layers),
        ),
        policy,
        (policy.fusion.remember.weight * 10.0, *(la.weight * 2.5 for la in layers)),
    )


def _reference(policy, images, t, x, T, chain=True):
    N = policy.config.samples_per_step
    outs, memory = [], None
    for k, image in enumerate(images):
        lo, hi = k * T * N, (k * T + T - 1) * N + 1
        tau = jnp.asarray(t[lo:hi] - k * T, jnp.float32)
        xs = jnp.asarray(x[lo:hi])
        u, _ = flow(policy, jnp.asarray(image), tau, xs, memory=memory)
        outs.append(np.asarray(u))
        if chain:
            z_s = embed(policy, jnp.asarray(image))
            memory = passed_memory(policy, z_s, tau, xs, memory=memory)
    return np.concatenate(outs)


@pytest.mark.parametrize("model", MODELS)
def test_the_controller_chains_memory_like_the_batched_windows(model, getkey):
    policy = _loud(tiny_policy(model, getkey(), memory=3))
    T, intervals = 3, 3
    images, t, x = _episode(policy.config, intervals, T, getkey())
    ref = _reference(policy, images, t, x, T)
    ctrl = Controller(policy, control_dt=DT, image_period=T)
    N = policy.config.samples_per_step
    got = []
    for k in range(intervals * T):
        for i in range(max(0, (k - 1) * N + 1), k * N + 1):
            ctrl.sensor(float(t[i]) * DT, x[i])
        if k % T == 0:
            ctrl.image(k * DT, images[k // T])
        got.append(ctrl.raw_action(k * DT))
    np.testing.assert_allclose(np.stack(got), ref, rtol=1e-5, atol=1e-5)
    # The memory matters: without the chain the actions differ after the first
    # interval, and agree within it.
    alone = _reference(policy, images, t, x, T, chain=False)
    np.testing.assert_allclose(alone[:T], ref[:T], rtol=1e-5, atol=1e-6)
    assert np.abs(alone[T:] - ref[T:]).max() > 1e-3  # 100x the tolerance above


def test_the_loss_reaches_the_memory_only_through_a_predecessor(getkey):
    cfg = tiny_config("infuser", memory=2)
    T, N, B, E = 3, cfg.samples_per_step, 4, 2
    K = (T - 1) * N + 1
    ens = make_ensemble(cfg, Normaliser.identity(3, cfg.sensor_dim, cfg.action), E, 0)
    rng = np.random.default_rng(0)
    image = jnp.asarray(rng.integers(0, 256, (E, B, *cfg.image_shape)), jnp.uint8)
    tau = jnp.broadcast_to(jnp.linspace(0.0, T - 1, K), (E, B, K))
    x = jnp.asarray(rng.normal(size=(E, B, K, cfg.sensor_dim)), jnp.float32)
    u = jnp.asarray(rng.uniform(size=(E, B, T, cfg.action.dim)), jnp.float32)

    def remember_grad(has):
        def loss(m):
            return ensemble_loss(
                m, image, tau, x, u, image, tau, x, has, penalty_weight=0.0
            )[0]

        g = eqx.filter_grad(loss)(ens)
        return np.abs(np.asarray(g.fusion.remember.weight)).sum()

    assert remember_grad(jnp.zeros((E, B), bool)) == 0.0
    assert remember_grad(jnp.ones((E, B), bool)) > 0.0


def _recall_episodes(count, intervals, T, N, seed):
    """Each interval's image is one grey level; every action of an interval is the
    grey level of the image before it (0 in the first): only memory can know it."""
    rng = np.random.default_rng(seed)
    dt = 0.05
    eps = []
    for _ in range(count):
        grey = rng.uniform(-1, 1, intervals)
        steps = intervals * T
        pixels = ((grey + 1) * 127.5).astype(np.uint8)[:, None, None, None]
        sensor_t = np.arange(steps * N + 1) * dt / N
        target = np.concatenate([[0.0], grey[:-1]])
        eps.append(
            Episode(
                images=Stream(
                    np.arange(intervals) * T * dt,
                    np.broadcast_to(pixels, (intervals, 8, 8, 3)).copy(),
                    "image",
                ),
                sensors={"x": Stream(sensor_t, rng.normal(0, 0.1, (len(sensor_t), 2)))},
                actions=Stream(np.arange(steps) * dt, np.repeat(target, T)[:, None]),
                control_dt=dt,
            )
        )
    return eps


def test_training_with_memory_learns_what_only_the_previous_image_showed(tmp_path):
    T, N = 2, 2
    eps = _recall_episodes(24, 8, T, N, seed=0)
    held_out = make_windows(_recall_episodes(6, 8, T, N, seed=1), T)
    tc = TrainConfig(
        T=T,
        batch_size=32,
        # One seed at a rate of 3e-3 was chaotic: a normaliser a millionth off
        # turned its loss from 0.10 into 0.91. Three seeds at 1e-3, judged by
        # their median, test what memory can learn rather than one trajectory.
        seeds=3,
        max_steps=800,
        eval_every=1000,
        min_lr=1e-3,
        constant_lr=True,
        test_fraction=0.0,
    )
    loss = {}
    for memory in (0, 4):
        pc = tiny_config(
            "infuser",
            sensor_dim=2,
            samples_per_step=N,
            action=ActionSpec(1),
            memory=memory,
        )
        models = train(tmp_path / f"m{memory}", pc, tc, eps, progress=False)
        loss[memory] = float(np.median(np.asarray(evaluate_loss(models, held_out))))
    # Without memory the best is the grey level's variance (1/3, times the
    # 7/8 of windows that have a predecessor).
    assert loss[0] > 0.2, loss
    assert loss[4] < 0.3 * loss[0], loss


def test_the_chained_held_out_loss_is_each_episode_chain_written_out():
    cfg = tiny_config("infuser", sensor_dim=2, samples_per_step=2, memory=3)
    T = 2
    eps = _recall_episodes(3, 5, T, 2, seed=4)
    windows = make_windows(eps, T)
    ens = _loud_ensemble(cfg, windows)
    got = evaluate_loss(ens, windows, chunk=2, chained=True)
    passed, loss_of = (
        eqx.filter_jit(passed_memory),
        eqx.filter_jit(window_loss_embedded),
    )
    want = []
    for i in range(2):
        policy, memory, losses = member(ens, i), {}, []
        for w in range(len(windows)):  # each window after its predecessor
            p = int(windows.prev[w])
            m = jnp.zeros(cfg.memory)
            if p >= 0:
                m = passed(
                    policy,
                    embed(policy, jnp.asarray(windows.image[p])),
                    jnp.asarray(windows.tau[p]),
                    jnp.asarray(windows.x[p]),
                    memory=memory[p],
                )
            memory[w] = m
            losses.append(
                loss_of(
                    policy,
                    embed(policy, jnp.asarray(windows.image[w])),
                    jnp.asarray(windows.tau[w]),
                    jnp.asarray(windows.x[w]),
                    jnp.asarray(windows.u[w]),
                    memory=m,
                )
            )
        want.append(np.mean(losses))
    np.testing.assert_allclose(got, want, rtol=1e-5)
    # One interval deep from zero memory is another figure: the chain matters.
    one_deep = evaluate_loss(ens, windows, chunk=2)
    assert np.abs(one_deep - got).max() > 1e-3 * np.abs(got).max()


def _loud_ensemble(cfg, windows):
    return _loud(make_ensemble(cfg, Normaliser.fit(windows, cfg.action), 2, 0))


def test_stored_memory_converges_to_the_chain_when_the_weights_stand_still(
    tmp_path,
):
    # At a rate of 1e-12 the weights do not move; each epoch draws every window
    # once, after which what it received is its predecessor's memory from what
    # the predecessor last received. So after an episode's length in epochs the
    # stored memory must be the chain written out, window by window.
    T, N, intervals = 2, 2, 4
    eps = _recall_episodes(6, intervals, T, N, seed=2)
    pc = tiny_config("infuser", sensor_dim=2, samples_per_step=N, memory=3)
    pc = dataclasses.replace(pc, action=ActionSpec(1))
    windows = make_windows(eps, T)
    tc = TrainConfig(
        T=T,
        batch_size=6,
        seeds=2,
        max_steps=4 * (intervals + 1),  # steps per epoch: 24 windows / 6
        eval_every=1000,
        checkpoint_every=1000,
        min_lr=1e-12,
        constant_lr=True,
        test_fraction=0.0,
        stored_memory=True,
    )
    models = train(tmp_path, pc, tc, eps, progress=False)
    with np.load(tmp_path / runs.RECEIVED) as z:
        stored = z["received"]
    passed = eqx.filter_jit(passed_memory)
    for i in range(2):
        policy, want = member(models, i), np.zeros((len(windows), pc.memory))
        for w in range(len(windows)):
            p = int(windows.prev[w])
            if p >= 0:
                want[w] = passed(
                    policy,
                    embed(policy, jnp.asarray(windows.image[p])),
                    jnp.asarray(windows.tau[p]),
                    jnp.asarray(windows.x[p]),
                    memory=jnp.asarray(want[p], jnp.float32),
                )
        assert np.abs(want).max() > 1e-3
        np.testing.assert_allclose(stored[i], want, rtol=1e-4, atol=1e-6)


@given(st.lists(st.integers(1, 6), min_size=1, max_size=5), st.randoms())
def test_each_windows_depth_is_its_place_in_its_episode(lengths, rnd):
    # Episodes of these lengths, their windows stored in a random order.
    places = [k for n in lengths for k in range(n)]
    order = list(range(len(places)))
    rnd.shuffle(order)
    slot = {w: i for i, w in enumerate(order)}  # window w is stored at slot[w]
    prev = np.full(len(places), -1)
    for w, k in enumerate(places):
        if k:
            prev[slot[w]] = slot[w - 1]
    zeros = np.zeros(len(places))
    depth = _Arrays(zeros, zeros, zeros, zeros, prev).depth()
    np.testing.assert_array_equal(depth[[slot[w] for w in range(len(places))]], places)
