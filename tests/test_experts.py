import json

import numpy as np
import pytest

from infuser.sim import envs
from infuser.sim.evaluate import expert_rollouts, summarise
from infuser.sim.experts import load_expert
from infuser.sim.experts.mlp_expert import MLPExpert, MLPShape, forward


def test_shipped_bic_expert_catches_the_ball():
    expert = load_expert("bic")

    def make_env():
        return envs.make("bic", render=False)

    rolls = expert_rollouts(make_env, expert, [30_000_000 + i for i in range(40)])
    assert summarise(rolls, 0.5)["success"] >= 0.95


def test_mlp_forward_matches_a_direct_computation():
    shape = MLPShape(inputs=3, hidden=4, outputs=2)
    rng = np.random.default_rng(0)
    theta = rng.normal(size=(1, shape.size))
    x = rng.normal(size=(1, 3))
    k = 0
    params = []
    for s in [(3, 4), (4,), (4, 4), (4,), (4, 2), (2,)]:
        n = int(np.prod(s))
        params.append(theta[0, k : k + n].reshape(s))
        k += n
    w1, b1, w2, b2, w3, b3 = params
    h = np.tanh(x[0] @ w1 + b1)
    h = np.tanh(h @ w2 + b2)
    np.testing.assert_allclose(forward(shape, theta, x)[0], np.tanh(h @ w3 + b3))


def test_missing_expert_is_a_clear_error(tmp_path):
    with pytest.raises(ValueError, match="infuser expert train --env vbic"):
        load_expert("vbic", tmp_path)


def _catches(expert, seed: int) -> bool:
    env = envs.make("bic", render=False)
    _, info = env.reset(seed=seed)
    while True:
        _, r, term, trunc, info = env.step(expert(info))
        if r > 0:
            return True
        if term or trunc:
            return False


def test_hard_starts_are_exactly_the_ones_the_weights_fail_on():
    from infuser.sim.experts.es import _failing_seeds

    expert = load_expert("bic")
    # Slightly damaged weights fail on a good share of starts, not on all of them.
    theta = expert.theta + np.random.default_rng(0).normal(0, 0.05, expert.theta.shape)
    damaged = MLPExpert("bic", expert.shape, theta)
    rng = np.random.default_rng(1)
    hard = _failing_seeds("bic", expert.shape, theta, 24, rng, [])
    seeds = [int(s) for s in np.random.default_rng(1).integers(0, 20_000_000, 24)]
    assert hard == [s for s in seeds if not _catches(damaged, s)]


def test_es_warm_start_never_ends_worse_and_saves_loadable_weights(tmp_path):
    from infuser.sim.experts.es import train_expert

    start = load_expert("bic")
    expert = train_expert(
        "bic",
        iterations=2,
        population=4,
        episodes=1,
        hard=1,
        scan_every=1,
        scan_episodes=8,
        check_every=1,
        check_episodes=8,
        sigma=0.5,
        lr=0.5,
        init=start.theta,
        out=tmp_path,
        log=lambda *_: None,
    )
    loaded = load_expert("bic", tmp_path)
    np.testing.assert_array_equal(loaded.theta, expert.theta)
    meta = json.loads((tmp_path / "bic_expert.json").read_text())
    # Huge steps ruin the weights; the held-out check keeps the starting ones.
    caught = sum(_catches(expert, 10**9 + i) for i in range(8)) / 8
    assert meta["held_out_success"] == caught
    assert caught >= sum(_catches(start, 10**9 + i) for i in range(8)) / 8


def test_widened_weights_compute_the_same_actions_on_extended_features():
    from infuser.sim.experts.mlp_expert import (
        EXTRA_FEATURES,
        base_inputs,
        features,
        widen,
    )

    base = MLPShape(inputs=base_inputs(True))
    theta = np.random.default_rng(0).normal(0, 0.5, base.size)
    expert = MLPExpert("vbic", base, theta)
    wide = widen(expert.shape, expert.theta, expert.shape.inputs + EXTRA_FEATURES)
    shape = MLPShape(inputs=expert.shape.inputs + EXTRA_FEATURES)
    widened = MLPExpert("vbic", shape, wide)
    assert widened.extended and not expert.extended
    env = envs.make("vbic", render=False)
    _, info = env.reset(seed=5)
    for _ in range(20):
        x = features(info["privileged"], True, True)
        assert x.shape == (shape.inputs,) and np.all(np.isfinite(x))
        np.testing.assert_allclose(widened(info), expert(info), atol=1e-12)
        _, _, term, trunc, info = env.step(expert(info))
        if term or trunc:
            break


