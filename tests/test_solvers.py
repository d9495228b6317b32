import dataclasses
import math

import diffrax
import jax
import jax.numpy as jnp
import pytest

from infuser.core.actions import ActionSpec
from infuser.core.config import ndp_stable_substeps, policy_preset
from infuser.core.solvers import (
    REAL_STABILITY,
    SOLVERS,
    explicit_step,
    make_solver,
    stages,
)


def _integrate(name, f, y0, t1, steps):
    with jax.enable_x64(True):
        return _steps(name, f, y0, t1, steps)


def _steps(name, f, y0, t1, steps):
    """The step the policies take (`explicit_step`), from the solver's tableau."""
    tab = stages(make_solver(name))
    piece = jnp.asarray(0)

    @jax.jit
    def step(a, b, y):
        return explicit_step(tab, lambda t, y, _: f(t, y), a, b, y, piece)[0]

    y = jnp.asarray(y0, jnp.float64)
    ts = jnp.linspace(0.0, t1, steps + 1)
    for a, b in zip(ts[:-1], ts[1:], strict=True):
        y = step(a, b, y)
    return float(y)


@pytest.mark.parametrize("name", sorted(SOLVERS))
def test_a_step_is_diffraxs_own_step_of_the_same_solver(name):
    """Diffrax, an independent implementation of each tableau, on a nonlinear,
    time-dependent system with a pytree state."""

    def f(t, y):
        a, b = y
        return (jnp.sin(t) * b - a**2, a * b - jnp.cos(3 * t) * b)

    solver = make_solver(name)
    term = diffrax.ODETerm(lambda t, y, args: f(t, y))
    with jax.enable_x64(True):
        y0 = (jnp.asarray(0.7, jnp.float64), jnp.asarray(-0.4, jnp.float64))
        state = solver.init(term, 0.3, 0.55, y0, None)
        want = solver.step(term, 0.3, 0.55, y0, None, state, True)[0]
        s0, s1, piece = jnp.asarray(0.3), jnp.asarray(0.55), jnp.asarray(0)
        got, at = explicit_step(
            stages(solver), lambda t, y, _: f(t, y), s0, s1, y0, piece
        )
    for g, w in zip(got, want, strict=True):
        assert float(g) == pytest.approx(float(w), rel=1e-12, abs=1e-14)
    # The first stage is evaluated at the step's start.
    assert [float(a[0]) for a in at] == [0.7, -0.4]


@pytest.mark.parametrize("name", ["rk4", "rk38"])
def test_one_step_on_linear_ode_is_the_degree_four_taylor_polynomial(name):
    # Any 4-stage fourth-order Runge-Kutta method reproduces exp(h*lam) to h^4.
    lam, h = -1.3, 0.4
    got = _integrate(name, lambda t, y: lam * y, 1.0, h, 1)
    want = sum((h * lam) ** k / math.factorial(k) for k in range(5))
    assert got == pytest.approx(want, rel=1e-13)


@pytest.mark.parametrize("name", ["rk4", "rk38"])
def test_fourth_order_convergence_on_a_time_dependent_ode(name):
    # y' = -2 t y, y(0) = 1 has y = exp(-t^2).
    exact = math.exp(-4.0)
    errs = [
        abs(_integrate(name, lambda t, y: -2 * t * y, 1.0, 2.0, n) - exact)
        for n in (80, 160)
    ]
    assert math.log2(errs[0] / errs[1]) == pytest.approx(4.0, abs=0.1), errs


@pytest.mark.parametrize("name", sorted(SOLVERS))
def test_each_solvers_real_stability_bound_is_where_its_own_step_stops_growing(name):
    """One step of y' = -y at h = bound leaves |y| <= 1; 1% further it grows."""
    bound = REAL_STABILITY[name]

    def gain(h):
        return abs(_integrate(name, lambda t, y: -y, 1.0, h, 1))

    assert gain(bound) <= 1.0
    assert gain(1.01 * bound) > 1.0


@pytest.mark.parametrize("name", ["midpoint", "rk4", "euler"])
def test_ndp_substeps_keep_its_dmp_inside_the_solvers_stability_region(name):
    """The DMP's fastest mode is lambda = -5 per control step at the defaults. One
    solver step of y' = lambda y, by the solver itself, must not grow |y| at the
    substeps `ndp_stable_substeps` picks, and must at one fewer (when that
    still is at least one)."""
    for N in (1, 2, 4, 10):
        pc = policy_preset(
            "cpu",
            model="ndp",
            image_shape=(8, 8, 3),
            sensor_dim=2,
            samples_per_step=N,
            action=ActionSpec(1),
            solver=name,
        )
        sub = ndp_stable_substeps(pc)

        def gain(steps, N=N):
            h = 1.0 / (N * steps)
            return abs(_integrate(name, lambda t, y: -5.0 * y, 1.0, h, 1))

        assert gain(sub) <= 1.0, (N, sub)
        if sub > 1:
            assert gain(sub - 1) > 1.0, (N, sub)
        assert ndp_stable_substeps(dataclasses.replace(pc, substeps=7)) >= 7
        assert ndp_stable_substeps(dataclasses.replace(pc, model="sb")) == pc.substeps
