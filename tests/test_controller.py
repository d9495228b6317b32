import equinox as eqx
import jax
import numpy as np
import pytest

from infuser.core.policies import flow
from infuser.deploy.controller import Controller

from .helpers import oscillator_policy, tiny_policy, window_inputs

DT = 0.02


def feed(ctrl, image, tau, x, N, steps, t0=0.0, image_every=None):
    """Drive a controller like a control loop; returns raw outputs per step."""
    out = []
    ctrl.sensor(t0, x[0])
    ctrl.image(t0, image)
    out.append(ctrl.raw_action(t0))
    for j in range(1, steps):
        for i in range((j - 1) * N + 1, j * N + 1):
            ctrl.sensor(t0 + float(tau[i]) * DT, x[i])
        if image_every and j % image_every == 0:
            ctrl.image(t0 + j * DT, image)
        out.append(ctrl.raw_action(t0 + j * DT))
    return np.stack(out)


@pytest.mark.parametrize("model", ["infuser", "ndp"])
def test_controller_matches_flow(model, getkey):
    policy = tiny_policy(model, getkey())
    T, N = 4, policy.config.samples_per_step
    image, tau, x = window_inputs(policy.config, T, getkey())
    ref, _ = eqx.filter_jit(flow)(policy, image, tau, x)
    ctrl = Controller(policy, control_dt=DT, image_period=T)
    got = feed(ctrl, np.asarray(image), np.asarray(tau), np.asarray(x), N, T)
    np.testing.assert_allclose(got, ref, rtol=1e-5, atol=1e-5)


def test_drop_modes(getkey):
    policy = tiny_policy("infuser", getkey())
    N = policy.config.samples_per_step
    image, tau, x = window_inputs(policy.config, 5, getkey())
    image, tau, x = np.asarray(image), np.asarray(tau), np.asarray(x)
    # The image due at step 2 never comes.
    cont = feed(
        Controller(policy, control_dt=DT, image_period=2, drop_mode="continue"),
        image,
        tau,
        x,
        N,
        5,
    )
    stale = feed(
        Controller(policy, control_dt=DT, image_period=2, drop_mode="stale"),
        image,
        tau,
        x,
        N,
        5,
    )
    # "continue" is a throttled interval of 5 steps on one image.
    ref, _ = eqx.filter_jit(flow)(policy, image, tau, x)
    np.testing.assert_allclose(cont, ref, rtol=1e-5, atol=1e-5)
    # "stale" is as if the old image had been delivered again every 2 steps.
    resent = feed(
        Controller(policy, control_dt=DT, image_period=2),
        image,
        tau,
        x,
        N,
        5,
        image_every=2,
    )
    np.testing.assert_allclose(stale, resent, rtol=1e-6)
    np.testing.assert_allclose(stale[:2], cont[:2], rtol=1e-6)
    assert not np.allclose(stale[2:], cont[2:])


def test_nan_is_rejected_without_corrupting_state(getkey):
    policy = tiny_policy("masb", getkey())
    N = policy.config.samples_per_step
    image, tau, x = (np.asarray(a) for a in window_inputs(policy.config, 3, getkey()))
    clean = Controller(policy, control_dt=DT, image_period=4)
    ref = feed(clean, image, tau, x, N, 3)

    ctrl = Controller(policy, control_dt=DT, image_period=4)
    ctrl.sensor(0.0, x[0])
    ctrl.image(0.0, image)
    got = [ctrl.raw_action(0.0)]
    for j in range(1, 3):
        for i in range((j - 1) * N + 1, j * N + 1):
            t = float(tau[i]) * DT
            bad = x[i].copy()
            bad[1] = np.nan
            with pytest.raises(ValueError, match="NaN or inf values; it was rejected"):
                ctrl.sensor(t, bad)
            ctrl.sensor(t, x[i])
        got.append(ctrl.raw_action(j * DT))
    np.testing.assert_array_equal(np.stack(got), ref)


