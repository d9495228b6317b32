import diffrax
import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from infuser.core.actions import ActionSpec
from infuser.core.interpolation import KINDS
from infuser.core.normalise import Normaliser
from infuser.core.policies import embed, flow, make_policy, online_start, online_step
from infuser.core.policies.infuser import InFuser
from infuser.learn.ensemble import make_ensemble

from .helpers import tiny_config, tiny_policy, window_inputs

MODELS = ("infuser", "sb", "masb", "ndp")
flow_jit = eqx.filter_jit(flow)


@pytest.mark.parametrize("kind", KINDS)
@pytest.mark.parametrize("model", MODELS)
def test_causality(model, kind, getkey):
    policy = tiny_policy(model, getkey(), interpolation=kind)
    T, N = 4, policy.config.samples_per_step
    image, tau, x = window_inputs(policy.config, T, getkey())
    base, _ = flow_jit(policy, image, tau, x)
    for j in range(T):
        later = x.at[j * N + 1 :].add(3.0)
        moved, _ = flow_jit(policy, image, tau, later)
        np.testing.assert_array_equal(moved[: j + 1], base[: j + 1])
    if model == "infuser":
        for j in range(1, T):
            earlier = x.at[j * N - 1].add(1.0)
            moved, _ = flow_jit(policy, image, tau, earlier)
            assert not np.allclose(moved[j], base[j], atol=1e-6)


@pytest.mark.parametrize("kind", KINDS)
@pytest.mark.parametrize("model", MODELS)
def test_flow_and_online_agree(model, kind, getkey):
    policy = tiny_policy(model, getkey(), interpolation=kind)
    T, N = 5, policy.config.samples_per_step
    image, tau, x = window_inputs(policy.config, T, getkey(), jitter=0.3)
    actions, _ = flow_jit(policy, image, tau, x)
    carry, u = online_start(policy, image, x[0])
    online = [u]
    for j in range(T - 1):
        sl = slice(j * N + 1, (j + 1) * N + 1)
        carry, u = online_step(policy, carry, tau[sl], x[sl])
        online.append(u)
    np.testing.assert_allclose(np.stack(online), actions, rtol=1e-5, atol=1e-6)


def test_infuser_reduces_to_neural_ode(getkey):
    """With xhat linear, z = [h, x] and x = xhat(tau); h then solves the Neural ODE
    dh/dtau = f(z_s, [h, xhat(tau)]) @ [dxhat/dtau, 1], solved here directly."""
    cfg = tiny_config("infuser", action=ActionSpec(2), samples_per_step=8)
    policy = make_policy(cfg, key=getkey())
    assert isinstance(policy, InFuser)
    T = 4
    a = jnp.array([0.3, -0.2, 0.5])
    b = jnp.array([0.4, 0.1, -0.3])
    tau = jnp.linspace(0.0, T - 1, (T - 1) * cfg.samples_per_step + 1)
    x = a[None, :] + tau[:, None] * b[None, :]
    image = jax.random.randint(getkey(), cfg.image_shape, 0, 256).astype(jnp.uint8)
    actions, _ = flow_jit(policy, image, tau, x)

    z_s = embed(policy, image)
    z0 = policy.fusion(z_s, x[0])
    d = cfg.fusion_out
    dX = jnp.concatenate([b, jnp.ones(1)])

    def ode(t, h, args):
        z = jnp.concatenate([h, a + t * b])
        return policy.field(jnp.concatenate([z_s, z])).reshape(d, -1) @ dX

    sol = diffrax.diffeqsolve(
        diffrax.ODETerm(ode),
        diffrax.Tsit5(),
        0.0,
        T - 1.0,
        0.01,
        z0[:d],
        saveat=diffrax.SaveAt(ts=jnp.arange(T, dtype=jnp.float32)),
        stepsize_controller=diffrax.PIDController(rtol=1e-8, atol=1e-8),
    )
    ref = [
        policy.decode(jnp.concatenate([h, a + j * b]))
        for j, h in enumerate(sol.ys)  # type: ignore[arg-type]
    ]
    np.testing.assert_allclose(actions, np.stack(ref), rtol=1e-4, atol=1e-5)


