"""Fixed-step solvers: classical RK4 and the 3/8 rule (Diffrax has a class for
neither) and the named Diffrax explicit solvers a policy may be configured with,
and the one explicit step the policies take from any of their tableaus."""

from __future__ import annotations

import dataclasses
from collections.abc import Callable
from typing import Any, ClassVar, final

import diffrax
import jax
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array

_rk4_tableau = diffrax.ButcherTableau(
    a_lower=(
        np.array([0.5]),
        np.array([0.0, 0.5]),
        np.array([0.0, 0.0, 1.0]),
    ),
    b_sol=np.array([1 / 6, 1 / 3, 1 / 3, 1 / 6]),
    # Fixed steps only: no embedded error estimate.
    b_error=np.zeros(4),
    c=np.array([0.5, 0.5, 1.0]),
)


# Kutta's 3/8 rule: the fourth-order method torchdiffeq calls "rk4", so a reference
# built on it can be checked against ours step for step.
_rk38_tableau = diffrax.ButcherTableau(
    a_lower=(
        np.array([1 / 3]),
        np.array([-1 / 3, 1.0]),
        np.array([1.0, -1.0, 1.0]),
    ),
    b_sol=np.array([1 / 8, 3 / 8, 3 / 8, 1 / 8]),
    b_error=np.zeros(4),
    c=np.array([1 / 3, 2 / 3, 1.0]),
)


class AbstractFourthOrderRK(diffrax.AbstractERK):
    """A four-stage explicit Runge--Kutta method of order 4, for fixed steps (no
    error estimate); a subclass gives its tableau."""

    interpolation_cls: ClassVar[
        Callable[..., diffrax.ThirdOrderHermitePolynomialInterpolation]
    ] = diffrax.ThirdOrderHermitePolynomialInterpolation.from_k

    def order(self, terms):
        del terms
        return 4


@final
class RK4(AbstractFourthOrderRK):
    """The classical fourth-order Runge--Kutta method."""

    tableau: ClassVar[diffrax.ButcherTableau] = _rk4_tableau


@final
class RK38(AbstractFourthOrderRK):
    """Kutta's fourth-order 3/8 rule."""

    tableau: ClassVar[diffrax.ButcherTableau] = _rk38_tableau


SOLVERS: dict[str, Callable[[], diffrax.AbstractSolver]] = {
    "rk4": RK4,
    "rk38": RK38,
    "euler": diffrax.Euler,
    "heun": diffrax.Heun,
    "midpoint": diffrax.Midpoint,
    "ralston": diffrax.Ralston,
    "bosh3": diffrax.Bosh3,
    "tsit5": diffrax.Tsit5,
    "dopri5": diffrax.Dopri5,
}


# How far each explicit solver's stability region reaches along the negative real
# axis (|h * lambda| for a decaying mode exp(lambda t)): 2 for the one- and
# two-stage methods, 2.51 for three-stage third order, 2.785 for four-stage
# fourth order, 3.31 for Dormand--Prince 5(4) and 3.5 for Tsitouras 5(4).
REAL_STABILITY = {
    "rk4": 2.785,
    "rk38": 2.785,
    "euler": 2.0,
    "heun": 2.0,
    "midpoint": 2.0,
    "ralston": 2.0,
    "bosh3": 2.51,
    "tsit5": 3.5,
    "dopri5": 3.306,
}


def make_solver(name: str) -> diffrax.AbstractSolver:
    try:
        return SOLVERS[name]()
    except KeyError:
        raise ValueError(
            f"Unknown solver {name!r}; expected one of {sorted(SOLVERS)}."
        ) from None


@dataclasses.dataclass(frozen=True)
class Stages:
    """Where an explicit step's stages sit (`c`, as fractions of the step, the
    first 0), their weights `b`, and `a`: the rows of the tableau under its
    diagonal, one per stage after the first."""

    c: np.ndarray
    b: np.ndarray
    a: tuple[np.ndarray, ...]


def stages(solver: diffrax.AbstractSolver) -> Stages:
    """A solver's stages; Euler, which Diffrax gives no tableau, has one."""
    tableau = getattr(solver, "tableau", None)
    if tableau is None:
        if not isinstance(solver, diffrax.Euler):
            raise TypeError(f"No Butcher tableau for {type(solver).__name__}.")
        return Stages(np.zeros(1), np.ones(1), ())
    return Stages(
        np.concatenate([[0.0], tableau.c]), np.asarray(tableau.b_sol), tableau.a_lower
    )


def explicit_step(
    tab: Stages,
    f: Callable[[Array, Any, Array], Any],
    s0: Array,
    s1: Array,
    y0: Any,
    piece: Array,
) -> tuple[Any, Any]:
    """One step of an explicit Runge--Kutta method from its tableau: the state
    at s1, and the states its stages were evaluated at, stacked on a leading
    axis. Written out stage by stage rather than through Diffrax's generic
    solver, whose stage loop updates a buffer of every stage's increment in
    place: that took the CDE side of BiC's training step from 39-50 ms to 15-25
    (benchmarks.preset_step). Zero coefficients are left out when traced."""
    h = s1 - s0

    def combine(y, weights, ks):
        kept = [(float(w), k) for w, k in zip(weights, ks, strict=True) if w != 0]
        if not kept:
            return y
        ws = [w for w, _ in kept]
        return jax.tree_util.tree_map(
            lambda yl, *kl: yl + h * sum(w * k for w, k in zip(ws, kl, strict=True)),
            y,
            *[k for _, k in kept],
        )

    ks: list[Any] = []
    at: list[Any] = []
    for i, c in enumerate(tab.c):
        y = y0 if i == 0 else combine(y0, tab.a[i - 1], ks)
        at.append(y)
        ks.append(f(s0 + float(c) * h, y, piece))
    y1 = combine(y0, tab.b, ks)
    return y1, jax.tree_util.tree_map(lambda *ys: jnp.stack(ys), *at)