def test_controller_rejects_bad_messages(getkey):
    policy = tiny_policy("sb", getkey())
    image = np.zeros(policy.config.image_shape, np.uint8)
    ctrl = Controller(policy, control_dt=DT, image_period=2)
    with pytest.raises(ValueError, match="before any image"):
        ctrl.action(0.0)
    ctrl.image(0.0, image)
    with pytest.raises(ValueError, match="before any sensor"):
        ctrl.action(0.0)
    with pytest.raises(
        ValueError, match=r"expected shape \(8, 8, 3\), got \(4, 4, 3\)"
    ):
        ctrl.image(1.0, np.zeros((4, 4, 3)))
    with pytest.raises(ValueError, match="image message at t=0.0 is not after"):
        ctrl.image(0.0, image)
    ctrl.sensor(0.0, np.zeros(3))
    with pytest.raises(ValueError, match="sensor message at t=0.0 is not after"):
        ctrl.sensor(0.0, np.zeros(3))
    with pytest.raises(ValueError, match=r"expected shape \(3,\), got \(2,\)"):
        ctrl.sensor(0.1, np.zeros(2))
    u = ctrl.action(0.0)
    assert u.shape == (3,) and u[2] in (0.0, 1.0)
    with pytest.raises(ValueError, match="action message at t=0.0 is not after"):
        ctrl.action(0.0)
    ctrl.action(0.01)  # no new sample: the last one is held
    ctrl.sensor(0.005, np.zeros(3))  # late (sensor latency): counted, not refused
    assert ctrl.late_samples == 1
    ctrl.sensor(0.015, np.zeros(3))
    with pytest.raises(ValueError, match="sensor message at t=0.012 is not after"):
        ctrl.sensor(0.012, np.zeros(3))
    with pytest.raises(ValueError, match="drop_mode"):
        Controller(policy, control_dt=DT, image_period=2, drop_mode="hold")  # type: ignore[arg-type]


@pytest.mark.parametrize("kind", ["sensor", "image", "action"])
@pytest.mark.parametrize("t", [np.inf, -np.inf, np.nan, "soon"])
def test_non_finite_stamps_are_refused_and_never_wedge(getkey, kind, t):
    policy = tiny_policy("sb", getkey())
    image = np.zeros(policy.config.image_shape, np.uint8)
    ctrl = Controller(policy, control_dt=DT, image_period=2)
    send = {
        "sensor": lambda t: ctrl.sensor(t, np.zeros(3)),
        "image": lambda t: ctrl.image(t, image),
        "action": ctrl.action,
    }
    ctrl.sensor(0.0, np.zeros(3))
    ctrl.image(0.0, image)
    first = ctrl.raw_action(0.0)
    with pytest.raises(ValueError, match=f"{kind} message.*(finite|number)"):
        send[kind](t)
    # Every later message is still taken, and the outputs are a clean run's.
    ctrl.sensor(0.01, np.ones(3))
    ctrl.image(0.02, image)
    got = ctrl.raw_action(0.02)
    clean = Controller(policy, control_dt=DT, image_period=2)
    clean.sensor(0.0, np.zeros(3))
    clean.image(0.0, image)
    np.testing.assert_array_equal(clean.raw_action(0.0), first)
    clean.sensor(0.01, np.ones(3))
    clean.image(0.02, image)
    np.testing.assert_array_equal(clean.raw_action(0.02), got)


def test_bad_pixels_and_an_image_from_the_future(getkey):
    policy = tiny_policy("infuser", getkey())
    shape = policy.config.image_shape
    ctrl = Controller(policy, control_dt=DT, image_period=2)
    ctrl.sensor(0.0, np.zeros(3))
    bad = np.zeros(shape, np.float32)
    bad[0, 0, 0] = np.nan
    with pytest.raises(ValueError, match="image message at t=0.0 has NaN"):
        ctrl.image(0.0, bad)
    with pytest.raises(ValueError, match="dtype bool"):
        ctrl.image(0.0, np.zeros(shape, bool))
    ctrl.image(0.05, np.zeros(shape, np.uint8))
    with pytest.raises(ValueError, match="before the first usable image.*t=0.05"):
        ctrl.action(0.0)
    assert np.all(np.isfinite(ctrl.action(0.05)))


