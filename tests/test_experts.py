import numpy as np
import pytest

from infuser import envs
from infuser.evaluate import expert_rollouts, summarise
from infuser.experts import load_expert
from infuser.experts.mlp_expert import MLPShape, forward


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
