import diffrax
import jax
import jax.numpy as jnp
import numpy as np
import pytest
from scipy.interpolate import CubicSpline

from infuser.core.interpolation import interval_path, window_paths


def test_cubic_matches_scipy_natural_spline():
    rng = np.random.default_rng(0)
    tau = np.sort(rng.uniform(0, 1, 7))
    x = rng.normal(size=(7, 2))
    path = interval_path("cubic", jnp.asarray(tau), jnp.asarray(x))
    ref = CubicSpline(tau, x, bc_type="natural")
    s = np.linspace(tau[0], tau[-1], 50)
    got = np.stack([np.asarray(path.evaluate(v)) for v in s])
    dgot = np.stack([np.asarray(path.derivative(v)) for v in s])
    np.testing.assert_allclose(got[:, :2], ref(s), atol=1e-5)
    np.testing.assert_allclose(dgot[:, :2], ref(s, 1), atol=1e-4)
    # The last channel is time itself.
    np.testing.assert_allclose(got[:, 2], s, atol=1e-6)
    np.testing.assert_allclose(dgot[:, 2], 1.0, atol=1e-5)


def test_linear_is_exact_on_pieces():
    tau = jnp.array([0.0, 0.5, 2.0])
    x = jnp.array([[0.0], [1.0], [4.0]])
    path = interval_path("linear", tau, x)
    assert float(path.evaluate(0.25)[0]) == pytest.approx(0.5)
    assert float(path.evaluate(1.25)[0]) == pytest.approx(2.5)
    assert float(path.derivative(1.0)[0]) == pytest.approx(2.0)


def test_rectilinear_holds_value_until_the_next_sample():
    tau = jnp.array([0.0, 0.5, 1.0])
    x = jnp.array([[1.0], [3.0], [-1.0]])
    path = interval_path("rectilinear", tau, x)
    # s = 2 tau at samples; the first half of each gap moves time with x held.
    assert float(path.evaluate(0.4)[0]) == pytest.approx(1.0)
    assert float(path.evaluate(0.4)[1]) == pytest.approx(0.4)
    assert float(path.evaluate(0.75)[0]) == pytest.approx(2.0)  # x moving
    assert float(path.evaluate(0.75)[1]) == pytest.approx(0.5)  # time held
    assert float(path.evaluate(2.0)[0]) == pytest.approx(-1.0)


def test_window_paths_are_causal_per_interval():
    N, T = 4, 4
    tau = jnp.linspace(0.0, T - 1, (T - 1) * N + 1)
    x = jax.random.normal(jax.random.key(0), (tau.shape[0], 2))
    paths = window_paths("cubic", tau, x, N)
    x2 = x.at[N + 2].add(5.0)  # a sample inside interval 1
    paths2 = window_paths("cubic", tau, x2, N)
    np.testing.assert_array_equal(paths.coeffs[0], paths2.coeffs[0])
    assert not np.allclose(paths.coeffs[1], paths2.coeffs[1])
    np.testing.assert_array_equal(paths.coeffs[2], paths2.coeffs[2])


def test_bad_interpolation_input():
    with pytest.raises(ValueError, match="Unknown interpolation 'spline'"):
        interval_path("spline", jnp.zeros(2), jnp.zeros((2, 1)))
    with pytest.raises(ValueError, match="at least 2 samples"):
        interval_path("cubic", jnp.zeros(1), jnp.zeros((1, 1)))
    with pytest.raises(ValueError, match=r"not \(T-1\) \* N \+ 1"):
        window_paths("cubic", jnp.zeros(6), jnp.zeros((6, 1)), 4)


def test_path_drives_a_diffrax_cde():
    """dz = dX on a cubic path integrates to z(0) + X(t1) - X(t0) exactly."""
    tau = jnp.linspace(0.0, 1.0, 6)
    x = jnp.sin(3.0 * tau)[:, None]
    path = interval_path("cubic", tau, x)
    term = diffrax.ControlTerm(lambda t, y, args: jnp.eye(2), path).to_ode()
    sol = diffrax.diffeqsolve(
        term,
        diffrax.Tsit5(),
        0.0,
        1.0,
        None,
        jnp.zeros(2),
        stepsize_controller=diffrax.StepTo(ts=tau),
    )
    np.testing.assert_allclose(sol.ys[-1], [x[-1, 0] - x[0, 0], 1.0], atol=1e-5)