def test_a_late_sample_is_held_from_the_next_action(getkey):
    policy = tiny_policy("infuser", getkey())
    image = np.zeros(policy.config.image_shape, np.uint8)
    x = np.asarray(jax.random.normal(getkey(), (3, 3)))

    def start():
        c = Controller(policy, control_dt=DT, image_period=8)
        c.sensor(0.0, x[0])
        c.image(0.0, image)
        c.raw_action(0.0)
        c.sensor(0.01, x[1])
        c.raw_action(0.02)
        return c

    late = start()
    late.sensor(0.015, x[2])  # stamped before the action at 0.02, arrived after
    late.sensor(0.012, x[0])  # older than one already seen: superseded
    assert (late.late_samples, late.superseded_samples) == (2, 1)
    # The same value delivered on time at the next action gives the same path.
    on_time = start()
    on_time.sensor(0.04, x[2])
    np.testing.assert_allclose(late.raw_action(0.04), on_time.raw_action(0.04))
    np.testing.assert_allclose(late.raw_action(0.06), on_time.raw_action(0.06))


@pytest.mark.parametrize(
    ("drop_mode", "memory"), [("stale", 0), ("continue", 0), ("stale", 2)]
)
def test_batched_evaluation_matches_the_controller(drop_mode, memory, getkey):
    """The lockstep evaluator and the real-time Controller are independent code
    paths over the same policy; on the same episodes they must act the same (with
    memory too: both chain it over restarts, stale ones included)."""
    from infuser.sim import envs
    from infuser.sim.evaluate import policy_rollouts

    policy = oscillator_policy("infuser", getkey(), memory=memory)

    def make_env():
        return envs.make("oscillator", T=3, p_drop=0.3, max_steps=15)

    seeds = [5, 6]
    rolls, frames = policy_rollouts(
        make_env, policy, seeds, drop_mode=drop_mode, record=2
    )
    due = [f for fr in frames for f in fr[3::3]]
    assert not all(f["image_new"] for f in due), "no image was dropped"
    for seed, roll, frame in zip(seeds, rolls, frames, strict=True):
        env = make_env()
        ctrl = Controller(
            policy,
            control_dt=env.config.control_dt,
            image_period=3,
            drop_mode=drop_mode,
        )
        obs, _ = env.reset(seed=seed)
        total = 0.0
        for k in range(roll.steps):
            for t, x in zip(obs["x_t"], obs["x"], strict=True):
                ctrl.sensor(float(t), x)
            if obs["image_new"]:
                ctrl.image(float(obs["image_t"][0]), obs["image"])
            u = ctrl.action(env.time)
            np.testing.assert_allclose(u, frame[k]["action"], rtol=1e-4, atol=1e-5)
            obs, r, *_ = env.step(frame[k]["action"])
            total += r
        assert total == pytest.approx(roll.reward_sum)


def test_evaluation_refuses_an_environment_at_another_sample_rate(getkey):
    from infuser.sim import envs
    from infuser.sim.evaluate import policy_rollouts

    policy = oscillator_policy("sb", getkey(), samples_per_step=5)
    with pytest.raises(ValueError, match="trained on 5 .* this environment sends 10"):
        policy_rollouts(lambda: envs.make("oscillator"), policy, [0])