def test_a_blind_vbic_expert_acts_as_the_privileged_one_at_nominal_parameters():
    """Narrowed weights on the features without mass and length compute what the
    full weights compute with the episode's parameters replaced by nominal ones."""
    from infuser.sim.experts.mlp_expert import PARAMETER_COLUMNS, drop_inputs

    full = load_expert("vbic")
    assert full.variable and full.extended
    narrow = MLPShape(inputs=full.shape.inputs - len(PARAMETER_COLUMNS))
    blind = MLPExpert("vbic", narrow, drop_inputs(full.shape, full.theta, (8, 9)))
    assert not blind.variable and blind.extended
    env = envs.make("vbic", render=False)
    _, info = env.reset(seed=11)
    p = info["privileged"]
    # An episode whose parameters differ from nominal, so the two must differ.
    assert abs(p["ball_mass"] / 0.0654498469497874 - 1) > 0.01
    nominal = {**p, "ball_mass": 0.0654498469497874, "string_length": 0.3}
    np.testing.assert_allclose(
        blind(info), full({**info, "privileged": nominal}), atol=1e-6
    )
    assert not np.allclose(blind(info), full(info), atol=1e-6)


def test_a_blind_experts_features_hold_nothing_of_the_episodes_parameters():
    """Everything a blind expert reads is the same whatever the ball's mass and the
    string's length: the slack among its extended features is measured against the
    nominal string, as a robot that is not told the length would."""
    from infuser.sim.experts.mlp_expert import features

    env = envs.make("vbic", render=False)
    _, info = env.reset(seed=3)
    for _ in range(30):
        _, _, _, _, info = env.step(np.array([0.5, -0.3], np.float32))
    p = info["privileged"]
    seen = features(p, False, True)
    for mass, length in [(0.05, 0.21), (0.08, 0.39)]:
        other = {**p, "ball_mass": mass, "string_length": length}
        np.testing.assert_array_equal(features(other, False, True), seen)
    # The privileged expert's slack does follow the length.
    assert (
        features({**p, "string_length": 0.21}, True, True)[12]
        != features({**p, "string_length": 0.39}, True, True)[12]
    )


@pytest.mark.parametrize(
    "env, inputs, flags",
    [
        ("bic", 8, (False, False)),
        ("bic", 13, (False, True)),
        ("vbic", 10, (True, False)),
        ("vbic", 15, (True, True)),
        ("vbic", 8, (False, False)),
        ("vbic", 13, (False, True)),
    ],
)
def test_an_experts_features_follow_from_its_input_count(env, inputs, flags):
    from infuser.sim.experts.mlp_expert import feature_flags

    assert feature_flags(env, inputs) == flags


def test_an_impossible_expert_input_count_is_refused():
    from infuser.sim.experts.mlp_expert import feature_flags

    with pytest.raises(ValueError, match="No bic expert takes 10 features"):
        feature_flags("bic", 10)


def test_an_expert_told_the_true_parameters_scores_as_the_expert_itself():
    """The substitution loop against `expert_rollouts`, an independent loop: told
    everything, the expert's r_max on every episode is the expert's own."""
    from infuser.sim.experts.hidden import Substitution, run_substituted

    expert = load_expert("vbic")
    seeds = [20_000_000 + i for i in range(6)]
    rolls = expert_rollouts(lambda: envs.make("vbic", render=False), expert, seeds)
    np.testing.assert_array_equal(
        run_substituted(expert, Substitution(), seeds),
        [r.reward_max for r in rolls],
    )


def test_a_substituted_expert_is_told_nominal_or_seen_values():
    from infuser.sim.experts.hidden import Substitution, told
    from infuser.sim.experts.mlp_expert import NOMINAL_MASS

    priv = {"ball_mass": 0.05, "string_length": 0.25, "cup_pos": np.zeros(2)}
    both = told(priv, Substitution(mass="nominal", length="nominal"), 0.1)
    assert both["ball_mass"] == NOMINAL_MASS and both["string_length"] == 0.3
    seen = told(priv, Substitution(length="seen"), 0.21)
    assert seen["ball_mass"] == 0.05 and seen["string_length"] == 0.21
    assert priv["string_length"] == 0.25  # the environment's own state untouched
    with pytest.raises(ValueError, match="length is 'true', 'nominal' or 'seen'"):
        Substitution(length="guessed")
    with pytest.raises(ValueError, match="Only an expert that reads mass"):
        from infuser.sim.experts.hidden import run_substituted

        run_substituted(load_expert("bic"), Substitution(), [0])
