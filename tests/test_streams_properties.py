"""Streams and windows under arbitrary timestamps, rates and image schedules.

Every value in the generated episodes encodes where it came from (a sensor sample
holds its index, an action its step, an image the step it was taken at), so each
window can be checked against the episode directly, not against windowing code.
"""

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from infuser.core.streams import Episode, Stream, make_windows

DT = 0.05


@st.composite
def episodes(draw, max_steps=12, N=None):
    K = draw(st.integers(1, max_steps))
    N = N or draw(st.integers(1, 5))
    t0 = draw(st.floats(-10, 10))
    # Images at any subset of control steps, always one at reset.
    steps = sorted({0} | set(draw(st.lists(st.integers(0, K - 1), max_size=K))))
    jitter = draw(
        st.lists(st.floats(-0.4, 0.4), min_size=K * N + 1, max_size=K * N + 1)
    )
    i = np.arange(K * N + 1)
    # Samples between two actions wander by up to 0.4 of their spacing; the last
    # of each step sits at the step's end.
    off = np.where(i % N == 0, 0.0, np.asarray(jitter) / N)
    sensor_t = t0 + (i / N + off) * DT
    ep = Episode(
        images=Stream(
            t0 + np.asarray(steps) * DT,
            np.asarray(steps, np.uint8)[:, None, None, None] * np.ones((1, 2, 2, 1)),
            "image",
        ),
        sensors={"x": Stream(sensor_t, np.stack([i, -i], axis=1).astype(float))},
        actions=Stream(t0 + np.arange(K) * DT, np.arange(K, dtype=float)[:, None]),
        control_dt=DT,
    )
    return ep, steps


def _check_window(w, ep, steps, s, T, img_step):
    N = ep.samples_per_step
    np.testing.assert_array_equal(w["u"][:, 0], np.arange(s, s + T))
    np.testing.assert_array_equal(w["x"][:, 0], np.arange(s * N, (s + T - 1) * N + 1))
    # tau counts control steps from the window's start: integers at the actions.
    np.testing.assert_allclose(w["tau"][::N], np.arange(T), atol=1e-4)
    assert np.all(np.diff(w["tau"]) > 0)
    assert w["image"][0, 0, 0] == img_step and img_step in steps and img_step <= s
    assert w["age"] == s - img_step


@settings(max_examples=150, deadline=None)
@given(data=st.data())
def test_windows_regroup_the_episode_without_new_data(data):
    N = data.draw(st.integers(1, 5))  # make_windows needs one N for all episodes
    eps = data.draw(st.lists(episodes(N=N), min_size=1, max_size=3))
    T = data.draw(st.integers(1, 6))
    fits = [e for e, _ in eps if e.num_steps >= T]
    if not fits:
        with pytest.raises(ValueError, match="No window of T="):
            make_windows([e for e, _ in eps], T)
        return
    w = make_windows([e for e, _ in eps], T)
    assert len(w) == sum((e.num_steps - T) // T + 1 for e in fits)
    assert w.T == T
    row = 0
    for ep, steps in eps:
        for s in range(0, ep.num_steps - T + 1, T):
            latest = max(k for k in steps if k <= s)
            one = {
                "u": w.u[row],
                "x": w.x[row],
                "tau": w.tau[row],
                "image": w.image[row],
                "age": w.image_age[row],
            }
            _check_window(one, ep, steps, s, T, latest)
            row += 1
    assert row == len(w)


@settings(max_examples=100, deadline=None)
@given(data=st.data())
def test_each_window_knows_the_one_before_it_in_its_episode(data):
    N = data.draw(st.integers(1, 3))
    eps = [e for e, _ in data.draw(st.lists(episodes(N=N), min_size=1, max_size=3))]
    T = data.draw(st.integers(1, 4))
    if not any(e.num_steps >= T for e in eps):
        return
    w = make_windows(eps, T)
    # An action's value is its step: a window's predecessor ends one step before
    # the window starts, in the same episode; a first window has none.
    first = w.u[:, 0, 0] == 0
    np.testing.assert_array_equal(w.prev < 0, first)
    later = np.flatnonzero(~first)
    np.testing.assert_array_equal(w.u[w.prev[later], -1, 0] + 1, w.u[later, 0, 0])
    np.testing.assert_array_equal(w.prev[later], later - 1)
    # A subset keeps a predecessor exactly when it kept that window too.
    idx = np.asarray(
        data.draw(st.lists(st.integers(0, len(w) - 1), unique=True)), np.int64
    )
    sub = w.take(idx)
    for j, i in enumerate(idx):
        kept = np.flatnonzero(idx == w.prev[i])
        assert sub.prev[j] == (kept[0] if w.prev[i] >= 0 and kept.size else -1)


@settings(max_examples=100, deadline=None)
@given(ep=episodes(max_steps=30), T=st.integers(1, 4), p=st.floats(0.0, 0.95))
def test_dropped_images_fall_back_to_an_earlier_delivered_one(ep, T, p):
    ep, steps = ep
    if ep.num_steps < T:
        return
    kept = make_windows([ep], T)
    rng = np.random.default_rng(0)
    dropped = make_windows([ep], T, p_drop=p, rng=rng)
    assert len(dropped) == len(kept)
    np.testing.assert_array_equal(dropped.u, kept.u)
    np.testing.assert_array_equal(dropped.x, kept.x)
    # The first window's image is never dropped; later ones are at most as fresh
    # as without drops, and never newer than an earlier window's choice allows.
    assert dropped.image_age[0] == kept.image_age[0]
    assert np.all(dropped.image_age >= kept.image_age)
    taken = np.arange(len(kept)) * T - dropped.image_age
    assert np.all(np.diff(taken) >= 0)
    assert set(taken.tolist()) <= set(steps)


@settings(max_examples=200, deadline=None)
@given(
    t=st.lists(
        st.one_of(
            st.floats(-1e6, 1e6),
            st.sampled_from([np.nan, np.inf, -np.inf]),
        ),
        min_size=1,
        max_size=20,
    )
)
def test_a_stream_takes_exactly_the_finite_strictly_increasing_stamps(t):
    t = np.asarray(t)
    values = np.arange(len(t), dtype=float)
    good = bool(np.all(np.isfinite(t)) and np.all(np.diff(t) > 0))
    if good:
        s = Stream(t, values)
        np.testing.assert_array_equal(s.t, t)
        return
    with pytest.raises(ValueError, match="finite|strictly increasing") as e:
        Stream(t, values)
    # The message points at the first offending sample.
    bad = np.flatnonzero(~np.isfinite(t))
    if bad.size:
        assert f"index {bad[0]}" in str(e.value)
    else:
        i = int(np.flatnonzero(np.diff(t) <= 0)[0])
        assert f"t[{i}]=" in str(e.value)
