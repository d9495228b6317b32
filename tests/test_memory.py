"""The hybrid reset with memory (PolicyConfig.memory): an interval starts from the
new image and what the interval before passed on.

The reference is a chain of batched windows written out by hand: window k runs
`flow` with the memory `passed_memory` gave for window k-1, and window 0 with none.
The online controller and the lockstep evaluator must act exactly like it.
"""

import dataclasses
import functools

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import pytest
from hypothesis import given
from hypothesis import strategies as st

from infuser.core.actions import ActionSpec
from infuser.core.loss import window_loss_embedded
from infuser.core.normalise import Normaliser
from infuser.core.policies import embed, flow, passed_memory
from infuser.core.streams import Episode, Stream, make_windows
from infuser.deploy.controller import Controller
from infuser.learn import runs
from infuser.learn.arrays import _Arrays
from infuser.learn.chain import chain_loss
from infuser.learn.checkpoint import CheckpointError
from infuser.learn.config import TrainConfig
from infuser.learn.ensemble import make_ensemble, member
from infuser.learn.heldout import evaluate_loss
from infuser.learn.loop import train
from infuser.learn.step import ensemble_loss

from .helpers import tiny_config, tiny_policy

# The slow tier (make test-slow): minutes of training or real processes.
pytestmark = pytest.mark.slow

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
    # The map's weight, or the GRU cell's from its input (the final latent).
    field = "weight_ih" if policy.config.memory_cell == "gru" else "weight"
    return eqx.tree_at(
        lambda p: (
            getattr(p.fusion.remember, field),
            *(la.weight for la in p.fusion.net.layers),
        ),
        policy,
        (
            getattr(policy.fusion.remember, field) * 10.0,
            *(la.weight * 2.5 for la in layers),
        ),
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


@pytest.mark.parametrize(
    "model, cell", [(m, "map") for m in MODELS] + [("infuser", "gru")]
)
def test_the_controller_chains_memory_like_the_batched_windows(model, cell, getkey):
    policy = _loud(tiny_policy(model, getkey(), memory=3, memory_cell=cell))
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


@pytest.mark.parametrize("model", MODELS)
def test_a_gru_memory_with_its_update_gate_shut_passes_its_memory_on(model, getkey):
    # A GRU's new state is h + (1 - z) * (candidate - h): with the update gate z
    # at 1 the memory an interval started with is what it passes on, whatever it
    # saw, so a memory can hold an episode's first reading to its end.
    policy = tiny_policy(model, getkey(), memory=3, memory_cell="gru")
    cell = policy.fusion.remember
    shut = cell.bias.at[cell.hidden_size : 2 * cell.hidden_size].set(40.0)
    policy = eqx.tree_at(lambda p: p.fusion.remember.bias, policy, shut)
    T = 3
    images, t, x = _episode(policy.config, 1, T, getkey())
    N = policy.config.samples_per_step
    tau, xs = (
        jnp.asarray(t[: (T - 1) * N + 1], jnp.float32),
        jnp.asarray(x[: (T - 1) * N + 1]),
    )
    z_s = embed(policy, jnp.asarray(images[0]))
    m = jnp.asarray([0.5, -0.25, 0.75])
    np.testing.assert_allclose(
        passed_memory(policy, z_s, tau, xs, memory=m), m, atol=1e-6
    )
    # The gate open, the latent moves it.
    opened = eqx.tree_at(lambda p: p.fusion.remember.bias, policy, shut.at[:].set(0.0))
    moved = passed_memory(opened, z_s, tau, xs, memory=m)
    assert np.abs(np.asarray(moved) - np.asarray(m)).max() > 1e-2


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


def _recall_policy(memory):
    """A tiny InFuser for the recall episodes (2 sensors, 2 samples a step)."""
    return tiny_config(
        "infuser", sensor_dim=2, samples_per_step=2, action=ActionSpec(1), memory=memory
    )


def _stored(T, **fields):
    """Training with stored memory at a constant rate, nothing held out."""
    base = dict(
        T=T,
        eval_every=1000,
        checkpoint_every=1000,
        constant_lr=True,
        test_fraction=0.0,
        stored_memory=True,
    )
    return TrainConfig(**{**base, **fields})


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


@pytest.mark.parametrize("chain", [0, 3])
def test_stored_memory_converges_to_the_chain_when_the_weights_stand_still(
    chain, tmp_path
):
    # At a rate of 1e-12 the weights do not move. Each window's stored memory is
    # then its predecessor's memory from what the predecessor last received, so
    # once every window has been drawn after its predecessor was (an episode's
    # length in epochs of single windows; chains start at random windows, so
    # more) the stored memory must be the chain written out, window by window.
    T, N, intervals = 2, 2, 4
    eps = _recall_episodes(6, intervals, T, N, seed=2)
    pc = _recall_policy(3)
    windows = make_windows(eps, T)
    epochs = intervals + 1 if chain == 0 else 4 * intervals
    # Steps per epoch: 24 windows / 6.
    tc = _stored(
        T, batch_size=6, seeds=2, max_steps=4 * epochs, min_lr=1e-12, chain=chain
    )
    models = train(tmp_path, pc, tc, eps, progress=False)
    with np.load(tmp_path / runs.RECEIVED) as z:
        stored = z["received"]
    for i in range(2):
        want = _chain_written_out(member(models, i), windows, pc.memory)
        assert np.abs(want).max() > 1e-3
        np.testing.assert_allclose(stored[i], want, rtol=1e-4, atol=1e-6)


def _chain_written_out(policy, windows, width):
    """The memory each window receives when its episode's chain runs window by
    window from zero memory."""
    passed = eqx.filter_jit(passed_memory)
    want = np.zeros((len(windows), width))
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
    return want


def test_a_run_resumed_without_its_stored_memory_refills_it_from_its_weights(
    tmp_path,
):
    # The stored memory stays behind when a run moves machines. With the weights
    # standing still (a rate of 1e-12) the refill is exact at once: one step after
    # the resume every window holds the chain written out, where zero memory would
    # leave most windows, those that step did not draw, at zero.
    T, N, intervals = 2, 2, 4
    eps = _recall_episodes(6, intervals, T, N, seed=2)
    pc = _recall_policy(3)
    windows = make_windows(eps, T)
    fields = dict(batch_size=6, seeds=2, min_lr=1e-12, chain=3)
    train(tmp_path, pc, _stored(T, max_steps=2, **fields), eps, progress=False)
    resumed = functools.partial(
        train, tmp_path, pc, _stored(T, max_steps=3, **fields), eps, resume=True
    )
    # A torn one is refused by name, not refilled over.
    saved = tmp_path / runs.RECEIVED
    saved.write_bytes(saved.read_bytes()[:-20])
    with pytest.raises(CheckpointError, match="received.npz: stored memory unread"):
        resumed(progress=False)
    saved.unlink()
    models = resumed(progress=False)
    with np.load(tmp_path / runs.RECEIVED) as z:
        assert int(z["step"]) == 3
        stored = z["received"]
    for i in range(2):
        want = _chain_written_out(member(models, i), windows, pc.memory)
        assert np.abs(want).max() > 1e-3
        np.testing.assert_allclose(stored[i], want, rtol=1e-4, atol=1e-6)


def test_a_chains_loss_and_gradient_are_the_chain_written_out():
    cfg = _recall_policy(3)
    T, L = 2, 3
    eps = _recall_episodes(3, 5, T, 2, seed=5)
    windows = make_windows(eps, T)
    ens = _loud_ensemble(cfg, windows)
    arrays = _Arrays.of(windows, ens.encoder.pool, memory=True)
    # 5 windows to an episode: chains from an episode's start, from its middle,
    # cut short by its end, and two that overlap; the same for both members,
    # which differ in their weights and in what each window received.
    starts = np.array([[0, 6, 13, 2, 3]] * 2)
    rng = np.random.default_rng(0)
    received = rng.normal(size=(2, len(windows), cfg.memory)).astype(np.float32)
    batch, at = arrays.chains(starts, L, received)
    batch = tuple(jnp.asarray(a) for a in batch)

    def ours(models):
        return chain_loss(models, *batch, penalty_weight=0.0, pooled=True)

    (_, (losses, got)), grads = eqx.filter_value_and_grad(
        lambda m: (lambda t, ls, g: (t, (ls, g)))(*ours(m)), has_aux=True
    )(ens)

    @eqx.filter_jit
    @functools.partial(eqx.filter_value_and_grad, has_aux=True)
    def written_out(policy, got):
        """Each chain by hand: windows follow one another within an episode."""
        scores, memory = [], {}
        for c, s in enumerate(starts[0]):
            first = int(windows.prev[s]) < 0
            m = jnp.zeros(cfg.memory) if first else got[s]
            w = int(s)
            for _ in range(L):
                z = embed(policy, jnp.asarray(windows.image[w]))
                args = (jnp.asarray(windows.tau[w]), jnp.asarray(windows.x[w]))
                scores.append(
                    window_loss_embedded(
                        policy, z, *args, jnp.asarray(windows.u[w]), memory=m
                    )
                )
                m = passed_memory(policy, z, *args, memory=m)
                w += 1
                if w == len(windows) or int(windows.prev[w]) != w - 1:
                    break
                memory[c, w] = m
        return jnp.mean(jnp.stack(scores)), memory

    for i in range(2):
        (want, memory), want_grads = written_out(member(ens, i), received[i])
        np.testing.assert_allclose(losses[i], want, rtol=1e-5)
        for a, b in zip(
            jax.tree_util.tree_leaves(member(grads, i)),
            jax.tree_util.tree_leaves(want_grads),
            strict=True,
        ):
            np.testing.assert_allclose(a, b, rtol=2e-4, atol=1e-6)
        # What each chain computed for each window it reached, and the one after
        # (chains may overlap: each has its own figure).
        for (c, j), w in np.ndenumerate(at[i]):
            if w >= 0:
                np.testing.assert_allclose(got[i, c, j], memory[c, w], rtol=1e-5)
        reached = {(c, int(w)) for (c, _), w in np.ndenumerate(at[i]) if w >= 0}
        assert reached == set(memory)


def _with_hidden(eps, seed):
    """The episodes with a privileged "h" of two numbers drawn per episode (K + 1
    rows of it), which nothing they show reveals."""
    rng = np.random.default_rng(seed)
    return [
        dataclasses.replace(
            ep,
            privileged={"h": np.tile(rng.normal(size=2), (ep.num_steps + 1, 1))},
        )
        for ep in eps
    ]


def test_the_hidden_heads_error_on_each_memory_a_chain_passes_on_joins_the_loss():
    cfg = dataclasses.replace(_recall_policy(3), hidden=2)
    T, L, weight = 2, 3, 0.3
    eps = _with_hidden(_recall_episodes(3, 5, T, 2, seed=5), seed=6)
    windows = make_windows(eps, T, hidden=("h",))
    ens = _loud_ensemble(cfg, windows)
    scale = (np.array([0.5, -1.0]), np.array([2.0, 0.5]))
    arrays = _Arrays.of(windows, ens.encoder.pool, memory=True, hidden=scale)
    starts = np.array([[0, 6, 13, 2]] * 2)
    rng = np.random.default_rng(0)
    received = rng.normal(size=(2, len(windows), cfg.memory)).astype(np.float32)
    batch, _ = arrays.chains(starts, L, received)
    batch = tuple(jnp.asarray(a) for a in batch)
    total, losses, _ = chain_loss(
        ens, *batch, penalty_weight=0.0, pooled=True, hidden_weight=weight
    )
    plain, plain_losses, _ = chain_loss(
        ens, *batch[:-1], penalty_weight=0.0, pooled=True
    )
    # The losses reported stay the BC losses.
    np.testing.assert_allclose(losses, plain_losses, rtol=1e-6)
    passed = eqx.filter_jit(passed_memory)
    extra = 0.0
    for i in range(2):
        policy, errors = member(ens, i), []
        for s in starts[0]:
            w = int(s)
            m = jnp.zeros(cfg.memory)
            if windows.prev[w] >= 0:
                m = jnp.asarray(received[i, w])
            for _ in range(L):
                z = embed(policy, jnp.asarray(windows.image[w]))
                tau, x = jnp.asarray(windows.tau[w]), jnp.asarray(windows.x[w])
                m = passed(policy, z, tau, x, memory=m)
                target = (windows.hidden[w] - scale[0]) / scale[1]
                read = policy.fusion.reader(m)
                errors.append(float(jnp.sum((read - target) ** 2)))
                w += 1
                if w == len(windows) or int(windows.prev[w]) != w - 1:
                    break
        extra += weight * np.mean(errors)
    assert extra > 1e-2
    np.testing.assert_allclose(float(total) - float(plain), extra, rtol=1e-4)


def _shown_once(count, intervals, T, N, seed):
    """Episodes whose first image alone shows a hidden "h" (its first number, as
    a grey level) and whose actions are all zero: nothing but a head on "h" asks
    a memory to keep it."""
    out = []
    for ep in _with_hidden(_first_image_episodes(count, intervals, T, N, seed), seed):
        pixels = ep.images.values.copy()
        pixels[0] = np.uint8(np.clip(ep.privileged["h"][0, 0] / 3 + 1, 0, 2) * 127)
        zero = np.zeros_like(ep.actions.values)
        images = Stream(ep.images.t, pixels, "image")
        out.append(
            dataclasses.replace(ep, images=images, actions=Stream(ep.actions.t, zero))
        )
    return out


def test_a_head_on_hidden_parameters_makes_the_memory_keep_them(tmp_path):
    # Trained through chains of whole episodes, the head reads "h" from the
    # memory that held-out episodes' last windows pass on, three intervals after
    # the only image that showed it.
    T, N, intervals = 2, 2, 4
    eps = _shown_once(48, intervals, T, N, seed=0)
    pc = dataclasses.replace(_recall_policy(4), memory_cell="gru", hidden=2)
    tc = _stored(
        T,
        batch_size=32,
        seeds=1,
        max_steps=300,
        min_lr=3e-3,
        chain=intervals,
        hidden=("h",),
        hidden_weight=1.0,
    )
    policy = member(train(tmp_path, pc, tc, eps, progress=False), 0)
    passed = eqx.filter_jit(passed_memory)
    read, truth = [], []
    for ep in _shown_once(16, intervals, T, N, seed=1):
        w = make_windows([ep], T)
        m = jnp.zeros(pc.memory)
        for k in range(len(w)):
            z = embed(policy, jnp.asarray(w.image[k]))
            m = passed(policy, z, jnp.asarray(w.tau[k]), jnp.asarray(w.x[k]), memory=m)
        read.append(float(policy.fusion.reader(m)[0]))
        truth.append(ep.privileged["h"][0, 0])
    # The head reads standardised targets: compare by correlation. The noise
    # stream the CDE integrates caps it near 0.7-0.8 at this size; with the
    # head's weight at 1e-9 instead of 1 the same run reads -0.16.
    r = np.corrcoef(read, truth)[0, 1]
    assert r > 0.6, r


def test_chains_need_stored_memory_and_two_windows():
    with pytest.raises(ValueError, match="stored_memory with chain"):
        TrainConfig(T=2, chain=4)
    with pytest.raises(ValueError, match="2 <= chain <= batch_size"):
        TrainConfig(T=2, chain=1, stored_memory=True)
    with pytest.raises(ValueError, match="2 <= chain <= batch_size"):
        TrainConfig(T=2, chain=8, batch_size=4, stored_memory=True)
    with pytest.raises(ValueError, match="hidden only with chain > 0"):
        TrainConfig(T=2, hidden=("h",), hidden_weight=1.0)
    with pytest.raises(ValueError, match="hidden only with chain > 0"):
        TrainConfig(T=2, chain=4, stored_memory=True, hidden=("h",))
    with pytest.raises(ValueError, match="hidden_weight > 0 only with hidden"):
        TrainConfig(T=2, chain=4, stored_memory=True, hidden_weight=1.0)
    with pytest.raises(ValueError, match="needs memory > 0"):
        dataclasses.replace(_recall_policy(0), hidden=2)


def test_a_policy_whose_head_reads_another_width_is_refused(tmp_path):
    T = 2
    eps = _with_hidden(_recall_episodes(4, 4, T, 2, seed=0), seed=1)
    pc = dataclasses.replace(_recall_policy(3), hidden=1)
    tc = _stored(T, batch_size=4, chain=2, hidden=("h",), hidden_weight=1.0)
    with pytest.raises(ValueError, match="reads 1 hidden parameters"):
        train(tmp_path, pc, tc, eps, progress=False)


def _first_image_episodes(count, intervals, T, N, seed):
    """As `_recall_episodes`, but only the episode's first image has a grey level
    (the rest are mid-grey) and every action after the first interval is that
    level: a memory must keep it throughout, and no image names the episode."""
    out = []
    for ep in _recall_episodes(count, intervals, T, N, seed):
        pixels = ep.images.values.copy()
        pixels[1:] = 127
        target = np.full(intervals * T, pixels[0, 0, 0, 0] / 127.5 - 1.0, np.float32)
        target[:T] = 0.0
        out.append(
            dataclasses.replace(
                ep,
                images=Stream(ep.images.t, pixels, "image"),
                actions=Stream(ep.actions.t, target[:, None]),
            )
        )
    return out


@pytest.mark.parametrize("chain, cell", [(6, "map"), (0, "gru")])
def test_stored_memory_learns_what_only_the_episodes_first_image_showed(
    chain, cell, tmp_path
):
    # Whole episodes as chains, or a GRU memory trained each window after its
    # predecessor: stored memory must carry the first image through five
    # intervals.
    T, N, intervals = 2, 2, 6
    eps = _first_image_episodes(48, intervals, T, N, seed=0)
    held_out = make_windows(_first_image_episodes(6, intervals, T, N, seed=1), T)
    tc = _stored(T, batch_size=36, seeds=3, max_steps=1600, min_lr=1e-3, chain=chain)
    pc = dataclasses.replace(_recall_policy(4), memory_cell=cell)
    models = train(tmp_path, pc, tc, eps, progress=False)
    loss = float(np.median(evaluate_loss(models, held_out, chained=True)))
    # Without memory the best is the normalised action's variance, about 1.
    assert loss < 0.5, loss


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
