import dataclasses

import numpy as np
import pytest

from infuser.core.streams import Episode, Stream, drop_mask, hidden_width, make_windows
from infuser.sim.data import collect_episodes
from infuser.sim.envs import OscillatorConfig


def episode(K=8, N=3, T0=2, n=2, m=1, seed=0):
    rng = np.random.default_rng(seed)
    dt = 0.1
    ts = np.arange(K * N + 1) * dt / N
    img_steps = np.arange(0, K, T0)
    images = Stream(img_steps * dt, rng.integers(0, 255, (len(img_steps), 4, 4, 3)))
    sensors = {"s": Stream(ts, rng.normal(size=(K * N + 1, n)), "s")}
    actions = Stream(np.arange(K) * dt, rng.normal(size=(K, m)), "a")
    return Episode(images=images, sensors=sensors, actions=actions, control_dt=dt)


@pytest.mark.parametrize(
    "t, values, match",
    [
        ([[0.0, 1.0]], np.zeros((1, 2)), "one-dimensional"),
        ([], np.zeros((0, 2)), "empty"),
        ([0.0, 1.0], np.zeros((3, 2)), "2 timestamps but 3 values"),
        ([0.0, np.nan], np.zeros((2, 2)), "finite"),
        ([0.0, 0.5, 0.5], np.zeros((3, 2)), "strictly increasing"),
        ([0.0, 0.7, 0.5], np.zeros((3, 2)), r"t\[1\]=0.7 >= t\[2\]=0.5"),
        ([0.0, 1.0], np.array([[0.0], [np.nan]]), "values must be finite"),
    ],
)
def test_stream_rejects_bad_input(t, values, match):
    with pytest.raises(ValueError, match=match):
        Stream(np.asarray(t, float), values, "s")


def test_episode_rejects_mismatched_lengths():
    ep = episode()
    short = Stream(ep.sensor_t[:-1], ep.sensor_values()[:-1], "s")
    with pytest.raises(ValueError, match=r"K \* N \+ 1 high-rate samples"):
        Episode(ep.images, {"s": short}, ep.actions, ep.control_dt)
    with pytest.raises(ValueError, match="at least one high-rate sensor"):
        Episode(ep.images, {}, ep.actions, ep.control_dt)
    off = Stream(np.array([0.0, 0.05]), ep.images.values[:2], "image")
    with pytest.raises(ValueError, match="not at a control time"):
        Episode(off, ep.sensors, ep.actions, ep.control_dt)


def test_windows_repair_longer_runs_with_one_image():
    ep = episode(K=8, N=3, T0=2)
    w2 = make_windows([ep], 2)
    w4 = make_windows([ep], 4)
    assert len(w2) == 4 and len(w4) == 2
    assert w4.x.shape == (2, 3 * 3 + 1, 2) and w4.u.shape == (2, 4, 1)
    x, u = ep.sensor_values(), ep.actions.values
    # Window 1 of T=4 starts at control step 4: samples 12..21, actions 4..7.
    np.testing.assert_allclose(w4.x[1], x[12:22])
    np.testing.assert_allclose(w4.u[1], u[4:8])
    np.testing.assert_allclose(w4.tau[1], np.arange(10) / 3, atol=1e-6)
    np.testing.assert_array_equal(w4.image[1], ep.images.values[2])
    np.testing.assert_array_equal(w4.image_age, [0, 0])


def test_window_between_images_uses_latest_with_its_age():
    ep = episode(K=9, N=2, T0=3)
    w = make_windows([ep], 2)  # starts 0, 2, 4, 6; images at 0, 3, 6
    np.testing.assert_array_equal(w.image_age, [0, 2, 1, 0])
    np.testing.assert_array_equal(w.image[2], ep.images.values[1])


def test_dropped_images_reuse_the_last_delivered():
    ep = episode(K=40, N=2, T0=2)
    rng = np.random.default_rng(3)
    w = make_windows([ep], 2, p_drop=0.5, rng=rng)
    dropped = drop_mask(20, 0.5, np.random.default_rng(3))
    assert dropped.any() and not dropped[0]
    last = 0
    for i in range(20):
        if not dropped[i]:
            last = i
        np.testing.assert_array_equal(w.image[i], ep.images.values[last])
        assert w.image_age[i] == 2 * (i - last)


def test_drop_rate_matches_probability():
    d = drop_mask(20000, 0.3, np.random.default_rng(0))
    assert abs(d[1:].mean() - 0.3) < 0.015


def test_window_errors():
    ep = episode(K=4)
    with pytest.raises(ValueError, match="No window of T=5"):
        make_windows([ep], 5)
    with pytest.raises(ValueError, match="positive integer"):
        make_windows([ep], 0)
    with pytest.raises(ValueError, match=r"p_drop must be in \[0, 1\)"):
        make_windows([ep], 2, p_drop=1.5, rng=np.random.default_rng(0))
    with pytest.raises(ValueError, match="explicit `rng`"):
        make_windows([ep], 2, p_drop=0.1)


def test_windows_refuse_times_out_of_order_and_values_not_finite():
    # What the policy's compiled programs no longer check (see `flow`). More
    # windows than one chunk of the check, so the index it names is the batch's.
    w = make_windows([episode(K=8)], 2)
    w = w.take(np.arange(5000) % len(w))
    tau = w.tau.copy()
    tau[4500, 2] = tau[4500, 1]
    with pytest.raises(ValueError, match="Window 4500: tau must be monotonically"):
        dataclasses.replace(w, tau=tau)
    x = w.x.copy()
    x[4, 1, 0] = np.inf
    with pytest.raises(ValueError, match=r"Window 4: x must be finite"):
        dataclasses.replace(w, x=x)