def test_ndp_zero_weights_is_critically_damped(getkey):
    cfg = tiny_config("ndp", action=ActionSpec(2), samples_per_step=10, substeps=4)
    policy = make_policy(cfg, key=getkey())
    last = policy.weights.layers[-1]
    policy = eqx.tree_at(
        lambda p: (p.weights.layers[-1].weight, p.weights.layers[-1].bias),
        policy,
        (jnp.zeros_like(last.weight), jnp.zeros_like(last.bias)),
    )
    T = 4
    image, tau, x = window_inputs(cfg, T, getkey())
    actions, _ = flow_jit(policy, image, tau, x)
    state = policy.initial_state(embed(policy, image), x[0])
    u0, v0, g = (np.asarray(state[k], np.float64) for k in ("u", "v", "g"))
    t = np.arange(T, dtype=np.float64)[:, None]
    # alpha_u = 10, beta = 2.5: double root at -5.
    exact = g + (u0 - g + (v0 + 5.0 * (u0 - g)) * t) * np.exp(-5.0 * t)
    np.testing.assert_allclose(actions, exact, rtol=1e-4, atol=1e-5)


def test_flow_rejects_bad_shapes(getkey):
    policy = tiny_policy("infuser", getkey())
    image, tau, x = window_inputs(policy.config, 3, getkey())
    with pytest.raises(ValueError, match=r"x \(K, 3\)"):
        flow(policy, image, tau, x[:, :2])
    with pytest.raises(ValueError, match=r"\(T-1\) \* N \+ 1 samples for N=4"):
        flow(policy, image, tau[:-1], x[:-1])


def test_flow_rejects_bad_values(getkey):
    policy = tiny_policy("sb", getkey())
    image, tau, x = window_inputs(policy.config, 3, getkey())
    with pytest.raises(eqx.EquinoxRuntimeError, match="monotonically strictly"):
        flow_jit(policy, image, tau.at[3].set(tau[2]), x)
    with pytest.raises(eqx.EquinoxRuntimeError, match="must be finite"):
        flow_jit(policy, image, tau, x.at[2, 1].set(jnp.nan))


def test_unknown_model_and_solver():
    with pytest.raises(ValueError, match="Unknown model 'rnn'"):
        tiny_config("rnn")
    with pytest.raises(ValueError, match="Unknown solver 'rk5'"):
        tiny_config("infuser", solver="rk5")


def test_single_step_window(getkey):
    policy = tiny_policy("masb", getkey())
    image, tau, x = window_inputs(policy.config, 1, getkey())
    actions, cost = flow(policy, image, tau, x)
    carry, u0 = online_start(policy, image, x[0])
    np.testing.assert_allclose(actions[0], u0, rtol=1e-6)
    assert actions.shape == (1, policy.config.action.out_dim)


def test_every_model_name_has_one_policy_class_and_one_display_name():
    from infuser.core.config import MODEL_NAMES, MODELS
    from infuser.core.policies import POLICIES

    assert tuple(POLICIES) == MODELS == tuple(MODEL_NAMES)


@pytest.mark.slow
def test_a_compiled_ensemble_has_the_weights_of_one_built_op_by_op():
    # make_ensemble compiles its initialisation as one program; earlier runs built
    # theirs op by op, and a seed must keep giving the weights it gave them. One
    # model: InFuser holds every kind of layer the others do.
    cfg = tiny_config("infuser", memory=2)
    norm = Normaliser.identity(3, cfg.sensor_dim, cfg.action)
    keys = jax.random.split(jax.random.key(5), 2)
    op_by_op = eqx.filter_vmap(lambda k: make_policy(cfg, norm, key=k))(keys)
    compiled = make_ensemble(cfg, norm, 2, 5)
    a, b = (jax.tree_util.tree_flatten(e) for e in (op_by_op, compiled))
    assert a[1] == b[1]
    for x, y in zip(a[0], b[0], strict=True):
        np.testing.assert_array_equal(np.asarray(x), np.asarray(y))
