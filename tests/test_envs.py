"""Conformance of every registered environment, in the style of dm_control's suite
tests, plus the Ball-in-Cup rules."""

import mujoco
import numpy as np
import pytest
from gymnasium.utils.env_checker import check_env

from infuser.sim import envs
from infuser.sim.envs.ball_in_cup import _make_renderer
from infuser.sim.envs.multirate import MultiRateConfig, MultiRateEnv

NAMES = envs.names()


def run(env, seed, steps=12):
    obs, _ = env.reset(seed=seed)
    traj = [obs]
    rng = np.random.default_rng(seed)
    for _ in range(steps):
        obs, r, term, trunc, _ = env.step(rng.uniform(-1, 1, env.action_space.shape))
        traj.append(obs)
        if term or trunc:
            break
    return traj


@pytest.mark.filterwarnings("ignore:.*Box observation space.*:UserWarning")
@pytest.mark.parametrize("name", NAMES)
def test_check_env(name):
    check_env(envs.make(name), skip_render_check=True)


@pytest.mark.parametrize("name", NAMES)
def test_conformance(name):
    env = envs.make(name)
    a = run(env, 3)
    for obs in a:
        assert env.observation_space.contains(obs)
        assert np.all(np.isfinite(obs["x"])) and np.all(np.isfinite(obs["x_t"]))
    b = run(env, 3)
    for oa, ob in zip(a, b, strict=True):
        np.testing.assert_array_equal(oa["x"], ob["x"])
        np.testing.assert_array_equal(oa["image"], ob["image"])
    starts = [env.reset(seed=s)[1]["privileged"] for s in range(4)]
    first = next(iter(starts[0]))
    assert (
        len({tuple(np.atleast_1d(s[first]).round(6)) for s in starts}) > 1
        or len({str(s) for s in starts}) > 1
    )
    xs = np.concatenate([o["x"] for o in a[1:]])
    assert np.all(xs.std(axis=0) > 0), "a high-rate channel is constant"


@pytest.mark.parametrize("name", NAMES)
def test_rates(name):
    env = envs.make(name, T=3)
    obs, _ = env.reset(seed=0)
    h = env.config.control_dt / env.config.N
    times = list(obs["x_t"])
    new_at = []
    for k in range(1, 10):
        obs, *_ = env.step(np.zeros(env.action_space.shape))
        times.extend(obs["x_t"])
        if obs["image_new"]:
            new_at.append(k)
            assert obs["image_t"][0] == pytest.approx(k * env.config.control_dt)
    np.testing.assert_allclose(np.diff(times), h, rtol=1e-6)
    assert obs["x_t"][-1] == pytest.approx(env.time)
    assert new_at == [3, 6, 9]


def test_drop_rate():
    env = envs.make("bic", T=1, p_drop=0.3, render=False, max_steps=10**6)
    env.reset(seed=0)
    n = sum(env.step(np.zeros(2))[0]["image_new"] for _ in range(3000))
    assert abs(1 - n / 3000 - 0.3) < 0.03


def test_reward_and_termination_on_a_scripted_catch():
    env = envs.make("bic", render=False)
    env.reset(seed=0)
    m, d = env.model, env.data
    target = d.site_xpos[m.site("target").id]
    d.qpos[m.joint("ball_x").qposadr[0]] = target[0]
    d.qpos[m.joint("ball_z").qposadr[0]] = target[2] - 0.2  # body origin at z=0.2
    d.qvel[:] = 0
    mujoco.mj_forward(m, d)
    assert env.in_cup()
    rewards, term = [], False
    while not term:
        _, r, term, trunc, _ = env.step(np.zeros(2))
        rewards.append(r)
        assert not trunc
    assert rewards == [1.0] * 5
    env.reset(seed=0)
    _, r, term, _, info = env.step(np.zeros(2))
    assert r == -0.05 and not term and not info["privileged"]["in_cup"]


def test_vbic_parameters_vary_within_a_third():
    env = envs.make("vbic", render=False)
    mass, length = [], []
    for s in range(200):
        p = env.reset(seed=s)[1]["privileged"]
        mass.append(p["ball_mass"])
        length.append(p["string_length"])
    mass, length = np.asarray(mass), np.asarray(length)
    nominal = envs.make("bic", render=False).reset(seed=0)[1]["privileged"]
    for v, nom in ((mass, nominal["ball_mass"]), (length, 0.3)):
        assert v.min() >= nom * 2 / 3 and v.max() <= nom * 4 / 3
        assert v.min() < nom * 0.72 and v.max() > nom * 1.28