def test_windows_carry_the_privileged_state_at_their_start():
    # The oscillator's first two sensors are its position, so the privileged
    # position at each window's start is the window's first sample: an
    # independent record of the same state.
    eps = collect_episodes("oscillator", OscillatorConfig(max_steps=12), 3)
    w = make_windows(eps, 4, hidden=("goal", "position"))
    assert w.hidden is not None and w.hidden.shape == (9, 4)
    assert hidden_width(eps[0], ("goal", "position")) == 4
    np.testing.assert_allclose(w.hidden[:, 2:], w.x[:, 0, :2], atol=1e-6)
    for e, ep in enumerate(eps):
        np.testing.assert_allclose(
            w.hidden[3 * e : 3 * e + 3, :2], ep.privileged["goal"][:3]
        )
        assert np.ptp(ep.privileged["goal"], axis=0).max() == 0  # drawn per episode
    assert make_windows(eps, 4).hidden is None
    np.testing.assert_array_equal(w.take(np.array([4, 1])).hidden, w.hidden[[4, 1]])


def test_windows_refuse_hidden_state_the_episodes_do_not_hold():
    eps = collect_episodes("oscillator", OscillatorConfig(max_steps=12), 1)
    with pytest.raises(ValueError, match=r"no privileged \['mass'\].*goal"):
        make_windows(eps, 4, hidden=("mass",))
    short = Episode(
        eps[0].images,
        eps[0].sensors,
        eps[0].actions,
        eps[0].control_dt,
        privileged={"goal": eps[0].privileged["goal"][:5]},
    )
    with pytest.raises(ValueError, match="has 5 rows; expected one at reset"):
        make_windows([short], 4, hidden=("goal",))


def test_windows_ahead_are_the_next_actions_then_nan():
    ep = episode(K=9)
    w = make_windows([ep], 2, ahead=3)
    u = np.asarray(ep.actions.values, np.float32).reshape(9, -1)
    assert w.ahead is not None and w.ahead.shape == (4, 3, u.shape[1])
    np.testing.assert_array_equal(w.ahead[0], u[2:5])
    # The last window covers steps 6-7: only step 8 is left after it.
    np.testing.assert_array_equal(w.ahead[-1][:1], u[8:9])
    assert np.isnan(w.ahead[-1][1:]).all()
    np.testing.assert_array_equal(w.take(np.array([0])).ahead, w.ahead[:1])


def test_delayed_windows_run_from_the_stamp_and_score_from_arrival():
    ep = episode(K=9)
    w = make_windows([ep], 2, delay=3)
    u = np.asarray(ep.actions.values, np.float32).reshape(9, -1)
    # Starts every T = 2 steps, each 5 steps long: 0, 2, 4.
    assert w.u.shape == (3, 5, u.shape[1]) and w.tau.shape[1] == 4 * 3 + 1
    assert np.isnan(w.u[:, :3]).all()
    np.testing.assert_array_equal(w.u[1, 3:], u[5:7])
    np.testing.assert_allclose(w.tau[0, -1], 4.0)
    with pytest.raises(ValueError, match="must be >= 0"):
        make_windows([ep], 2, delay=-1)


def test_continue_windows_run_from_each_delivered_image_to_the_next():
    K, N, T, k = 24, 2, 2, 3
    ep = episode(K=K, N=N, T0=T)
    w = make_windows([ep], T, p_drop=0.4, rng=np.random.default_rng(5), stretch=k)
    dropped = drop_mask(K // T, 0.4, np.random.default_rng(5))
    assert dropped.any()
    delivered = [i * T for i in range(K // T) if not dropped[i]]
    u = np.asarray(ep.actions.values, np.float32).reshape(K, -1)
    x = ep.sensor_values()
    assert w.u.shape == (len(delivered), k * T, 1)
    assert w.x.shape[1] == (k * T - 1) * N + 1
    np.testing.assert_array_equal(w.prev, [-1, *range(len(delivered) - 1)])
    for i, s in enumerate(delivered):
        end = delivered[i + 1] if i + 1 < len(delivered) else K
        own = min(end, s + k * T) - s
        np.testing.assert_array_equal(w.u[i, :own], u[s : s + own])
        assert np.isnan(w.u[i, own:]).all()
        np.testing.assert_array_equal(w.image[i], ep.images.values[s // T])
        assert w.image_age[i] == 0
        real = min(len(x) - s * N, w.x.shape[1])
        np.testing.assert_array_equal(w.x[i, :real], x[s * N : s * N + real])
        # Past the episode's end: the last sample held, the clock running on.
        np.testing.assert_array_equal(
            w.x[i, real:], np.repeat(x[-1:], w.x.shape[1] - real, 0)
        )
        np.testing.assert_allclose(w.tau[i], np.arange(w.x.shape[1]) / N, atol=1e-5)


def test_continue_windows_without_drops_hold_one_interval_each():
    ep = episode(K=8, N=3, T0=2)
    w = make_windows([ep], 2, stretch=2)
    assert w.u.shape == (4, 4, 1)
    assert np.isfinite(w.u[:, :2]).all() and np.isnan(w.u[:, 2:]).all()
    with pytest.raises(ValueError, match="no delay or ahead"):
        make_windows([ep], 2, stretch=2, delay=1)
