"""`infuser diagnose memory`: the memory ablation and the linear probe.

The probe is checked against analytic R²: a target read exactly from the memory
(1), a target buried in noise of equal variance (1/2), a target independent of it
(about 0, also among many channels of noise, where a fixed small penalty
overfits). The ablation is checked against what it claims: every interval starts
from the empty memory an episode's first interval starts from, so the first
interval acts as with memory and the memory is zero throughout. Success by
quantile is checked against counts written out by hand and against a shuffle of
the episodes, which must not change it.
"""

import inspect

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from infuser.lab.memory_probe import interval_memories, probe_r2, success_by_quantile
from infuser.sim import envs
from infuser.sim.evaluate import policy_rollouts

from .helpers import oscillator_policy
from .test_memory import _loud

# The slow tier (make test-slow): minutes of training or real processes.
pytestmark = pytest.mark.slow


@settings(max_examples=20, deadline=None)
@given(seed=st.integers(0, 2**31 - 1), m=st.integers(2, 12), p=st.integers(1, 3))
def test_a_target_the_memory_holds_linearly_is_read_exactly(seed, m, p):
    rng = np.random.default_rng(seed)
    targets = rng.normal(size=(200, p)) * rng.uniform(0.1, 10.0, p)
    # A random invertible mix of the targets and unrelated channels, shifted.
    memory = np.concatenate([targets, rng.normal(size=(200, m))], 1)
    memory = memory @ rng.normal(size=(m + p, m + p)) + rng.normal(size=m + p)
    assert probe_r2(memory, targets, ridge=1e-9) == pytest.approx(np.ones(p), abs=1e-6)


def test_a_target_in_noise_of_its_own_variance_has_r2_one_half():
    # The best linear predictor of y from y + e (var e = var y) explains half of
    # var y; an independent target, none of it.
    rng = np.random.default_rng(0)
    y = rng.normal(size=(4000, 1))
    memory = np.concatenate([y + rng.normal(size=y.shape), rng.normal(size=y.shape)], 1)
    independent = rng.normal(size=y.shape)
    r2 = probe_r2(memory, np.concatenate([y, independent], 1))
    assert r2[0] == pytest.approx(0.5, abs=0.04)
    assert -0.01 < r2[1] < 0.01


def test_the_chosen_penalty_does_not_overfit_where_a_fixed_small_one_does():
    # 80 channels of noise on 100 episodes: a nearly unpenalised fit reads
    # structure that is not there (R² far below 0), where the penalty chosen on
    # rows it has not fitted shrinks toward the mean (R² about 0). A target
    # held by one channel among the same noise is still read, where the
    # unpenalised fit does worse than the mean.
    rng = np.random.default_rng(1)
    y = rng.normal(size=(100, 1))
    noise = rng.normal(size=(100, 80))
    independent = rng.normal(size=(100, 1))
    assert probe_r2(noise, independent, ridge=1e-4)[0] < -1.0
    assert -0.15 < probe_r2(noise, independent)[0] <= 0.02
    held = np.concatenate([y + rng.normal(size=y.shape), noise], 1)
    assert probe_r2(held, y)[0] > 0.0 > probe_r2(held, y, ridge=1e-4)[0]
    # With 400 episodes and 40 channels of noise, the chosen fit nears the 1/2
    # that the noisy channel alone explains.
    y = rng.normal(size=(400, 1))
    held = np.concatenate([y + rng.normal(size=y.shape), rng.normal(size=(400, 40))], 1)
    assert 0.35 < probe_r2(held, y)[0] < 0.55


def test_the_probe_refuses_what_it_cannot_fit():
    # The suite's typechecker refuses mismatched shapes before the function runs;
    # unwrapped, the function gives the error a user meets.
    with pytest.raises(ValueError, match=r"memory \[E, m\] and targets \[E, p\]"):
        inspect.unwrap(probe_r2)(np.zeros((10, 3)), np.zeros((9, 1)))
    with pytest.raises(ValueError, match="folds must be at least 2"):
        probe_r2(np.zeros((3, 3)), np.zeros((3, 1)), ridge=0.1)
    # The inner cross-validation needs folds squared episodes.
    with pytest.raises(ValueError, match="folds squared"):
        probe_r2(np.zeros((24, 3)), np.zeros((24, 1)))
    probe_r2(np.zeros((24, 3)), np.zeros((24, 1)), ridge=0.1)
    with pytest.raises(ValueError, match="finite"):
        probe_r2(np.full((30, 3), np.nan), np.zeros((30, 1)))