@pytest.mark.filterwarnings("ignore:.*Box observation space.*:UserWarning")
@pytest.mark.parametrize("name", ["bic", "vbic"])
def test_the_commanded_action_can_ride_in_the_high_rate_stream(name):
    plain = envs.make(name, render=False)
    env = envs.make(name, render=False, action_in_stream=True)
    check_env(env, skip_render_check=True)
    assert env.sensor_dim == plain.sensor_dim + 2
    obs, _ = env.reset(seed=4)
    ref, _ = plain.reset(seed=4)
    np.testing.assert_array_equal(obs["x"][:, -2:], 0.0)  # nothing sent yet
    rng = np.random.default_rng(0)
    for _ in range(5):
        a = rng.uniform(-1, 1, 2)
        obs, *_ = env.step(a)
        ref, *_ = plain.step(a)
        # The same physics, plus the action each sample was taken under.
        np.testing.assert_array_equal(obs["x"][:, :-2], ref["x"])
        np.testing.assert_allclose(obs["x"][:, -2:], np.tile(a, (10, 1)), atol=1e-6)


def _positions_follow_velocities(obs, pv, atol):
    """Positions (pv's first two channels) 2 ms apart differ by the velocity
    between them (its last two)."""
    dt = np.diff(obs["x_t"])[:, None]
    mid_v = 0.5 * (pv[1:, 2:] + pv[:-1, 2:])
    np.testing.assert_allclose(np.diff(pv[:, :2], axis=0), mid_v * dt, atol=atol)


def _in_lockstep(envs_, seed, rng, steps=6):
    """Reset every env with `seed`, then step them all with the same random
    actions: each step's action and every env's step result."""
    for e in envs_:
        e.reset(seed=seed)
    actions = np.random.default_rng(rng)
    for _ in range(steps):
        a = actions.uniform(-1, 1, 2)
        yield (a, *(e.step(a) for e in envs_))


@pytest.mark.filterwarnings("ignore:.*Box observation space.*:UserWarning")
def test_vbic_can_stream_the_cups_position_and_velocity():
    plain = envs.make("vbic", render=False)
    env = envs.make("vbic", render=False, proprio_in_stream=True)
    both = envs.make(
        "vbic", render=False, proprio_in_stream=True, action_in_stream=True
    )
    check_env(env, skip_render_check=True)
    assert env.sensor_dim == plain.sensor_dim + 4 == both.sensor_dim - 2
    for a, (ref, *_), (obs, _, _, _, info), (full, *_) in _in_lockstep(
        (plain, env, both), 7, 1
    ):
        # The same physics: the force-torque reading first, unchanged.
        np.testing.assert_array_equal(obs["x"][:, :3], ref["x"])
        # The last sample is taken at the step's end, where the privileged state is.
        p = info["privileged"]
        np.testing.assert_allclose(obs["x"][-1, 3:5], p["cup_pos"], atol=1e-6)
        np.testing.assert_allclose(obs["x"][-1, 5:7], p["cup_vel"], atol=1e-6)
        _positions_follow_velocities(obs, obs["x"][:, 3:7], atol=2e-4)
        np.testing.assert_array_equal(full["x"][:, :7], obs["x"])
        np.testing.assert_allclose(full["x"][:, 7:], np.tile(a, (10, 1)), atol=1e-6)


@pytest.mark.filterwarnings("ignore:.*Box observation space.*:UserWarning")
@pytest.mark.parametrize("env_name", ["bic", "vbic"])
def test_the_ball_can_be_streamed_as_a_diagnostic(env_name):
    plain = envs.make(env_name, render=False, action_in_stream=True)
    env = envs.make(env_name, render=False, action_in_stream=True, ball_in_stream=True)
    check_env(env, skip_render_check=True)
    n = plain.sensor_dim - 2  # the channels before the action
    assert env.sensor_dim == plain.sensor_dim + 4
    for _, (ref, *_), (obs, _, _, _, info) in _in_lockstep((plain, env), 3, 2):
        # The same physics and channels, the ball's between them and the action.
        np.testing.assert_array_equal(obs["x"][:, :n], ref["x"][:, :n])
        np.testing.assert_array_equal(obs["x"][:, -2:], ref["x"][:, -2:])
        p = info["privileged"]
        ball = obs["x"][:, n : n + 4]
        np.testing.assert_allclose(ball[-1, :2], p["ball_pos"], atol=1e-6)
        np.testing.assert_allclose(ball[-1, 2:], p["ball_vel"], atol=1e-6)
        # The string jerks the ball: looser than the cup's.
        _positions_follow_velocities(obs, ball, atol=1e-3)


