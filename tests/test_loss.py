import equinox as eqx
import jax.numpy as jnp
import numpy as np
import pytest

from infuser.core.actions import ActionSpec
from infuser.core.loss import linear_interpolant, pointwise_loss, window_loss

from .helpers import tiny_policy, window_inputs


def _sb_emitting_first_sample(key):
    """SB whose decoder is rigged to output u(tau) = xhat_0(tau) (for xhat_0 >= 0)."""
    policy = tiny_policy("sb", key, action=ActionSpec(1), interpolation="linear")
    layers = policy.decode.layers
    d = policy.config.fusion_out
    weights = []
    for i, layer in enumerate(layers):
        w = jnp.zeros_like(layer.weight)
        w = w.at[0, d if i == 0 else 0].set(1.0)
        weights.append(w)
    return eqx.tree_at(
        lambda p: (
            [x.weight for x in p.decode.layers] + [x.bias for x in p.decode.layers]
        ),
        policy,
        weights + [jnp.zeros_like(layer.bias) for layer in layers],
    )


def test_integral_loss_matches_analytic_piecewise_linear(getkey):
    policy = _sb_emitting_first_sample(getkey())
    T = 4
    image, tau, x = window_inputs(policy.config, T, getkey())
    x = jnp.abs(x)
    u = jnp.array([[0.5], [-1.0], [2.0], [0.25]])
    got = float(window_loss(policy, image, tau, x, u))

    # Analytic: on each sample gap both u_theta and uhat are linear, so the squared
    # difference integrates to h (a^2 + a b + b^2) / 3 from its end values a, b.
    t = np.asarray(tau, np.float64)
    diff = np.asarray(x[:, 0], np.float64) - np.interp(t, np.arange(T), u[:, 0])
    a, b, h = diff[:-1], diff[1:], np.diff(t)
    exact = np.sum(h * (a * a + a * b + b * b) / 3.0) / T
    assert got == pytest.approx(exact, rel=1e-5)


def test_pointwise_loss_mixed_actions():
    spec = ActionSpec(continuous=2, binary=1)
    raw = jnp.array([1.0, -1.0, 0.0, np.log(3.0)])
    target = jnp.array([0.0, 1.0, 1.0])
    # 1 + 4 squared error, -log(3/4) cross-entropy.
    assert float(pointwise_loss(raw, target, spec)) == pytest.approx(5 - np.log(0.75))


def test_linear_interpolant():
    u = jnp.array([[0.0], [2.0], [-2.0]])
    assert float(linear_interpolant(u, jnp.array(0.5))[0]) == pytest.approx(1.0)
    assert float(linear_interpolant(u, jnp.array(1.75))[0]) == pytest.approx(-1.0)
    assert float(linear_interpolant(u, jnp.array(2.0))[0]) == pytest.approx(-2.0)


@pytest.mark.parametrize("model", ["infuser", "sb", "ndp"])
def test_what_follows_an_interval_never_reaches_its_loss(model, getkey):
    """A continue-mode window runs on past its interval with NaN actions: its loss
    is the loss of the interval alone."""
    policy = tiny_policy(model, getkey())
    N, own, L = policy.config.samples_per_step, 3, 7
    image, tau, x = window_inputs(policy.config, L, getkey())
    u = np.asarray(jnp.tanh(np.random.default_rng(0).normal(size=(L, 2))), np.float32)
    padded = u.copy()
    padded[own:] = np.nan
    cut = (own - 1) * N + 1
    whole = window_loss(policy, image, tau, x, jnp.asarray(padded))
    alone = window_loss(policy, image, tau[:cut], x[:cut], jnp.asarray(u[:own]))
    np.testing.assert_allclose(whole, alone, rtol=1e-5)