def test_success_by_quantile_counts_each_run_of_the_sorted_episodes():
    # Ten episodes, out of order; those valued 5 and from 7 up succeed.
    values = np.array([9.0, 1.0, 5.0, 3.0, 7.0, 2.0, 10.0, 4.0, 8.0, 6.0])
    won = (values >= 7) | (values == 5)
    got = success_by_quantile(values, won, bins=3)
    # 10 episodes in 3 runs: 4, 3, 3 (the first one longer).
    assert [(q["low"], q["high"], q["episodes"]) for q in got] == [
        (1.0, 4.0, 4),
        (5.0, 7.0, 3),
        (8.0, 10.0, 3),
    ]
    assert [q["success"] for q in got] == [0.0, 2 / 3, 1.0]


@settings(max_examples=20, deadline=None)
@given(seed=st.integers(0, 2**31 - 1), n=st.integers(4, 60), bins=st.integers(1, 4))
def test_success_by_quantile_does_not_depend_on_the_episodes_order(seed, n, bins):
    rng = np.random.default_rng(seed)
    values = rng.uniform(0.04, 0.09, n)
    won = rng.random(n) < 0.7
    perm = rng.permutation(n)
    assert success_by_quantile(values, won, bins) == success_by_quantile(
        values[perm], won[perm], bins
    )
    got = success_by_quantile(values, won, bins)
    assert sum(q["episodes"] for q in got) == n
    assert sum(q["success"] * q["episodes"] for q in got) == pytest.approx(won.sum())


def test_success_by_quantile_refuses_what_it_cannot_split():
    f = inspect.unwrap(success_by_quantile)
    with pytest.raises(ValueError, match=r"values \[E\] and success \[E\]"):
        f(np.zeros(5), np.ones(4, bool))
    with pytest.raises(ValueError, match="1 <= bins <= episodes"):
        success_by_quantile(np.zeros(3), np.ones(3, bool), bins=4)
    with pytest.raises(ValueError, match="finite"):
        success_by_quantile(np.array([0.0, np.nan]), np.ones(2, bool), bins=1)


def test_interval_memories_take_each_interval_start_of_the_rollouts_that_reach_it():
    frames = [
        [{"memory": np.array([b, k], float)} for k in range(n)]
        for b, n in enumerate((10, 4, 7))
    ]
    got = interval_memories(frames, 3, [1, 2, 3, 9])
    assert sorted(got) == [1, 2, 3]
    which, mem = got[2]
    np.testing.assert_array_equal(which, [0, 2])
    np.testing.assert_array_equal(mem, [[0, 6], [2, 6]])
    np.testing.assert_array_equal(got[3][0], [0])


def test_forgetting_the_memory_starts_every_interval_as_an_episode_starts(getkey):
    policy = _loud(oscillator_policy("infuser", getkey(), memory=3, memory_cell="gru"))

    def make_env():
        return envs.make("oscillator", T=3, max_steps=15)

    seeds = [5, 6]
    _, kept = policy_rollouts(make_env, policy, seeds, record=2)
    _, forgot = policy_rollouts(make_env, policy, seeds, record=2, forget_memory=True)
    for a, b in zip(kept, forgot, strict=True):
        assert all(np.all(f["memory"] == 0) for f in b)
        assert np.abs(a[3]["memory"]).max() > 1e-3
        # The first interval has no memory either way; the next ones differ.
        for k in range(3):
            np.testing.assert_array_equal(a[k]["action"], b[k]["action"])
        assert not np.allclose(a[3]["action"], b[3]["action"], atol=1e-4)