def test_bic_refuses_the_proprioception_option():
    with pytest.raises(ValueError, match="already the cup's position and velocity"):
        envs.make("bic", render=False, proprio_in_stream=True)


def test_privileged_state_stays_out_of_observations():
    obs, info = envs.make("vbic").reset(seed=0)
    assert set(obs) == {"image", "image_new", "image_t", "x", "x_t"}
    assert obs["x"].shape == (10, 3) and "ball_pos" in info["privileged"]


def test_ball_is_at_least_three_pixels_across():
    env = envs.make("bic")
    env.reset(seed=0)
    size = env.config.image_size
    renderer = mujoco.Renderer(env.model, size, size)
    renderer.enable_segmentation_rendering()
    renderer.update_scene(env.data, camera="fixed")
    ids = renderer.render()[..., 0]
    renderer.close()
    mask = ids == env.model.geom("ball").id
    rows, cols = np.flatnonzero(mask.any(1)), np.flatnonzero(mask.any(0))
    assert rows.size >= 3 or cols.size >= 3, (rows, cols)


@pytest.mark.parametrize("name", NAMES)
def test_every_environment_checks_its_config_and_actions_alike(name):
    env = envs.make(name, render=False)
    assert isinstance(env, MultiRateEnv) and isinstance(env.config, MultiRateConfig)
    bad = {"T": 0, "p_drop": 1.0, "jitter": 0.5, "image_size": 4, "max_steps": 0}
    for field, value in bad.items():
        with pytest.raises(ValueError, match=field):
            envs.make(name, **{field: value})
    env.reset(seed=0)
    with pytest.raises(ValueError, match=rf"shape \({env.action_dim},\)"):
        env.step(np.zeros(env.action_dim + 1))
    with pytest.raises(ValueError, match="finite"):
        env.step(np.full(env.action_dim, np.nan))


@pytest.mark.parametrize("name", NAMES)
def test_timestamp_jitter_keeps_streams_ordered(name):
    env = envs.make(name, render=False, jitter=0.3)
    obs, _ = env.reset(seed=0)
    h = env.config.sample_dt
    times = []
    for _ in range(20):
        obs, *_ = env.step(np.zeros(env.action_space.shape))
        times.extend(obs["x_t"])
    gaps = np.diff(times)
    assert np.all(gaps > 0)
    assert gaps.std() > 0.05 * h and np.all(np.abs(gaps - h) <= 0.6 * h + 1e-12)
    with pytest.raises(ValueError, match=r"jitter must be in \[0, 0.5\)"):
        envs.make(name, jitter=0.5)


@pytest.mark.parametrize("name", ["bic", "vbic"])
def test_environments_share_one_renderer_and_still_draw_their_own_state(name):
    # vBiC's models differ in mass and string length: each frame must be the one
    # a renderer made from the environment's own model draws.
    a, b = envs.make(name), envs.make(name)
    a.reset(seed=0)
    b.reset(seed=1)
    for _ in range(5):
        a.step(np.array([0.8, 0.6]))
        b.step(np.array([-0.7, 0.9]))
    if name == "vbic":
        length = [e.privileged()["string_length"] for e in (a, b)]
        assert length[0] != length[1]
    size = a.config.image_size
    for env in (a, b):
        own = _make_renderer(env.model, size)
        own.update_scene(env.data, camera="fixed")
        want = own.render()
        own.close()
        np.testing.assert_array_equal(env.render(), want)
    assert np.any(a.render() != b.render())


@pytest.mark.parametrize(
    "name, options",
    [
        ("bic", {}),
        ("bic", {"ball_in_stream": True, "action_in_stream": True}),
        ("vbic", {}),
        ("vbic", {"proprio_in_stream": True, "ball_in_stream": True}),
        ("cc", {}),
        ("oscillator", {}),
    ],
)
def test_every_channel_is_named_with_its_unit(name, options):
    env = envs.make(name, render=False, **options)
    channels = env.channels()
    assert len(channels) == env.observation_space["x"].shape[1]
    assert all(group and label.startswith(group) for group, label in channels)