def _drive(ctrl, images, x, N, steps, arrive, eager=False, first=0):
    """A control loop whose k-th image (taken at step 2k) reaches the controller
    at step arrive(k), through `embed` and `embedded_image` as a server would;
    `eager`: taken at once (`catch_up`), as the server does when it is ready.
    Actions from step `first` on (the robot holding still before)."""
    out, due = [], {}
    for k, img in enumerate(images):
        due.setdefault(arrive(k), []).append((2 * k * DT, img))
    ctrl.sensor(0.0, x[0])
    for j in range(steps):
        if j:
            for i in range((j - 1) * N + 1, j * N + 1):
                ctrl.sensor(i * DT / N, x[i])
        for t_img, img in due.get(j, []):
            ctrl.embedded_image(t_img, ctrl.embed(img))
            if eager:
                assert ctrl.catch_up() == (t_img < j * DT)
        if j >= first:
            out.append((ctrl.raw_action(j * DT), ctrl.image_t))
    return out


@pytest.mark.parametrize("drop_mode", ["continue", "stale"])
@pytest.mark.parametrize(
    ("model", "memory"), [("infuser", 0), ("infuser", 4), ("act", 0)]
)
def test_a_late_image_starts_at_its_stamp_and_catches_up(
    drop_mode, model, memory, getkey
):
    """ACT too: its pending chunks are its memory, so the catch-up restarts from
    those it held at the stamp."""
    policy = tiny_policy(model, getkey(), memory=memory)
    N, steps = policy.config.samples_per_step, 9
    _, _, x = window_inputs(policy.config, steps + 1, getkey())
    images = [
        np.asarray(window_inputs(policy.config, 2, getkey())[0]) for _ in range(5)
    ]
    x = np.asarray(x)

    def run(arrive, eager=False):
        ctrl = Controller(policy, control_dt=DT, image_period=2, drop_mode=drop_mode)
        return _drive(ctrl, images, x, N, steps, arrive, eager)

    in_time = run(lambda k: 2 * k)
    late = run(lambda k: 2 * k + (1 if k else 0))  # every image but the first late
    eager = run(lambda k: 2 * k + (1 if k else 0), eager=True)
    for (u, t), (v, s) in zip(late, eager, strict=True):
        np.testing.assert_allclose(v, u, rtol=1e-6, atol=1e-6)
        assert s == t
    for j in range(steps):
        if j % 2 == 1 or j == 0:
            # The step after each image's stamp: caught up, the same action.
            np.testing.assert_allclose(late[j][0], in_time[j][0], rtol=1e-5, atol=1e-5)
            assert late[j][1] == in_time[j][1]
        else:
            # At the stamp itself the image has not come: the interval in progress.
            assert late[j][1] == in_time[j - 2][1]


def test_images_in_flight_together_each_catch_up_from_their_stamps(getkey):
    """Every image 4 steps late, the first too (the robot holds still until it
    comes, and its interval starts at the first action), with one every 2 steps:
    the second is taken before the first arrives. Each later image's interval,
    caught up on arrival, acts as it would have with that image on time and none
    after it (a policy without memory). The second's is left out: it catches up
    over the control steps the robot held still in one step, not two."""
    policy = tiny_policy("infuser", getkey())
    N, steps, late = policy.config.samples_per_step, 12, 4
    _, _, x = window_inputs(policy.config, steps + 1, getkey())
    x = np.asarray(x)
    images = [
        np.asarray(window_inputs(policy.config, 2, getkey())[0]) for _ in range(5)
    ]

    def run(imgs, arrive, first=0):
        ctrl = Controller(policy, control_dt=DT, image_period=2, drop_mode="continue")
        return _drive(ctrl, imgs, x, N, steps, arrive, first=first)

    delayed = run(images, lambda k: 2 * k + late, first=late)
    for k in range(2, (steps - late + 1) // 2):
        j = 2 * k + late  # image k's arrival
        alone = run(images[: k + 1], lambda i: 2 * i)[j]
        u, t = delayed[j - late]
        np.testing.assert_allclose(u, alone[0], rtol=1e-5, atol=1e-5)
        assert t == alone[1] == 2 * k * DT
